//! What a server reads from the network and a client reads from a server, under damaged input
//! (property tests, bounded for CI): msgpack frames, numpy arrays, observation requests and
//! action replies never panic; a damaged request is either still a valid request or an error.

use proptest::prelude::*;
use serve::libero;
use serve::numpy::{pack, str_map, unpack, NdArray};

fn damage() -> impl Strategy<Value = (Vec<(usize, u8)>, Vec<u8>, usize, Option<usize>)> {
    (
        prop::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        prop::collection::vec(any::<u8>(), 0..4),
        any::<usize>(),
        prop::option::weighted(0.3, any::<usize>()),
    )
}

fn request() -> Vec<u8> {
    let img: Vec<u8> = (0..6 * 6 * 3).map(|i| (i * 11 % 256) as u8).collect();
    pack(&str_map(vec![
        (libero::IMAGE, NdArray::from_u8(&[6, 6, 3], &img).to_value()),
        (
            libero::WRIST_IMAGE,
            NdArray::from_u8(&[6, 6, 3], &img).to_value(),
        ),
        (
            libero::STATE,
            NdArray::from_f64(&[8], &[0.25; 8]).to_value(),
        ),
        (libero::PROMPT, "turn on the stove".into()),
    ]))
}

fn reply() -> Vec<u8> {
    pack(&str_map(vec![(
        "actions",
        NdArray::from_f32(&[2, 7], &[0.5; 14]).to_value(),
    )]))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn damaged_requests_are_parsed_or_refused((edits, insert, at, cut) in damage()) {
        let bytes = testkit::mutate(&request(), &edits, &insert, at, cut);
        if let Ok(v) = unpack(&bytes) {
            match libero::parse_request(&v, true) {
                Ok(r) => {
                    let f = r.frames.unwrap();
                    prop_assert_eq!(f.agentview.len(), f.size * f.size * 3);
                    prop_assert_eq!(f.wrist.len(), f.size * f.size * 3);
                }
                Err(e) => prop_assert!(!e.is_empty()),
            }
        }
    }

    #[test]
    fn damaged_replies_are_parsed_or_refused((edits, insert, at, cut) in damage()) {
        let bytes = testkit::mutate(&reply(), &edits, &insert, at, cut);
        if let Ok(v) = unpack(&bytes) {
            if let Ok(a) = libero::parse_actions(&v) {
                prop_assert!(!a.is_empty());
            }
        }
    }

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..64)) {
        if let Ok(v) = unpack(&bytes) {
            let _ = NdArray::from_value(&v);
            let _ = libero::parse_request(&v, true);
            let _ = libero::parse_actions(&v);
        }
    }
}

#[test]
fn the_valid_messages_parse() {
    let r = libero::parse_request(&unpack(&request()).unwrap(), true).unwrap();
    assert_eq!(r.prompt, "turn on the stove");
    assert_eq!(
        libero::parse_actions(&unpack(&reply()).unwrap())
            .unwrap()
            .len(),
        2
    );
}

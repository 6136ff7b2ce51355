//! The text feature cache returns stored features only for the same checkpoint, tokenizer and
//! text.

use testkit::fixtures;

use std::path::Path;

use models::t5::T5Encoder;
use models::text_cache::TextFeatureCache;
use models::tokenizer::TextTokenizer;

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        let mut p = std::fs::metadata(to.join(e.file_name()))
            .unwrap()
            .permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        p.set_readonly(false);
        std::fs::set_permissions(to.join(e.file_name()), p).unwrap();
    }
}

#[test]
fn cache_hits_only_for_the_same_checkpoint_tokenizer_and_text() {
    let ctx = testkit::ctx();
    let tmp = std::env::temp_dir().join(format!("paravla-cache-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let enc = T5Encoder::load(&ctx, &fixtures().join("t5_relu")).unwrap();
    let tok = TextTokenizer::from_folder(&fixtures().join("tokenizer")).unwrap();
    // texts whose ids fit the tiny encoder's 320-token vocabulary
    let (a, b) = (
        "open the middle drawer of the cabinet",
        "Put the bowl on the stove.",
    );
    let dir = tmp.join("cache");

    let mut c = TextFeatureCache::new(Some(&dir)).unwrap();
    let fa = c.get(&enc, &tok, a).unwrap();
    assert_eq!(c.encodes, 1);
    assert_eq!(fa.features.len(), fa.ids.len() * 64);
    assert_eq!(*c.get(&enc, &tok, a).unwrap(), *fa);
    assert_eq!(c.encodes, 1, "a hit encodes nothing");
    let fb = c.get(&enc, &tok, b).unwrap();
    assert_eq!(c.encodes, 2);
    assert_ne!(fa.features, fb.features);

    // a new process finds the entries on disk
    let mut c2 = TextFeatureCache::new(Some(&dir)).unwrap();
    assert_eq!(*c2.get(&enc, &tok, a).unwrap(), *fa);
    assert_eq!(c2.encodes, 0);

    // one changed weight: another fingerprint, recomputed features
    let changed = tmp.join("t5_changed");
    copy_dir(&fixtures().join("t5_relu"), &changed);
    let path = changed.join("model.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    // a mantissa bit of the final norm's first weight (it scales every output)
    let hlen = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + hlen]).unwrap();
    let begin = header["encoder.final_layer_norm.weight"]["data_offsets"][0]
        .as_u64()
        .unwrap() as usize;
    bytes[8 + hlen + begin + 2] ^= 0x10;
    std::fs::write(&path, &bytes).unwrap();
    let enc2 = T5Encoder::load(&ctx, &changed).unwrap();
    assert_ne!(enc2.fingerprint, enc.fingerprint);
    let fa2 = c2.get(&enc2, &tok, a).unwrap();
    assert_eq!(c2.encodes, 1);
    assert_ne!(fa2.features, fa.features);

    // a changed tokenizer file misses too
    let tdir = tmp.join("tok");
    copy_dir(&fixtures().join("tokenizer"), &tdir);
    let tj = tdir.join("tokenizer.json");
    let mut t = std::fs::read_to_string(&tj).unwrap();
    t.push('\n');
    std::fs::write(&tj, t).unwrap();
    let tok2 = TextTokenizer::from_folder(&tdir).unwrap();
    c2.get(&enc, &tok2, a).unwrap();
    assert_eq!(c2.encodes, 2);

    // a cache file relabelled for another text is not trusted
    let files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    for f in &files {
        let other = std::fs::read(f).unwrap();
        for g in &files {
            std::fs::write(g, &other).unwrap();
        }
        break;
    }
    let mut c3 = TextFeatureCache::new(Some(&dir)).unwrap();
    let fb3 = c3.get(&enc, &tok, b).unwrap();
    assert_eq!(*fb3, *fb);
    assert!(c3.encodes <= 1);
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn empty_instructions_are_refused() {
    let ctx = testkit::ctx();
    let enc = T5Encoder::load(&ctx, &fixtures().join("t5_relu")).unwrap();
    let tok = TextTokenizer::from_folder(&fixtures().join("tokenizer")).unwrap();
    let mut c = TextFeatureCache::new(None).unwrap();
    assert!(c
        .get(&enc, &tok, "  ")
        .unwrap_err()
        .to_string()
        .contains("empty"));
}

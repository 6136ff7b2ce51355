//! `paravla tokenize` and `paravla encode-text` end to end against the Hugging Face fixtures.

use crate::common;
use common::{fixtures, paravla};

#[test]
fn tokenize_json_matches_the_fixture() {
    let tj = fixtures().join("tokenizer/tokenizer.json");
    let o = paravla(&[
        "tokenize",
        "--tokenizer",
        tj.to_str().unwrap(),
        "--text",
        "Put the bowl on the stove.",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        v["ids"],
        serde_json::json!([171, 9, 3, 49, 6, 3, 82, 10, 1])
    );
    assert_eq!(v["tokens"][0], "▁Pu");
}

#[test]
fn encode_text_from_input_ids_matches_hugging_face() {
    let dir = fixtures().join("t5_gated");
    let bytes = std::fs::read(dir.join("io.safetensors")).unwrap();
    let io = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let l = io.tensor("input_ids").unwrap().shape()[1];
    let i64s = |n: &str| -> Vec<i64> {
        io.tensor(n)
            .unwrap()
            .data()
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let (ids, mask) = (i64s("input_ids"), i64s("attention_mask"));
    let tmp = std::env::temp_dir().join(format!("paravla-enc-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let inp = tmp.join("ids.json");
    std::fs::write(&inp, serde_json::to_string(&serde_json::json!({"input_ids": ids.chunks(l).collect::<Vec<_>>(), "attention_mask": mask.chunks(l).collect::<Vec<_>>()})).unwrap()).unwrap();
    let out = tmp.join("out.safetensors");
    let o = paravla(&[
        "encode-text",
        "--encoder",
        dir.to_str().unwrap(),
        "--input-ids",
        inp.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ob = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&ob).unwrap();
    let got: Vec<f32> = st
        .tensor("last_hidden_state")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let want: Vec<f32> = io
        .tensor("last_hidden_state")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(
        st.tensor("last_hidden_state").unwrap().shape(),
        io.tensor("last_hidden_state").unwrap().shape()
    );
    let d = 64;
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    for (r, &m) in mask.iter().enumerate() {
        if m == 1 {
            for k in 0..d {
                assert!(
                    (got[r * d + k] - want[r * d + k]).abs() <= 1e-4 * scale,
                    "row {r}"
                );
            }
        }
    }
    assert_eq!(
        st.tensor("attention_mask").unwrap().dtype(),
        safetensors::Dtype::I64
    );

    // out-of-range ids and empty texts are refused with a clear message
    std::fs::write(&inp, r#"{"input_ids": [[5, 999, 1]]}"#).unwrap();
    let o = paravla(&[
        "encode-text",
        "--encoder",
        dir.to_str().unwrap(),
        "--input-ids",
        inp.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success()
            && String::from_utf8_lossy(&o.stderr).contains("token id 999 at position 1")
    );
    let tok = fixtures().join("tokenizer/tokenizer.json");
    let o = paravla(&[
        "encode-text",
        "--encoder",
        dir.to_str().unwrap(),
        "--tokenizer",
        tok.to_str().unwrap(),
        "--text",
        " ",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("empty"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // a missing tensor is named with its folder
    let o = paravla(&[
        "encode-text",
        "--encoder",
        fixtures().join("dinov2").to_str().unwrap(),
        "--input-ids",
        inp.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("dinov2"));
}

#[test]
fn encode_image_from_pixels_and_pngs() {
    let dir = fixtures().join("dinov2");
    let tmp = std::env::temp_dir().join(format!("paravla-img-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let out = tmp.join("out.safetensors");
    // --pixels: the fixture's normalised inputs give HF's outputs
    let pix = dir.join("io.safetensors");
    let o = paravla(&[
        "encode-image",
        "--encoder",
        dir.to_str().unwrap(),
        "--pixels",
        pix.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ob = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&ob).unwrap();
    let ib = std::fs::read(&pix).unwrap();
    let io = safetensors::SafeTensors::deserialize(&ib).unwrap();
    let f = |s: &safetensors::SafeTensors, n: &str| -> Vec<f32> {
        s.tensor(n)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let (got, want) = (f(&st, "pooler_output"), f(&io, "pooler_output"));
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(got
        .iter()
        .zip(&want)
        .all(|(a, b)| (a - b).abs() <= 1e-4 * scale));

    // --image: two 224² RGB PNGs written here
    let png_path = |i: usize| tmp.join(format!("im{i}.png"));
    for i in 0..2 {
        let data: Vec<u8> = (0..224 * 224 * 3)
            .map(|k| ((k * (7 + i)) % 251) as u8)
            .collect();
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(std::fs::File::create(png_path(i)).unwrap()),
            224,
            224,
        );
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header().unwrap().write_image_data(&data).unwrap();
    }
    let o = paravla(&[
        "encode-image",
        "--encoder",
        dir.to_str().unwrap(),
        "--image",
        png_path(0).to_str().unwrap(),
        png_path(1).to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ob = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&ob).unwrap();
    assert_eq!(
        st.tensor("last_hidden_state").unwrap().shape(),
        &[2, 257, 48]
    );

    // an RGBA image and an unreadable file are refused, naming the file
    let rgba = tmp.join("rgba.png");
    let mut enc = png::Encoder::new(
        std::io::BufWriter::new(std::fs::File::create(&rgba).unwrap()),
        14,
        14,
    );
    enc.set_color(png::ColorType::Rgba);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .unwrap()
        .write_image_data(&[9u8; 14 * 14 * 4])
        .unwrap();
    let o = paravla(&[
        "encode-image",
        "--encoder",
        dir.to_str().unwrap(),
        "--image",
        rgba.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("rgba.png") && e.contains("3 channels"),
        "{e}"
    );
    std::fs::write(tmp.join("junk.png"), b"not a png").unwrap();
    let o = paravla(&[
        "encode-image",
        "--encoder",
        dir.to_str().unwrap(),
        "--image",
        tmp.join("junk.png").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("junk.png"));
}

#[test]
fn misread_inputs_are_refused_naming_the_field() {
    let d = std::env::temp_dir().join(format!("paravla-misread-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let enc = fixtures().join("t5_relu");
    let ids = d.join("ids.json");
    let out = d.join("o.safetensors");
    let encode = |json: &str| {
        std::fs::write(&ids, json).unwrap();
        let o = paravla(&[
            "encode-text",
            "--encoder",
            enc.to_str().unwrap(),
            "--input-ids",
            ids.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    // 2³² used to wrap to 0 (the pad id)
    let (ok, err) = encode(r#"{"input_ids": [[5, 4294967296, 1]]}"#);
    assert!(
        !ok && err.contains("input_ids[0][1] = 4294967296 does not fit"),
        "{err}"
    );
    // a mask of 2 used to be taken as 1
    let (ok, err) = encode(r#"{"input_ids": [[5, 6, 1]], "attention_mask": [[1, 2, 1]]}"#);
    assert!(!ok && err.contains("attention_mask[0][1] = 2"), "{err}");
    // a wrong-typed config field is an error naming it, not a silent default
    let ck = d.join("ck");
    assert!(paravla(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        ck.to_str().unwrap()
    ])
    .status
    .success());
    let cfg_path = ck.join("config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    cfg["expert"]["eps"] = serde_json::json!("0.5");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let o = common::in_scene(&[
        "eval",
        "--suite",
        "libero-goal",
        "--task",
        "7",
        "--limit",
        "1",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        d.join("r.jsonl").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("expert.eps") && err.contains("expected f64"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

//! Checkpoints stored in bf16 / f16 load and run in their dtype: the fixtures converted here,
//! compared with Hugging Face's f32 outputs at the looser bound half-precision weights allow
//! (bf16: 8 mantissa bits → 3e-2 of max |ref|; f16: 1e-2).

use testkit::fixtures;
use testkit::st::f32s;

use std::path::Path;

use safetensors::SafeTensors;

/// Copies a fixture folder with every f32 tensor converted to `half` (bf16 or f16).
fn convert(src: &Path, dst: &Path, bf16: bool) {
    std::fs::create_dir_all(dst).unwrap();
    std::fs::copy(src.join("config.json"), dst.join("config.json")).unwrap();
    let bytes = std::fs::read(src.join("model.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut data = Vec::new();
    for n in st.names() {
        let t = st.tensor(n).unwrap();
        let f: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let b: Vec<u8> = if bf16 {
            f.iter()
                .flat_map(|&v| half::bf16::from_f32(v).to_le_bytes())
                .collect()
        } else {
            f.iter()
                .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                .collect()
        };
        data.push((n.to_string(), t.shape().to_vec(), b));
    }
    let dtype = if bf16 {
        safetensors::Dtype::BF16
    } else {
        safetensors::Dtype::F16
    };
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(dtype, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, &dst.join("model.safetensors")).unwrap();
}

fn rel(got: &[f32], want: &[f32], rows_ok: impl Fn(usize) -> bool, d: usize) -> f32 {
    let (mut e, mut m) = (0f32, 0f32);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        if rows_ok(i / d) {
            assert!(!g.is_nan());
            e = e.max((g - w).abs());
            m = m.max(w.abs());
        }
    }
    e / m
}

#[test]
fn t5_from_bf16_and_dinov2_from_f16() {
    testkit::on_each_adapter(|| {
        let ctx = testkit::ctx();
        let tmp = std::env::temp_dir().join(format!("paravla-half-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);

        convert(&fixtures().join("t5_gated"), &tmp.join("t5"), true);
        let enc = models::t5::T5Encoder::load(&ctx, &tmp.join("t5")).unwrap();
        assert_eq!(enc.weight_dtype(), engine::DType::BF16);
        let io_b = std::fs::read(fixtures().join("t5_gated/io.safetensors")).unwrap();
        let io = SafeTensors::deserialize(&io_b).unwrap();
        let l = io.tensor("input_ids").unwrap().shape()[1];
        let i64s = |n: &str| -> Vec<u32> {
            io.tensor(n)
                .unwrap()
                .data()
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as u32)
                .collect()
        };
        let (ids, mask) = (i64s("input_ids"), i64s("attention_mask"));
        let batch = models::t5::TokenBatch {
            ids: ids.chunks(l).map(<[u32]>::to_vec).collect(),
            mask: mask.chunks(l).map(<[u32]>::to_vec).collect(),
        };
        let y = enc.encode(&batch).unwrap();
        let e = rel(&y, &f32s(&io, "last_hidden_state"), |r| mask[r] == 1, 64);
        eprintln!("t5 bf16 weights: max rel err {e:.2e}");
        assert!(e <= 3e-2 && e > 1e-6, "{e:e}");

        convert(&fixtures().join("dinov2"), &tmp.join("dino"), false);
        let m = models::dinov2::Dinov2::load(&ctx, &tmp.join("dino")).unwrap();
        let io_b = std::fs::read(fixtures().join("dinov2/io.safetensors")).unwrap();
        let io = SafeTensors::deserialize(&io_b).unwrap();
        let px = ctx
            .upload_f32(&[2, 3, 224, 224], &f32s(&io, "pixel_values"))
            .unwrap();
        let (y, _) = m.encode(&px).unwrap();
        let e = rel(&y, &f32s(&io, "last_hidden_state"), |_| true, 48);
        eprintln!("dinov2 f16 weights: max rel err {e:.2e}");
        assert!(e <= 1e-2 && e > 1e-7, "{e:e}");
        let _ = std::fs::remove_dir_all(&tmp);
    });
}

//! DINOv2 parity with Hugging Face (transformers 4.53.3) on the fixtures: Dinov2Model (plain
//! bicubic position interpolation) and Dinov2WithRegistersModel (antialiased), 224×224 inputs
//! that need interpolation; every hidden state and the outputs within 1e-4 of max |ref|.

use testkit::fixtures;
use testkit::st::f32s;

use models::dinov2::{Dinov2, PosInterpolation};
use safetensors::SafeTensors;

fn rel(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .map(|(a, b)| {
            assert!(!a.is_nan());
            (a - b).abs()
        })
        .fold(0f32, f32::max)
        / scale
}

fn check(name: &str, interp: PosInterpolation, tokens: usize) {
    let ctx = testkit::ctx();
    let dir = fixtures().join(name);
    let mut m = Dinov2::load(&ctx, &dir).unwrap();
    assert_eq!(m.config.interpolation, interp);
    let bytes = std::fs::read(dir.join("io.safetensors")).unwrap();
    let io = SafeTensors::deserialize(&bytes).unwrap();
    let e = rel(
        &m.position_table(16, 16),
        &f32s(&io, "interpolated_pos_embed"),
    );
    eprintln!("{name} interpolated position table: {e:.2e}");
    assert!(e <= 1e-5, "{name} pos table {e:e}");
    let px = ctx
        .upload_f32(&[2, 3, 224, 224], &f32s(&io, "pixel_values"))
        .unwrap();
    let mut rec = ctx.recorder("dinov2 parity");
    let (y, hidden) = m.forward(&mut rec, &px, true).unwrap();
    let reads: Vec<_> = hidden
        .iter()
        .chain(std::iter::once(&y))
        .map(|t| rec.read(t))
        .collect();
    let sub = rec.submit();
    let got: Vec<Vec<f32>> = reads.into_iter().map(|r| r.wait().unwrap()).collect();
    eprintln!("{name}: {} dispatches, one submit", sub.dispatches);
    assert_eq!(y.shape(), &[2, tokens, m.config.hidden]);
    for k in 0..=m.config.layers {
        let e = rel(&got[k], &f32s(&io, &format!("hidden_states_{k}")));
        eprintln!("{name} hidden_states_{k}: {e:.2e}");
        assert!(e <= 1e-4, "{name} hidden_states_{k}: {e:e}");
    }
    let e = rel(&got[m.config.layers + 1], &f32s(&io, "last_hidden_state"));
    eprintln!("{name} last_hidden_state: {e:.2e}");
    assert!(e <= 1e-4);
    // a batch above the binding limit runs as sub-batches with identical results
    m.binding_limit = Some((tokens * 4 * m.config.hidden * 4) as u64);
    let mut rec = ctx.recorder("dinov2 sub-batches");
    let (y1, hidden1) = m.forward(&mut rec, &px, true).unwrap();
    let reads: Vec<_> = hidden1
        .iter()
        .chain(std::iter::once(&y1))
        .map(|t| rec.read(t))
        .collect();
    let split = rec.submit();
    // one image per pass: every layer recorded twice, plus the slices and concatenations
    assert!(
        split.dispatches > 2 * (sub.dispatches - 2),
        "{} vs {}",
        split.dispatches,
        sub.dispatches
    );
    for (k, r) in reads.into_iter().enumerate() {
        assert_eq!(r.wait().unwrap(), got[k], "{name}: sub-batched output {k}");
    }
    m.binding_limit = None;
    let (_, pooler) = m.encode(&px).unwrap();
    assert!(rel(&pooler, &f32s(&io, "pooler_output")) <= 1e-4);
}

#[test]
fn dinov2_matches_hugging_face() {
    testkit::on_each_adapter(|| {
        check("dinov2", PosInterpolation::Bicubic, 257);
    });
}

#[test]
fn dinov2_with_registers_matches_hugging_face() {
    testkit::on_each_adapter(|| {
        check("dinov2_reg", PosInterpolation::BicubicAntialias, 261);
    });
}

#[test]
fn bad_pixel_shapes_are_refused() {
    testkit::on_each_adapter(|| {
        let ctx = testkit::ctx();
        let m = Dinov2::load(&ctx, &fixtures().join("dinov2")).unwrap();
        let bad = ctx
            .upload_f32(&[1, 3, 220, 224], &vec![0.5; 3 * 220 * 224])
            .unwrap();
        let mut rec = ctx.recorder("bad");
        assert!(m
            .forward(&mut rec, &bad, false)
            .err()
            .unwrap()
            .to_string()
            .contains("not divisible by the patch size 14"));
        let bad = ctx
            .upload_f32(&[1, 4, 224, 224], &vec![0.5; 4 * 224 * 224])
            .unwrap();
        assert!(m
            .forward(&mut rec, &bad, false)
            .err()
            .unwrap()
            .to_string()
            .contains("(B, 3, H, W)"));
    });
}

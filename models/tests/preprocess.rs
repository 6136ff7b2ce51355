//! GPU preprocessing against the CPU twin of the same filter on robosuite's real frames
//! (../shared/libero/reference img0/img1, 224² and 256²): max error 1e-5 of max |ref|.

use std::path::PathBuf;

use models::preprocess::{Preprocess, Resize};

fn shared() -> PathBuf {
    std::env::var_os("PARAVLA_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
}

#[test]
fn gpu_preprocessing_matches_the_cpu_filter_on_libero_frames() {
    testkit::on_each_adapter(|| {
        let ctx = testkit::ctx();
        let mut frames = Vec::new();
        for img in ["img0", "img1"] {
            let bytes = std::fs::read(shared().join(format!("libero/reference/{img}.safetensors")))
                .unwrap();
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            for key in ["agentview_256", "robot0_eye_in_hand_256", "agentview_224"] {
                let t = st.tensor(key).unwrap();
                frames.push((format!("{img} {key}"), t.shape()[0], t.data().to_vec()));
            }
        }
        let modes = [
            (Resize::Bilinear, 224),
            (Resize::BilinearAntialias, 224),
            (Resize::Bicubic, 224),
            (Resize::BicubicAntialias, 224),
            (Resize::HfResize256Crop224, 224),
            (Resize::Bicubic, 256),
        ];
        for (mode, size) in modes {
            let pre = Preprocess::new(&ctx, mode, size);
            for (name, side, data) in &frames {
                // both cameras of two environments in one batch, as a policy step sends them
                let batch: Vec<u8> = data.iter().chain(data.iter().rev()).copied().collect();
                let t = ctx.upload_rgb8(2, *side, *side, &batch).unwrap();
                let mut rec = ctx.recorder("pre");
                let y = pre.record(&mut rec, &t, 2, *side, *side).unwrap();
                rec.submit();
                let got = ctx.read_f32(&y).unwrap();
                let (rows, cols) = pre.host_taps(*side, *side);
                let want = engine::reference::resample_normalize(
                    &batch, 2, *side, *side, &rows, &cols, pre.mean, pre.std,
                );
                let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
                let err = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max)
                    / scale;
                assert!(err <= 1e-5, "{mode:?} {size} on {name}: {err:e}");
                assert_eq!(y.shape(), &[2, 3, size, size]);
            }
        }
    });
}

#[test]
fn hf_path_on_a_256_frame_is_a_centre_crop() {
    testkit::on_each_adapter(|| {
        // BitImageProcessor: resize to 256 is a no-op on 256² frames, then rows/cols 16..239 are kept
        let pre_taps = models::preprocess::axis_taps(Resize::HfResize256Crop224, 256, 256, 224);
        assert_eq!(pre_taps.len(), 224);
        assert_eq!(pre_taps[0], vec![(16, 1.0)]);
        assert_eq!(pre_taps[223], vec![(239, 1.0)]);
    });
}

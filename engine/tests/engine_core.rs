//! The recorder, pool, pipeline cache and error reporting.

use testkit::*;

use engine::ops::{self, Activation, Epilogue};
use engine::reference as cpu;

#[test]
fn a_chain_of_ops_is_one_submit_with_counted_dispatches() {
    on_each_adapter(|| {
        // 12 dependent dispatches in one compute pass: wgpu must order them (storage barriers).
        let c = ctx();
        let (m, d) = (7, 65);
        let mut r = rng(1);
        let x = rand_vec(&mut r, m * d, 1.0);
        let ws: Vec<Vec<f32>> = (0..4).map(|_| rand_vec(&mut r, d * d, 0.2)).collect();
        let norm_w = rand_vec(&mut r, d, 1.0);
        let xt = c.upload_f32(&[m, d], &x).unwrap();
        let wts: Vec<_> = ws
            .iter()
            .map(|w| c.upload_f32(&[d, d], w).unwrap())
            .collect();
        let nwt = c.upload_f32(&[d], &norm_w).unwrap();
        let mut rec = c.recorder("chain");
        let mut h = xt.clone();
        let mut want = x.clone();
        for w in 0..4 {
            let n = ops::rms_norm(&mut rec, &h, &nwt, 1e-6).unwrap();
            let f = ops::linear(
                &mut rec,
                &n,
                &wts[w],
                None,
                Epilogue {
                    act: Activation::Gelu,
                    residual: Some(&h),
                    ..Default::default()
                },
            )
            .unwrap();
            h = ops::scale(&mut rec, &f, 0.9, 0.01).unwrap();
            let nn = cpu::norm(&want, d, ops::NormKind::T5Rms, Some(&norm_w), None, 1e-6);
            let ff: Vec<f32> = cpu::linear(&nn, m, d, &ws[w], d, None, Activation::Gelu)
                .iter()
                .zip(&want)
                .map(|(a, b)| a + b)
                .collect();
            want = cpu::unary(&ff, Activation::Identity, 0.9, 0.01);
        }
        assert_eq!(rec.dispatches(), 12);
        let out = rec.read(&h);
        let sub = rec.submit();
        assert_eq!(sub.dispatches, 12);
        assert_close(&out.wait().unwrap(), &want, 1e-5, "chain");
    });
}

#[test]
fn pipelines_are_compiled_once() {
    on_each_adapter(|| {
        // its own context: parallel tests compile pipelines into the shared one
        let c = &engine::Context::new(&Default::default()).unwrap();
        let x = c.upload_f32(&[3, 5], &[0.5; 15]).unwrap();
        let run = || {
            let mut rec = c.recorder("cache");
            let y = ops::softmax(&mut rec, &x, 1.3).unwrap();
            rec.submit();
            c.read_f32(&y).unwrap()
        };
        run();
        let n = c.pipeline_count();
        run();
        run();
        assert_eq!(c.pipeline_count(), n);
    });
}

#[test]
fn buffers_read_by_an_unsubmitted_recording_are_not_reused() {
    on_each_adapter(|| {
        // A is read by a recorded op, then dropped; B of the same size is uploaded before the
        // submit. If the pool handed A's buffer to B, the op would see B's data.
        let c = ctx();
        let n = 4096;
        let a_vals: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 + 1.0).collect();
        let a = c.upload_f32(&[n], &a_vals).unwrap();
        let mut rec = c.recorder("hazard");
        let y = ops::scale(&mut rec, &a, 2.0, 0.0).unwrap();
        drop(a);
        let b = c.upload_f32(&[n], &vec![-7.0; n]).unwrap();
        rec.submit();
        let want: Vec<f32> = a_vals.iter().map(|v| v * 2.0).collect();
        assert_close(&read(&y), &want, 0.0, "pool hazard");
        drop(b);
    });
}

#[test]
fn pool_reuses_freed_buffers() {
    on_each_adapter(|| {
        // its own context: other tests free buffers into the shared one concurrently
        let c = engine::Context::new(&Default::default()).unwrap();
        let t = c.empty(&[1000, 100], engine::DType::F32).unwrap();
        drop(t);
        let pooled = c.pooled_bytes();
        assert!(pooled >= 400_000, "{pooled}");
        let _t2 = c.empty(&[1000, 100], engine::DType::F32).unwrap();
        assert_eq!(
            c.pooled_bytes(),
            0,
            "the freed buffer should have been handed out again"
        );
    });
}

#[test]
fn errors_name_the_op_and_operand() {
    on_each_adapter(|| {
        let c = ctx();
        let x = c.upload_f32(&[4, 8], &[1.0; 32]).unwrap();
        let w = c.upload_f32(&[5, 7], &[1.0; 35]).unwrap();
        let mut rec = c.recorder("errors");
        let e = ops::linear(&mut rec, &x, &w, None, Epilogue::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("linear") && e.contains("K = 8") && e.contains("expects 7"),
            "{e}"
        );
        let e = ops::gated(&mut rec, &w, Activation::Silu)
            .unwrap_err()
            .to_string();
        assert!(e.contains("gated") && e.contains("even"), "{e}");
        let e = ops::scale(&mut rec, &x, 1.0, 0.0)
            .and_then(|y| ops::binary_into(&mut rec, &x, &w, ops::BinaryOp::Add, &y))
            .unwrap_err()
            .to_string();
        assert!(e.contains("broadcast"), "{e}");
        // an output that aliases an input is refused, not silently raced
        let e = ops::unary_into(&mut rec, &x, Activation::Relu, 1.0, 0.0, &x)
            .unwrap_err()
            .to_string();
        assert!(e.contains("aliases"), "{e}");
        // safetensors views: unsupported dtype names the tensor
        let bytes = vec![0u8; 8];
        let view =
            safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![1], &bytes).unwrap();
        let e = c
            .upload_view("encoder.block.0.weight", &view)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("encoder.block.0.weight") && e.contains("I64"),
            "{e}"
        );
    });
}

#[test]
fn safetensors_views_upload_in_their_dtype() {
    on_each_adapter(|| {
        let c = ctx();
        let vals: Vec<half::bf16> = (0..7)
            .map(|i| half::bf16::from_f32(i as f32 - 2.5))
            .collect();
        let bytes: Vec<u8> = bytemuck::cast_slice(&vals).to_vec();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::BF16, vec![7], &bytes)
            .unwrap();
        let t = c.upload_view("w", &view).unwrap();
        assert_eq!(t.dtype(), engine::DType::BF16);
        assert_eq!(
            read(&t),
            vals.iter().map(|v| v.to_f32()).collect::<Vec<_>>()
        );
    });
}

#[test]
fn a_frame_batch_larger_than_a_binding_is_refused_up_front() {
    let ctx = testkit::ctx();
    let lim = ctx.limits();
    let limit = lim.max_storage_buffer_binding_size.min(lim.max_buffer_size) as usize;
    let side = ((limit / 3) as f64).sqrt() as usize + 2;
    let bytes = vec![0u8; side * side * 3];
    let e = ctx
        .upload_rgb8(1, side, side, &bytes)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("{side}×{side} RGB")) && e.contains("more than this device binds"),
        "{e}"
    );
    // one just inside is accepted
    let side = ((limit / 3) as f64).sqrt() as usize / 4;
    ctx.upload_rgb8(1, side, side, &vec![0u8; side * side * 3])
        .unwrap();
}

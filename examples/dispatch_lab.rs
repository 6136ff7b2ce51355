//! lavapipe's cost per dispatch: N `fill`s of a small tensor recorded into one submit.
use std::time::Instant;
fn main() {
    let ctx = engine::Context::new(&engine::ContextOptions::default()).unwrap();
    for &len in &[64usize, 65536] {
        let ts: Vec<_> = (0..16)
            .map(|_| ctx.empty(&[len], engine::DType::F32).unwrap())
            .collect();
        for &n in &[100usize, 1000, 100, 1000] {
            let t = Instant::now();
            let mut rec = ctx.recorder("fills");
            for i in 0..n {
                engine::ops::fill(&mut rec, &ts[i % 16], i as f32).unwrap();
            }
            let r = rec.read(&ts[0]);
            rec.submit();
            r.wait().unwrap();
            let s = t.elapsed().as_secs_f64();
            println!(
                "{n:5} fills of {len:6} f32: {:.1} ms, {:.1} µs per dispatch",
                s * 1e3,
                s * 1e6 / n as f64
            );
        }
    }
}

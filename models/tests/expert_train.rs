//! The expert's training loss and gradients on the device against central finite differences of
//! the f64 CPU reference's loss (docs/models/expert.md, "Training"), every tensor element, on
//! small odd configurations: per-sample flow times, texts of different lengths (a key mask),
//! padded chunk steps, and each arrangement of adaptive sub-layers.

use models::checkpoint::Checkpoint;
use models::expert::{reference::HostExpert, Expert, ExpertConfig, Sample, TrainBatch};

use testkit::ctx;

fn tiny(adaptive: [bool; 4]) -> ExpertConfig {
    ExpertConfig {
        width: 12,
        heads: 3,
        blocks: 2,
        mlp_hidden: 20,
        chunk: 3,
        action_dim: 2,
        state_dim: 3,
        vis_dim: 6,
        txt_dim: 5,
        cameras: 2,
        adaptive,
        eps: 1e-6,
    }
}

fn randn(seed: u64, stream: u64, n: usize) -> Vec<f32> {
    engine::rng::normal(seed, stream, 0, n)
}

struct Data {
    vis: Vec<Vec<f32>>,
    text: Vec<Vec<f32>>,
    state: Vec<Vec<f32>>,
    actions: Vec<Vec<f32>>,
    noise: Vec<Vec<f32>>,
    t: Vec<f64>,
    pad: Vec<Vec<bool>>,
}

impl Data {
    fn new(c: &ExpertConfig, per_cam: usize, text_lens: &[usize], seed: u64) -> Data {
        let ca = c.chunk * c.action_dim;
        let n = text_lens.len();
        let each = |stream: u64, len: usize| -> Vec<Vec<f32>> {
            (0..n)
                .map(|i| randn(seed, stream * 100 + i as u64, len))
                .collect()
        };
        Data {
            vis: each(1, c.cameras * per_cam * c.vis_dim),
            text: text_lens
                .iter()
                .enumerate()
                .map(|(i, l)| randn(seed, 200 + i as u64, l * c.txt_dim))
                .collect(),
            state: each(3, c.state_dim),
            actions: each(4, ca),
            noise: each(5, ca),
            t: (0..n).map(|i| 0.15 + 0.7 * i as f64 / n as f64).collect(),
            // the second sample's last chunk step lies past its episode
            pad: (0..n)
                .map(|i| (0..c.chunk).map(|k| i == 1 && k == c.chunk - 1).collect())
                .collect(),
        }
    }

    fn samples(&self) -> Vec<Sample<'_>> {
        (0..self.t.len())
            .map(|i| Sample {
                vis: &self.vis[i],
                text: &self.text[i],
                state: &self.state[i],
                actions: &self.actions[i],
                noise: &self.noise[i],
                t: self.t[i],
                pad: &self.pad[i],
            })
            .collect()
    }
}

#[test]
fn gradients_match_finite_differences_of_the_reference() {
    testkit::on_each_adapter(|| {
        let patterns = [[true, false, false, true], [true; 4], [false; 4]];
        for (i, adaptive) in patterns.iter().enumerate() {
            let c = tiny(*adaptive);
            let tensors = models::random::expert_tensors(&c, 60 + i as u64, 0.1, 0.3);
            let ck = Checkpoint::from_tensors("random expert", &tensors).unwrap();
            let e = Expert::load(ctx(), &ck, c.heads, c.eps).unwrap();
            let mut host = HostExpert::new(&ck, c.heads, c.eps).unwrap();
            let data = Data::new(&c, 2, &[2, 4, 1], 70 + i as u64);
            let samples = data.samples();

            let batch = TrainBatch::new(ctx(), &c, &samples).unwrap();
            let grad = e.zeros_like().unwrap();
            let mut rec = ctx().recorder("expert loss and gradients");
            // poison the gradients, then zero them in the same recording
            for p in grad.params() {
                engine::ops::fill(&mut rec, p.tensor, f32::NAN).unwrap();
            }
            grad.zero(&mut rec).unwrap();
            let loss = e.loss_and_grads(&mut rec, &batch, &grad).unwrap();
            let loss = rec.read(&loss);
            rec.submit();
            let loss = loss.wait().unwrap()[0] as f64;
            let want = host.loss(&samples);
            println!("adaptive {adaptive:?}: loss {loss:.7} vs reference {want:.7}");
            assert!(
                (loss - want).abs() <= 1e-5 * want.abs(),
                "loss {loss} vs {want}"
            );

            let got = grad.tensors().unwrap();
            let h = 1e-5;
            let mut fd = Vec::with_capacity(got.len());
            for t in &got {
                let mut g = Vec::with_capacity(t.data.len());
                for j in 0..t.data.len() {
                    let w0 = host.w[&t.name][j];
                    host.w.get_mut(&t.name).unwrap()[j] = w0 + h;
                    let up = host.loss(&samples);
                    host.w.get_mut(&t.name).unwrap()[j] = w0 - h;
                    let down = host.loss(&samples);
                    host.w.get_mut(&t.name).unwrap()[j] = w0;
                    g.push((up - down) / (2.0 * h));
                }
                fd.push(g);
            }
            let scale = fd.iter().flatten().fold(0f64, |m, v| m.max(v.abs()));
            assert!(scale > 1e-2, "degenerate gradients ({scale})");
            let mut worst = (0.0, String::new());
            for (t, want) in got.iter().zip(&fd) {
                let tscale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
                let err = t
                    .data
                    .iter()
                    .zip(want)
                    .fold(0f64, |m, (g, w)| m.max((*g as f64 - w).abs()));
                assert!(
                    err <= 1e-4 * scale.max(tscale) && t.data.iter().all(|v| v.is_finite()),
                    "{}: max |GPU − FD| {err:.3e}, max |FD| {tscale:.3e} (all {scale:.3e})",
                    t.name
                );
                if err > worst.0 {
                    worst = (err, t.name.clone());
                }
                // a tensor the loss depends on must get a gradient
                if tscale > 1e-4 * scale {
                    let gmax = t.data.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
                    assert!(gmax > 0.5 * tscale, "{}: gradient vanished", t.name);
                }
            }
            println!(
                "  {} tensors, max |FD| {scale:.3e}, worst |GPU − FD| {:.3e} in {}",
                got.len(),
                worst.0,
                worst.1
            );
        }
    });
}

#[test]
fn a_batch_that_does_not_fit_is_named() {
    let c = tiny([true, false, false, true]);
    let data = Data::new(&c, 2, &[2, 3], 5);
    let mut samples = data.samples();
    let short = vec![0.0; 2];
    samples[1].state = &short;
    let err = TrainBatch::new(ctx(), &c, &samples)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("sample 1") && err.contains("state"), "{err}");
    samples[1].state = &data.state[1];
    samples[0].t = 1.5;
    let err = TrainBatch::new(ctx(), &c, &samples)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("sample 0") && err.contains("flow time"),
        "{err}"
    );
}

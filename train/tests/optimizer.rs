//! One optimiser step on the device: micro-batches give the whole batch's loss and update (they
//! share its denominator), and the step moves the weights the way AdamW's first step must
//! (every changed weight by about lr, against its gradient's sign).

use models::checkpoint::Checkpoint;
use models::expert::{Expert, ExpertConfig, Sample};
use testkit::ctx;
use train::config::OptimizerConfig;
use train::trainer::Optimizer;

fn small() -> ExpertConfig {
    ExpertConfig {
        width: 16,
        heads: 2,
        blocks: 1,
        mlp_hidden: 24,
        chunk: 4,
        action_dim: 3,
        state_dim: 2,
        vis_dim: 8,
        txt_dim: 6,
        cameras: 2,
        adaptive: [true, false, false, true],
        eps: 1e-6,
    }
}

struct Data {
    v: Vec<Vec<f32>>,
    pad: Vec<Vec<bool>>,
}

fn data(c: &ExpertConfig, n: usize) -> Data {
    let r = |s: u64, k: usize| engine::rng::normal(9, s, 0, k);
    let ca = c.chunk * c.action_dim;
    let mut v = Vec::new();
    let mut pad = Vec::new();
    for i in 0..n as u64 {
        v.push(r(10 * i, 2 * 3 * c.vis_dim));
        v.push(r(10 * i + 1, (1 + i as usize % 3) * c.txt_dim));
        v.push(r(10 * i + 2, c.state_dim));
        v.push(r(10 * i + 3, ca));
        v.push(r(10 * i + 4, ca));
        pad.push(
            (0..c.chunk)
                .map(|k| i % 2 == 1 && k + 1 == c.chunk)
                .collect(),
        );
    }
    Data { v, pad }
}

fn samples(d: &Data) -> Vec<Sample<'_>> {
    (0..d.pad.len())
        .map(|i| Sample {
            vis: &d.v[5 * i],
            text: &d.v[5 * i + 1],
            state: &d.v[5 * i + 2],
            actions: &d.v[5 * i + 3],
            noise: &d.v[5 * i + 4],
            t: 0.1 + 0.8 * i as f64 / d.pad.len() as f64,
            pad: &d.pad[i],
        })
        .collect()
}

fn step(micro: usize, lr: f64) -> (f32, Vec<f32>, Vec<f32>, Vec<f32>) {
    let c = small();
    let t = models::random::expert_tensors(&c, 5, 0.1, 0.3);
    let e = Expert::load(
        ctx(),
        &Checkpoint::from_tensors("e", &t).unwrap(),
        c.heads,
        c.eps,
    )
    .unwrap();
    let before: Vec<f32> = e
        .tensors()
        .unwrap()
        .into_iter()
        .flat_map(|t| t.data)
        .collect();
    let o = Optimizer::new(&e, &OptimizerConfig::default(), micro).unwrap();
    let d = data(&c, 5);
    let mut rec = ctx().recorder("step");
    let (loss, coef) = o
        .record_step(&mut rec, &e, &samples(&d), &[], lr, 1)
        .unwrap();
    let (rl, rc) = (rec.read(&loss), rec.read(&coef));
    rec.submit();
    let (l, cf) = (rl.wait().unwrap()[0], rc.wait().unwrap());
    let after: Vec<f32> = e
        .tensors()
        .unwrap()
        .into_iter()
        .flat_map(|t| t.data)
        .collect();
    let grad: Vec<f32> = o
        .grads
        .tensors()
        .unwrap()
        .into_iter()
        .flat_map(|t| t.data)
        .collect();
    let norm = grad.iter().map(|g| (*g as f64).powi(2)).sum::<f64>().sqrt();
    assert!(
        (cf[0] as f64 - norm).abs() <= 1e-5 * norm,
        "norm {} vs {norm}",
        cf[0]
    );
    let factor = (10.0 / (norm + 1e-6)).min(1.0);
    assert!(
        (cf[1] as f64 - factor).abs() <= 1e-5,
        "factor {} vs {factor}",
        cf[1]
    );
    (l, grad, before, after)
}

#[test]
fn micro_batches_give_the_batch_step() {
    testkit::on_each_adapter(|| {
        let (l0, g0, _, a0) = step(0, 1e-3);
        for micro in [1, 2, 3] {
            let (l, g, _, a) = step(micro, 1e-3);
            assert!(
                (l - l0).abs() <= 1e-6 * l0,
                "micro {micro}: loss {l} vs {l0}"
            );
            let scale = g0.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = g
                .iter()
                .zip(&g0)
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(
                err <= 1e-5 * scale,
                "micro {micro}: gradients differ by {err}"
            );
            // AdamW's first step is lr·g/(|g| + ε): equal gradients, equal steps, except where
            // the gradient is rounding noise (the key biases' exact gradient is 0)
            let err = a
                .iter()
                .zip(&a0)
                .zip(&g0)
                .filter(|(_, g)| g.abs() > 1e-5 * scale)
                .fold(0f32, |m, ((x, y), _)| m.max((x - y).abs()));
            assert!(err <= 1e-6, "micro {micro}: weights differ by {err}");
        }
    });
}

#[test]
fn the_first_adamw_step_moves_each_weight_by_lr_against_its_gradient() {
    testkit::on_each_adapter(|| {
        let lr = 1e-3;
        let (_, g, before, after) = step(0, lr);
        let mut moved = 0;
        for ((gi, b), a) in g.iter().zip(&before).zip(&after) {
            if gi.abs() > 1e-4 {
                let delta = (a - b) as f64;
                assert!(
                    (delta + lr * gi.signum() as f64).abs() < 1e-5,
                    "gradient {gi}: moved {delta}"
                );
                moved += 1;
            }
        }
        assert!(moved > g.len() / 2, "{moved} of {} weights moved", g.len());
    });
}

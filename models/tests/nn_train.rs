//! The gated MLP's backward (SwiGLU of SmolLM2 and of SmolVLA's expert, T5's gated GELU)
//! against central differences of an f64 implementation written here from its definition:
//! u = down(act(a) ⊙ b), [a | b] = up(n).

use engine::ops::Activation;
use models::nn::{Linear, Mlp};
use testkit::{ctx, rand_vec, read, rng};

fn act(x: f64, a: Activation) -> f64 {
    match a {
        Activation::Silu => x / (1.0 + (-x).exp()),
        Activation::GeluTanh => {
            0.5 * x
                * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
        }
        _ => unreachable!(),
    }
}

/// Σ r ⊙ u for weights up (2F, K), down (K2, F), inputs n (R, K).
fn loss(
    n: &[f64],
    up: &[f64],
    down: &[f64],
    r: &[f32],
    dims: (usize, usize, usize, usize),
    a: Activation,
) -> f64 {
    let (rows, k, f, k2) = dims;
    let mut total = 0.0;
    for i in 0..rows {
        let z: Vec<f64> = (0..2 * f)
            .map(|o| (0..k).map(|j| up[o * k + j] * n[i * k + j]).sum())
            .collect();
        let h: Vec<f64> = (0..f).map(|j| act(z[j], a) * z[f + j]).collect();
        for o in 0..k2 {
            let u: f64 = (0..f).map(|j| down[o * f + j] * h[j]).sum();
            total += r[i * k2 + o] as f64 * u;
        }
    }
    total
}

fn numeric(x: &[f64], f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let h = 1e-5 * x[i].abs().max(1.0);
            let v = x[i];
            x[i] = v + h;
            let p = f(&x);
            x[i] = v - h;
            let m = f(&x);
            x[i] = v;
            (p - m) / (2.0 * h)
        })
        .collect()
}

fn close(got: &[f32], want: &[f64], what: &str) {
    let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0f64, |m, (g, w)| m.max((*g as f64 - w).abs()));
    assert!(
        err <= 1e-4 * scale.max(1e-6),
        "{what}: {err:.3e} of max {scale:.3e}"
    );
}

#[test]
fn gated_mlp_backward_matches_finite_differences() {
    testkit::on_each_adapter(|| {
        for (case, &(rows, k, f, k2, a)) in [
            (5, 7, 6, 7, Activation::Silu),
            (9, 12, 10, 5, Activation::GeluTanh),
        ]
        .iter()
        .enumerate()
        {
            let mut r = rng(60 + case as u64);
            let c = ctx();
            let (n, up, down, dy) = (
                rand_vec(&mut r, rows * k, 1.0),
                rand_vec(&mut r, 2 * f * k, 0.5),
                rand_vec(&mut r, k2 * f, 0.5),
                rand_vec(&mut r, rows * k2, 1.0),
            );
            let lin = |w: &[f32], o: usize, i: usize| Linear {
                w: c.upload_f32(&[o, i], w).unwrap(),
                b: None,
            };
            let mlp = Mlp::Gated {
                up: lin(&up, 2 * f, k),
                down: lin(&down, k2, f),
                act: a,
            };
            let grad = mlp.zeros_like(c).unwrap();
            let nt = c.upload_f32(&[rows, k], &n).unwrap();
            let dyt = c.upload_f32(&[rows, k2], &dy).unwrap();
            let mut rec = c.recorder("gated mlp");
            let (_, tape) = mlp.forward_train(&mut rec, &nt).unwrap();
            let dn = mlp.backward(&mut rec, &tape, &dyt, &grad).unwrap();
            rec.submit();
            let Mlp::Gated {
                up: gu, down: gd, ..
            } = &grad
            else {
                unreachable!()
            };
            let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
            let (n64, up64, down64) = (f64s(&n), f64s(&up), f64s(&down));
            let dims = (rows, k, f, k2);
            close(
                &read(&dn),
                &numeric(&n64, |x| loss(x, &up64, &down64, &dy, dims, a)),
                &format!("case {case} dn"),
            );
            close(
                &read(&gu.w),
                &numeric(&up64, |x| loss(&n64, x, &down64, &dy, dims, a)),
                &format!("case {case} d up"),
            );
            close(
                &read(&gd.w),
                &numeric(&down64, |x| loss(&n64, &up64, x, &dy, dims, a)),
                &format!("case {case} d down"),
            );
        }
    });
}

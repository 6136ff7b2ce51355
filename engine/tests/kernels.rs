//! Every kernel against its CPU twin (engine::reference) on random odd shapes, outputs poisoned
//! with NaN before the run. f32 tolerance: 1e-5 of max |ref|.

use testkit::*;

use engine::ops::{self, Activation, Attention, Epilogue, Gate, Matmul, ModRows, NormKind, View};
use engine::reference::{self as cpu, Mat};
use engine::{DType, Tensor};

const TOL: f32 = 1e-5;
const ACTS: [Activation; 5] = [
    Activation::Identity,
    Activation::Relu,
    Activation::Gelu,
    Activation::GeluTanh,
    Activation::Silu,
];

#[test]
fn all_shaders_validate_with_naga() {
    engine::validate_all_shaders().unwrap();
}

#[test]
fn runs_on_the_expected_backend() {
    // CI installs lavapipe; the GL fallback lacks f16 and subgroups and must not be picked silently.
    let want = std::env::var("PARAVLA_EXPECT_BACKEND").unwrap_or_else(|_| "vulkan".into());
    let got = format!("{:?}", ctx().backend()).to_lowercase();
    assert_eq!(got, want, "adapter {:?}", ctx().adapter_info().name);
    // lavapipe's Vulkan driver has subgroups: CI tests the subgroup reductions on it
    if got == "vulkan" && ctx().adapter_info().name.contains("llvmpipe") {
        assert!(
            ctx().features().contains(wgpu::Features::SUBGROUP),
            "lavapipe (Vulkan) without subgroups"
        );
    }
}

fn linear_case(m: usize, n: usize, k: usize, act: Activation, seed: u64) {
    let mut r = rng(seed);
    let x = rand_vec(&mut r, m * k, 1.0);
    let w = rand_vec(&mut r, n * k, 0.5);
    let bias = rand_vec(&mut r, n, 0.5);
    let c = ctx();
    let (xt, wt, bt) = (
        c.upload_f32(&[m, k], &x).unwrap(),
        c.upload_f32(&[n, k], &w).unwrap(),
        c.upload_f32(&[n], &bias).unwrap(),
    );
    let y = poisoned(&[m, n]);
    let mut rec = c.recorder("linear");
    ops::linear_into(&mut rec, &xt, &wt, Some(&bt), Epilogue::act(act), &y).unwrap();
    rec.submit();
    let want = cpu::linear(&x, m, k, &w, n, Some(&bias), act);
    assert_close(
        &read(&y),
        &want,
        TOL,
        &format!("linear {m}x{n}x{k} {act:?}"),
    );
}

#[test]
fn linear_matches_reference_on_odd_shapes() {
    on_each_adapter(|| {
        let shapes = [
            (1, 1, 1),
            (7, 65, 33),
            (65, 7, 257),
            (257, 65, 129),
            (33, 257, 7),
            (1, 257, 65),
        ];
        for (i, &(m, n, k)) in shapes.iter().enumerate() {
            for (j, act) in ACTS.iter().enumerate() {
                if (i + j) % 2 == 0 || m * n * k < 10_000 {
                    linear_case(m, n, k, *act, (i * 10 + j) as u64);
                }
            }
        }
    });
}

#[test]
fn matmul_epilogue_scale_residual_alpha() {
    on_each_adapter(|| {
        let (m, n, k) = (65, 33, 129);
        let mut r = rng(11);
        let c = ctx();
        let x = rand_vec(&mut r, m * k, 1.0);
        let w = rand_vec(&mut r, n * k, 0.5);
        let bias = rand_vec(&mut r, n, 0.5);
        let scale = rand_vec(&mut r, n, 2.0);
        let res = rand_vec(&mut r, m * n, 3.0);
        let (xt, wt) = (
            c.upload_f32(&[m, k], &x).unwrap(),
            c.upload_f32(&[n, k], &w).unwrap(),
        );
        let (bt, st, rt) = (
            c.upload_f32(&[n], &bias).unwrap(),
            c.upload_f32(&[n], &scale).unwrap(),
            c.upload_f32(&[m, n], &res).unwrap(),
        );
        let y = poisoned(&[m, n]);
        let mut rec = c.recorder("epilogue");
        let epi = Epilogue {
            act: Activation::Gelu,
            scale: Some(&st),
            residual: Some(&rt),
            alpha: 0.125,
            ..Default::default()
        };
        ops::linear_into(&mut rec, &xt, &wt, Some(&bt), epi, &y).unwrap();
        rec.submit();
        let want = cpu::matmul(
            1,
            m,
            n,
            k,
            Mat::new(&x, k, 0),
            Mat::new(&w, k, 0),
            false,
            Some(&bias),
            Some(&scale),
            Some(Mat::new(&res, n, 0)),
            Activation::Gelu,
            0.125,
        );
        assert_close(&read(&y), &want, TOL, "layerscale + residual");
    });
}

#[test]
fn batched_nn_and_strided_views() {
    on_each_adapter(|| {
        // Q and K as column slices of one fused (B, L, 3D) tensor, scores = Q·Kᵀ batched (NT), then
        // an NN product with a (B, L, N) right operand; written into columns of a wider output.
        let (bt, l, d, n) = (3, 65, 24, 7);
        let mut r = rng(12);
        let c = ctx();
        let qkv = rand_vec(&mut r, bt * l * 3 * d, 1.0);
        let qkv_t = c.upload_f32(&[bt, l, 3 * d], &qkv).unwrap();
        let scores = poisoned(&[bt, l, l]);
        let mut rec = c.recorder("strided");
        let q = View {
            tensor: &qkv_t,
            offset: 0,
            row_stride: 3 * d,
            batch_stride: l * 3 * d,
        };
        let k = View { offset: d, ..q };
        let spec = Matmul {
            batch: bt,
            m: l,
            n: l,
            k: d,
            x: q,
            x_transposed: false,
            w: k,
            w_transposed: false,
            bias: None,
            scale: None,
            residual: None,
            gate: None,
            act: Activation::Identity,
            alpha: 0.5,
            accumulate: false,
            prologue: None,
        };
        ops::matmul_into(&mut rec, &spec, View::contiguous(&scores)).unwrap();
        let right = rand_vec(&mut r, bt * l * n, 1.0);
        let right_t = c.upload_f32(&[bt, l, n], &right).unwrap();
        let wide = poisoned(&[bt, l, n + 5]);
        let spec2 = Matmul {
            batch: bt,
            m: l,
            n,
            k: l,
            x: View::contiguous(&scores),
            x_transposed: false,
            w: View::contiguous(&right_t),
            w_transposed: true,
            bias: None,
            scale: None,
            residual: None,
            gate: None,
            act: Activation::Identity,
            alpha: 1.0,
            accumulate: false,
            prologue: None,
        };
        ops::matmul_into(
            &mut rec,
            &spec2,
            View {
                tensor: &wide,
                offset: 5,
                row_stride: n + 5,
                batch_stride: l * (n + 5),
            },
        )
        .unwrap();
        rec.submit();
        let qm = Mat {
            data: &qkv,
            offset: 0,
            row_stride: 3 * d,
            batch_stride: l * 3 * d,
        };
        let km = Mat { offset: d, ..qm };
        let want_s = cpu::matmul(
            bt,
            l,
            l,
            d,
            qm,
            km,
            false,
            None,
            None,
            None,
            Activation::Identity,
            0.5,
        );
        assert_close(&read(&scores), &want_s, TOL, "strided Q·Kᵀ");
        let want_o = cpu::matmul(
            bt,
            l,
            n,
            l,
            Mat::new(&want_s, l, l * l),
            Mat::new(&right, n, l * n),
            true,
            None,
            None,
            None,
            Activation::Identity,
            1.0,
        );
        let got = read(&wide);
        let got_o: Vec<f32> = got
            .chunks_exact(n + 5)
            .flat_map(|row| row[5..].to_vec())
            .collect();
        assert_close(&got_o, &want_o, TOL, "NN into column slice");
        // the 5 columns left of the slice were not touched
        assert!(got
            .chunks_exact(n + 5)
            .all(|row| row[..5].iter().all(|v| v.is_nan())));
    });
}

#[test]
fn bmm_with_shared_right_operand() {
    on_each_adapter(|| {
        let (bt, m, n, k) = (4, 7, 65, 33);
        let mut r = rng(13);
        let c = ctx();
        let a = rand_vec(&mut r, bt * m * k, 1.0);
        let w = rand_vec(&mut r, n * k, 1.0);
        let at = c.upload_f32(&[bt, m, k], &a).unwrap();
        let wt = c.upload_f32(&[1, n, k], &w).unwrap();
        let mut rec = c.recorder("bmm");
        let y = ops::bmm_nt(&mut rec, &at, &wt).unwrap();
        rec.submit();
        let want = cpu::matmul(
            bt,
            m,
            n,
            k,
            Mat::new(&a, k, m * k),
            Mat::new(&w, k, 0),
            false,
            None,
            None,
            None,
            Activation::Identity,
            1.0,
        );
        assert_close(&read(&y), &want, TOL, "bmm_nt shared");
    });
}

fn to_half(dtype: DType, w: &[f32]) -> (Tensor, Vec<f32>) {
    let c = ctx();
    match dtype {
        DType::F16 => {
            let h: Vec<half::f16> = w.iter().map(|&v| half::f16::from_f32(v)).collect();
            (
                c.upload_f16(&[w.len()], &h).unwrap(),
                h.iter().map(|v| v.to_f32()).collect(),
            )
        }
        DType::BF16 => {
            let h: Vec<half::bf16> = w.iter().map(|&v| half::bf16::from_f32(v)).collect();
            (
                c.upload_bf16(&[w.len()], &h).unwrap(),
                h.iter().map(|v| v.to_f32()).collect(),
            )
        }
        _ => unreachable!(),
    }
}

#[test]
fn half_precision_weights() {
    on_each_adapter(|| {
        // Against the decoded weights the error is accumulation only (1e-5); against the original
        // f32 weights the stated bound is 2e-3 for f16 and 1.6e-2 for bf16 (8 mantissa bits).
        for (dtype, loose) in [(DType::F16, 2e-3), (DType::BF16, 1.6e-2)] {
            for &(m, n, k) in &[(7, 65, 33), (65, 257, 129), (1, 7, 257)] {
                let mut r = rng(14 + m as u64);
                let c = ctx();
                let x = rand_vec(&mut r, m * k, 1.0);
                let w = rand_vec(&mut r, n * k, 0.5);
                let bias = rand_vec(&mut r, n, 0.5);
                let (wt, wd) = to_half(dtype, &w);
                let (bt, bd) = to_half(dtype, &bias);
                let wt = wt.reshape(&[n, k]).unwrap();
                let xt = c.upload_f32(&[m, k], &x).unwrap();
                let y = poisoned(&[m, n]);
                let mut rec = c.recorder("half");
                ops::linear_into(
                    &mut rec,
                    &xt,
                    &wt,
                    Some(&bt),
                    Epilogue::act(Activation::Silu),
                    &y,
                )
                .unwrap();
                rec.submit();
                let got = read(&y);
                assert_close(
                    &got,
                    &cpu::linear(&x, m, k, &wd, n, Some(&bd), Activation::Silu),
                    TOL,
                    &format!("{dtype:?} decoded {m}x{n}x{k}"),
                );
                assert_close(
                    &got,
                    &cpu::linear(&x, m, k, &w, n, Some(&bias), Activation::Silu),
                    loose,
                    &format!("{dtype:?} vs f32 {m}x{n}x{k}"),
                );
            }
        }
    });
}

fn view(t: &Tensor, offset: usize, row_stride: usize, batch_stride: usize) -> View<'_> {
    View {
        tensor: t,
        offset,
        row_stride,
        batch_stride,
    }
}

/// `spec` into a poisoned (B, M, N) output with the vec4 kernels on or off: the output and the
/// entry points dispatched. The switch is the shared test context's, and two tests toggle it:
/// a lock keeps one test's "off" from being turned back on by the other mid-recording.
fn run_matmul(c: &engine::Context, vec4: bool, spec: &Matmul<'_>) -> (Vec<f32>, Vec<&'static str>) {
    run_matmul_with(c, vec4, false, spec).0
}

/// `run_matmul` with the subgroup matmul (`matmul_vec4_sg`) on or off too; also whether it
/// could be on (the adapter's subgroups are 8 lanes). The switches are restored as the shared
/// context has them by default.
fn run_matmul_with(
    c: &engine::Context,
    vec4: bool,
    subgroups: bool,
    spec: &Matmul<'_>,
) -> ((Vec<f32>, Vec<&'static str>), bool) {
    static VEC4_SWITCH: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _held = VEC4_SWITCH.lock().unwrap_or_else(|e| e.into_inner());
    let default_sg = c.subgroup_matmul();
    c.set_vec4_matmul(vec4);
    let sg = c.set_subgroup_matmul(subgroups);
    let y = poisoned(&[spec.batch, spec.m, spec.n]);
    let mut rec = c.recorder("vec4 matmul");
    ops::matmul_into(&mut rec, spec, View::contiguous(&y)).unwrap();
    let entries = rec.dispatched_entries().to_vec();
    rec.submit();
    c.set_vec4_matmul(true);
    c.set_subgroup_matmul(default_sg);
    ((read(&y), entries), sg)
}

/// `matmul_vec4` (aligned NT products, vec4 loads along K) against the CPU twin and, bit for
/// bit, against the scalar-load `matmul` it replaces: f32, f16 and bf16 weights, odd M and N,
/// batched strided views with padded rows, the full epilogue; a view off the word grid takes the
/// scalar kernel. Where the adapter's subgroups are 8 lanes, `matmul_vec4_sg` (X's rows through
/// the subgroup) gives the same bits too, with LayerScale and the adaLN gate as well.
#[test]
fn vec4_matmul_matches_scalar_bits_and_reference() {
    on_each_adapter(|| {
        let c = ctx();
        let mut sg_ran = false;
        for dtype in [DType::F32, DType::F16, DType::BF16] {
            for (case, &(bt, m, n, k)) in [
                (1, 7, 65, 40),
                (3, 65, 33, 136),
                (1, 1, 257, 8),
                (2, 33, 7, 264),
            ]
            .iter()
            .enumerate()
            {
                let mut r = rng(40 + case as u64);
                // rows padded by 8 elements, the views starting 8 in: aligned for every dtype
                let (xrs, wrs, off) = (k + 8, k + 8, 8);
                let x = rand_vec(&mut r, off + bt * m * xrs, 1.0);
                let w = rand_vec(&mut r, off + bt * n * wrs, 0.5);
                let bias = rand_vec(&mut r, n, 0.5);
                let res = rand_vec(&mut r, bt * m * n, 1.0);
                let xt = c.upload_f32(&[x.len()], &x).unwrap();
                let (wt, wd) = if dtype == DType::F32 {
                    (c.upload_f32(&[w.len()], &w).unwrap(), w.clone())
                } else {
                    to_half(dtype, &w)
                };
                let bt_ = c.upload_f32(&[n], &bias).unwrap();
                let rt = c.upload_f32(&[bt, m, n], &res).unwrap();
                // LayerScale and an adaLN gate (one row per output row) for the subgroup kernel
                let gt = c
                    .upload_f32(&[m, n], &rand_vec(&mut r, m * n, 1.0))
                    .unwrap();
                let sc = c.upload_f32(&[n], &rand_vec(&mut r, n, 1.0)).unwrap();
                let gate = Gate {
                    tensor: &gt,
                    offset: 0,
                    row_stride: n,
                    group: 1,
                };
                let spec = Matmul {
                    bias: Some(&bt_),
                    residual: Some(View::contiguous(&rt)),
                    act: Activation::Gelu,
                    alpha: 0.5,
                    ..Matmul::nt(
                        bt,
                        m,
                        n,
                        k,
                        view(&xt, off, xrs, m * xrs),
                        view(&wt, off, wrs, n * wrs),
                    )
                };
                let run = |vec4: bool, spec: &Matmul<'_>| run_matmul(c, vec4, spec);
                let what = format!("{dtype:?} {bt}x{m}x{n}x{k}");
                let (fast, e) = run(true, &spec);
                assert_eq!(e, ["matmul_vec4"], "{what}: the aligned product's kernel");
                let (slow, e) = run(false, &spec);
                assert_eq!(e, ["matmul"], "{what}: vec4 off");
                assert!(
                    fast.iter()
                        .zip(&slow)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{what}: matmul_vec4 and matmul differ in bits"
                );
                // X's rows through subgroups of 8, where the adapter has them (lavapipe)
                if let ((sub, e), true) = run_matmul_with(c, true, true, &spec) {
                    assert_eq!(e, ["matmul_vec4_sg"], "{what}: subgroups on");
                    assert!(
                        sub.iter()
                            .zip(&slow)
                            .all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{what}: matmul_vec4_sg and matmul differ in bits"
                    );
                    let gated = Matmul {
                        gate: Some(gate),
                        scale: Some(&sc),
                        ..spec
                    };
                    let ((a, e), _) = run_matmul_with(c, true, true, &gated);
                    assert_eq!(e, ["matmul_vec4_sg"], "{what}: gated");
                    let (b, _) = run(false, &gated);
                    assert!(
                        a.iter().zip(&b).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{what}: matmul_vec4_sg with scale and gate"
                    );
                    sg_ran = true;
                }
                let want = cpu::matmul(
                    bt,
                    m,
                    n,
                    k,
                    Mat::new(&x[off..], xrs, m * xrs),
                    Mat::new(&wd[off..], wrs, n * wrs),
                    false,
                    Some(&bias),
                    None,
                    Some(Mat::new(&res, n, m * n)),
                    Activation::Gelu,
                    0.5,
                );
                assert_close(&fast, &want, TOL, &what);
                // one element off the word grid: the scalar kernel, the same values shifted
                let shifted = Matmul {
                    x: view(&xt, off + 1, xrs, m * xrs),
                    ..spec
                };
                let (_, e) = run(true, &shifted);
                assert_eq!(e, ["matmul"], "{what}: a misaligned X offset");
            }
        }
        // the subgroup kernel ran wherever the adapter's subgroups are 8 lanes (lavapipe)
        let i = c.adapter_info();
        let fits = c.features().contains(wgpu::Features::SUBGROUP)
            && i.subgroup_min_size == 8
            && i.subgroup_max_size == 8;
        assert_eq!(
            sg_ran, fits,
            "{}: subgroups {}..{}",
            i.name, i.subgroup_min_size, i.subgroup_max_size
        );
    });
}

/// `matmul_vec4_kn` and `_kn_xt` (NN products, W stored (K, N) read as vec4s along N; X as
/// `matmul` reads it, or stored (K, M) as vec4s along M) against the CPU twin and, bit for bit,
/// against the scalar-load `matmul`: batched strided views with padded rows, odd M and K, the
/// epilogue; X transposed with M off the word grid takes `_kn`, W off the grid `matmul`. With X
/// (M, K) on the word grid, or (K, M) with M a multiple of 4, and subgroups of 8,
/// `matmul_vec4_kn_sg` and `_kn_xt_sg` give the same bits (K not a multiple of 4 included).
#[test]
fn vec4_kn_matmul_matches_scalar_bits_and_reference() {
    on_each_adapter(|| {
        let c = ctx();
        let mut sg_ran = false;
        for (case, &(bt, m, n, k)) in [
            (1, 7, 64, 13),
            (2, 12, 36, 40),
            (1, 16, 4, 1),
            (3, 33, 8, 65),
            (2, 9, 132, 24),
            (2, 20, 132, 27),
        ]
        .iter()
        .enumerate()
        {
            // X (M, K) off the word grid, (K, M), or (M, K) on it (K a multiple of 4)
            for (x_transposed, x_aligned) in [(false, false), (true, false), (false, true)] {
                if x_aligned && k % 4 != 0 {
                    continue;
                }
                let mut r = rng(90 + case as u64);
                // W (K, N) rows padded by 4, from element 4; X (M, K) rows of k + 3 from 1, or
                // (K, M) rows padded by 4 from 4, or (M, K) rows padded by 4 from 4
                let (wrs, woff) = (n + 4, 4);
                let (xrs, xoff, xbs) = if x_transposed {
                    (m + 4, 4, k * (m + 4))
                } else if x_aligned {
                    (k + 4, 4, m * (k + 4))
                } else {
                    (k + 3, 1, m * (k + 3))
                };
                let x = rand_vec(&mut r, xoff + bt * xbs, 1.0);
                let w = rand_vec(&mut r, woff + bt * k * wrs, 0.5);
                let bias = rand_vec(&mut r, n, 0.5);
                let res = rand_vec(&mut r, bt * m * n, 1.0);
                let xt = c.upload_f32(&[x.len()], &x).unwrap();
                let wt = c.upload_f32(&[w.len()], &w).unwrap();
                let bt_ = c.upload_f32(&[n], &bias).unwrap();
                let rt = c.upload_f32(&[bt, m, n], &res).unwrap();
                let spec = Matmul {
                    bias: Some(&bt_),
                    residual: Some(View::contiguous(&rt)),
                    act: Activation::Gelu,
                    alpha: 0.5,
                    x_transposed,
                    w_transposed: true,
                    ..Matmul::nt(
                        bt,
                        m,
                        n,
                        k,
                        view(&xt, xoff, xrs, xbs),
                        view(&wt, woff, wrs, k * wrs),
                    )
                };
                let run = |vec4: bool, spec: &Matmul<'_>| run_matmul(c, vec4, spec);
                let what = format!("{bt}x{m}x{n}x{k} x_transposed {x_transposed}");
                let want_kernel = if x_transposed && m % 4 == 0 {
                    "matmul_vec4_kn_xt"
                } else {
                    "matmul_vec4_kn"
                };
                let (fast, e) = run(true, &spec);
                assert_eq!(e, [want_kernel], "{what}: the aligned product's kernel");
                let (slow, e) = run(false, &spec);
                assert_eq!(e, ["matmul"], "{what}: vec4 off");
                assert!(
                    fast.iter()
                        .zip(&slow)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{what}: {want_kernel} and matmul differ in bits"
                );
                // X on the word grid ((M, K), or (K, M) with M a multiple of 4): its rows
                // through subgroups of 8, where the adapter has them
                let sg_kernel = if x_aligned {
                    Some("matmul_vec4_kn_sg")
                } else if x_transposed && m % 4 == 0 {
                    Some("matmul_vec4_kn_xt_sg")
                } else {
                    None
                };
                if let Some(name) = sg_kernel {
                    if let ((sub, e), true) = run_matmul_with(c, true, true, &spec) {
                        assert_eq!(e, [name], "{what}: subgroups on");
                        assert!(
                            sub.iter()
                                .zip(&slow)
                                .all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{what}: {name} and matmul differ in bits"
                        );
                        sg_ran = true;
                    }
                }
                // the twin reads X as (M, K) rows: transpose the stored (K, M) ones
                let xm: Vec<f32> = if x_transposed {
                    (0..bt * m * k)
                        .map(|e| {
                            let (b, i, kk) = (e / (m * k), e / k % m, e % k);
                            x[xoff + b * xbs + kk * xrs + i]
                        })
                        .collect()
                } else {
                    x[xoff..].to_vec()
                };
                let (mrs, mbs) = if x_transposed { (k, m * k) } else { (xrs, xbs) };
                let want = cpu::matmul(
                    bt,
                    m,
                    n,
                    k,
                    Mat::new(&xm, mrs, mbs),
                    Mat::new(&w[woff..], wrs, k * wrs),
                    true,
                    Some(&bias),
                    None,
                    Some(Mat::new(&res, n, m * n)),
                    Activation::Gelu,
                    0.5,
                );
                assert_close(&fast, &want, TOL, &what);
                // W one element off the word grid: the scalar kernel
                let shifted = Matmul {
                    w: view(&wt, woff + 1, wrs, k * wrs),
                    ..spec
                };
                let (_, e) = run(true, &shifted);
                assert_eq!(e, ["matmul"], "{what}: a misaligned W offset");
            }
        }
        let i = c.adapter_info();
        let fits = c.features().contains(wgpu::Features::SUBGROUP)
            && i.subgroup_min_size == 8
            && i.subgroup_max_size == 8;
        assert_eq!(sg_ran, fits, "{}: matmul_vec4_kn_sg", i.name);
    });
}

struct AttnCase {
    batch: usize,
    lq: usize,
    lk: usize,
    heads: usize,
    hd: usize,
    bias: bool,
    mask: bool,
    causal: bool,
}

/// On the adapter's default kernels and on a GPU's choices (attention_rows on CPU adapters,
/// the key-parallel tiles elsewhere: both run on every adapter).
fn attention_case(cs: &AttnCase, seed: u64) {
    for c in [ctx(), gpu_defaults_ctx()] {
        attention_case_on(c, cs, seed);
    }
}

fn attention_case_on(c: &engine::Context, cs: &AttnCase, seed: u64) {
    let AttnCase {
        batch,
        lq,
        lk,
        heads,
        hd,
        ..
    } = *cs;
    let w = heads * hd;
    let mut r = rng(seed);
    let q = rand_vec(&mut r, batch * lq * w, 1.0);
    let k = rand_vec(&mut r, batch * lk * w, 1.0);
    let v = rand_vec(&mut r, batch * lk * w, 1.0);
    let bias = rand_vec(&mut r, batch * heads * lq * lk, 2.0);
    // keep at least one key per row visible
    let mask: Vec<u32> = (0..batch * lk)
        .map(|i| {
            if i % lk == 0 {
                1
            } else {
                (i * 7 % 3 != 0) as u32
            }
        })
        .collect();
    let (qt, kt, vt) = (
        c.upload_f32(&[batch, lq, w], &q).unwrap(),
        c.upload_f32(&[batch, lk, w], &k).unwrap(),
        c.upload_f32(&[batch, lk, w], &v).unwrap(),
    );
    let bt = c.upload_f32(&[batch, heads, lq, lk], &bias).unwrap();
    let mt = c.upload_u32(&[batch, lk], &mask).unwrap();
    let out = c
        .upload_f32(&[batch, lq, w], &vec![f32::NAN; batch * lq * w])
        .unwrap();
    let scale = 1.0 / (hd as f32).sqrt();
    let spec = Attention {
        batch,
        lq,
        lk,
        heads,
        kv_heads: heads,
        head_dim: hd,
        q: View::contiguous(&qt),
        k: View::contiguous(&kt),
        v: View::contiguous(&vt),
        scale,
        bias: cs.bias.then_some(&bt),
        key_mask: cs.mask.then_some(&mt),
        causal: cs.causal,
    };
    let mut rec = c.recorder("attention");
    ops::attention_into(&mut rec, &spec, View::contiguous(&out)).unwrap();
    let kernel = rec.dispatched_entries()[0];
    let rows = c.row_attention() && hd <= ops::ROW_HEAD_DIM;
    assert_eq!(kernel, if rows { "attention_rows" } else { "attention" });
    rec.submit();
    let want = cpu::attention(
        &q,
        &k,
        &v,
        batch,
        lq,
        lk,
        heads,
        hd,
        scale,
        cs.bias.then_some(&bias[..]),
        cs.mask.then_some(&mask[..]),
        cs.causal,
    );
    assert_close(
        &c.read_f32(&out).unwrap(),
        &want,
        TOL,
        &format!(
            "{kernel} B{batch} Lq{lq} Lk{lk} H{heads} hd{hd} bias {} mask {} causal {}",
            cs.bias, cs.mask, cs.causal
        ),
    );
}

#[test]
fn attention_self_cross_bias_mask_causal() {
    on_each_adapter(|| {
        let cases = [
            AttnCase {
                batch: 1,
                lq: 1,
                lk: 1,
                heads: 1,
                hd: 1,
                bias: false,
                mask: false,
                causal: false,
            },
            AttnCase {
                batch: 2,
                lq: 7,
                lk: 65,
                heads: 3,
                hd: 24,
                bias: false,
                mask: false,
                causal: false,
            },
            AttnCase {
                batch: 2,
                lq: 65,
                lk: 65,
                heads: 2,
                hd: 64,
                bias: true,
                mask: true,
                causal: false,
            },
            AttnCase {
                batch: 1,
                lq: 7,
                lk: 257,
                heads: 2,
                hd: 65,
                bias: false,
                mask: true,
                causal: false,
            },
            AttnCase {
                batch: 3,
                lq: 33,
                lk: 33,
                heads: 1,
                hd: 7,
                bias: true,
                mask: false,
                causal: true,
            },
            AttnCase {
                batch: 1,
                lq: 16,
                lk: 70,
                heads: 2,
                hd: 256,
                bias: false,
                mask: false,
                causal: true,
            },
            AttnCase {
                batch: 1,
                lq: 5,
                lk: 129,
                heads: 4,
                hd: 129,
                bias: true,
                mask: true,
                causal: true,
            },
        ];
        for (i, cs) in cases.iter().enumerate() {
            attention_case(cs, 100 + i as u64);
        }
    });
}

#[test]
fn attention_reads_fused_qkv_columns() {
    on_each_adapter(|| {
        let (batch, l, heads, hd) = (2, 17, 3, 8);
        let w = heads * hd;
        let mut r = rng(20);
        let c = ctx();
        let qkv = rand_vec(&mut r, batch * l * 3 * w, 1.0);
        let t = c.upload_f32(&[batch, l, 3 * w], &qkv).unwrap();
        let q = View {
            tensor: &t,
            offset: 0,
            row_stride: 3 * w,
            batch_stride: l * 3 * w,
        };
        let spec = Attention {
            batch,
            lq: l,
            lk: l,
            heads,
            kv_heads: heads,
            head_dim: hd,
            q,
            k: View { offset: w, ..q },
            v: View { offset: 2 * w, ..q },
            scale: 0.3,
            bias: None,
            key_mask: None,
            causal: false,
        };
        let out = poisoned(&[batch, l, w]);
        let mut rec = c.recorder("fused");
        ops::attention_into(&mut rec, &spec, View::contiguous(&out)).unwrap();
        rec.submit();
        let split = |part: usize| -> Vec<f32> {
            qkv.chunks_exact(3 * w)
                .flat_map(|row| row[part * w..(part + 1) * w].to_vec())
                .collect()
        };
        let want = cpu::attention(
            &split(0),
            &split(1),
            &split(2),
            batch,
            l,
            l,
            heads,
            hd,
            0.3,
            None,
            None,
            false,
        );
        assert_close(&read(&out), &want, TOL, "fused qkv");
    });
}

#[test]
fn norms_match_reference() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            let c = ctx();
            let kinds = [
                NormKind::LayerNorm,
                NormKind::T5Rms,
                NormKind::GemmaRms,
                NormKind::LayerNormPlain,
            ];
            let mut seed = 30;
            for &(rows, d) in &[(1, 1), (7, 65), (65, 257), (3, 1024), (257, 7)] {
                for kind in kinds {
                    seed += 1;
                    let mut r = rng(seed);
                    // offset rows so the mean matters
                    let x: Vec<f32> = rand_vec(&mut r, rows * d, 2.0)
                        .iter()
                        .map(|v| v + 0.7)
                        .collect();
                    let w = rand_vec(&mut r, d, 1.5);
                    let b = rand_vec(&mut r, d, 0.5);
                    let (xt, wt, bt) = (
                        c.upload_f32(&[rows, d], &x).unwrap(),
                        c.upload_f32(&[d], &w).unwrap(),
                        c.upload_f32(&[d], &b).unwrap(),
                    );
                    let y = poisoned(&[rows, d]);
                    let mut rec = c.recorder("norm");
                    ops::norm_into(&mut rec, &xt, kind, Some(&wt), Some(&bt), 1e-6, &y).unwrap();
                    rec.submit();
                    let want = cpu::norm(&x, d, kind, Some(&w), Some(&b), 1e-6);
                    assert_close(&read(&y), &want, TOL, &format!("{kind:?} {rows}x{d}"));
                }
            }
            // bf16 norm weights
            let mut r = rng(39);
            let (rows, d) = (7, 65);
            let x = rand_vec(&mut r, rows * d, 2.0);
            let w = rand_vec(&mut r, d, 1.5);
            let b = rand_vec(&mut r, d, 0.5);
            let (wt, wd) = to_half(DType::BF16, &w);
            let (bt, bd) = to_half(DType::BF16, &b);
            let xt = c.upload_f32(&[rows, d], &x).unwrap();
            let y = poisoned(&[rows, d]);
            let mut rec = c.recorder("norm bf16");
            ops::norm_into(
                &mut rec,
                &xt,
                NormKind::LayerNorm,
                Some(&wt),
                Some(&bt),
                1e-5,
                &y,
            )
            .unwrap();
            rec.submit();
            assert_close(
                &read(&y),
                &cpu::norm(&x, d, NormKind::LayerNorm, Some(&wd), Some(&bd), 1e-5),
                TOL,
                "bf16 LayerNorm",
            );
        })
    });
}

#[test]
fn row_kernels_launch_more_than_65535_workgroups() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            // 70,001 rows: one workgroup per row needs the 2-D workgroup grid.
            let (rows, d) = (70_001, 3);
            let mut r = rng(40);
            let c = ctx();
            let x = rand_vec(&mut r, rows * d, 3.0);
            let xt = c.upload_f32(&[rows, d], &x).unwrap();
            let y = poisoned(&[rows, d]);
            let mut rec = c.recorder("softmax rows");
            ops::softmax_into(&mut rec, &xt, 1.0, &y).unwrap();
            rec.submit();
            assert_close(
                &read(&y),
                &cpu::softmax(&x, d, 1.0),
                TOL,
                "softmax 70001 rows",
            );
        })
    });
}

#[test]
fn softmax_matches_reference() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            let c = ctx();
            for (i, &(rows, d)) in [(1, 1), (7, 65), (65, 257), (2, 1030)].iter().enumerate() {
                let mut r = rng(50 + i as u64);
                let x = rand_vec(&mut r, rows * d, 8.0);
                let xt = c.upload_f32(&[rows, d], &x).unwrap();
                let y = poisoned(&[rows, d]);
                let mut rec = c.recorder("softmax");
                ops::softmax_into(&mut rec, &xt, 0.5, &y).unwrap();
                rec.submit();
                assert_close(
                    &read(&y),
                    &cpu::softmax(&x, d, 0.5),
                    TOL,
                    &format!("softmax {rows}x{d}"),
                );
            }
        })
    });
}

#[test]
fn elementwise_unary_binary_gated() {
    on_each_adapter(|| {
        let c = ctx();
        for (i, &n) in [1usize, 7, 65, 257, 100_003].iter().enumerate() {
            let mut r = rng(60 + i as u64);
            let a = rand_vec(&mut r, n, 6.0);
            let at = c.upload_f32(&[n], &a).unwrap();
            for act in ACTS {
                let y = poisoned(&[n]);
                let mut rec = c.recorder("unary");
                ops::unary_into(&mut rec, &at, act, 1.5, -0.25, &y).unwrap();
                rec.submit();
                assert_close(
                    &read(&y),
                    &cpu::unary(&a, act, 1.5, -0.25),
                    TOL,
                    &format!("unary {act:?} n={n}"),
                );
            }
            let period = if n % 7 == 0 { 7 } else { n };
            let b = rand_vec(&mut r, period, 2.0);
            let bt = c.upload_f32(&[period], &b).unwrap();
            for (op, mul) in [(ops::BinaryOp::Add, false), (ops::BinaryOp::Mul, true)] {
                let y = poisoned(&[n]);
                let mut rec = c.recorder("binary");
                ops::binary_into(&mut rec, &at, &bt, op, &y).unwrap();
                rec.submit();
                assert_close(
                    &read(&y),
                    &cpu::binary(&a, &b, mul),
                    TOL,
                    &format!("{op:?} n={n} period {period}"),
                );
            }
        }
        let (rows, f) = (7, 65);
        let mut r = rng(69);
        let x = rand_vec(&mut r, rows * 2 * f, 3.0);
        let xt = c.upload_f32(&[rows, 2 * f], &x).unwrap();
        for act in [Activation::GeluTanh, Activation::Silu] {
            let mut rec = c.recorder("gated");
            let y = ops::gated(&mut rec, &xt, act).unwrap();
            rec.submit();
            assert_eq!(y.shape(), &[rows, f]);
            assert_close(
                &read(&y),
                &cpu::gated(&x, f, act),
                TOL,
                &format!("gated {act:?}"),
            );
        }
    });
}

#[test]
fn embedding_gather_all_dtypes() {
    on_each_adapter(|| {
        let c = ctx();
        let (vocab, d) = (257, 65);
        let mut r = rng(70);
        let table = rand_vec(&mut r, vocab * d, 1.0);
        let ids: Vec<u32> = vec![0, 256, 7, 7, 128, 1, 255];
        for dtype in [DType::F32, DType::F16, DType::BF16] {
            let (t, decoded) = match dtype {
                DType::F32 => (c.upload_f32(&[vocab, d], &table).unwrap(), table.clone()),
                _ => {
                    let (t, dec) = to_half(dtype, &table);
                    (t.reshape(&[vocab, d]).unwrap(), dec)
                }
            };
            let mut rec = c.recorder("embed");
            let y = ops::embedding(&mut rec, &ids, &t).unwrap();
            rec.submit();
            assert_close(
                &read(&y),
                &cpu::embedding(&ids, &decoded, d),
                0.0,
                &format!("embedding {dtype:?}"),
            );
        }
        let t = c.upload_f32(&[vocab, d], &table).unwrap();
        let mut rec = c.recorder("embed oob");
        let err = ops::embedding(&mut rec, &[3, 257], &t)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("token id 257 at position 1") && err.contains("257"),
            "{err}"
        );
    });
}

#[test]
fn patch_embedding_equals_direct_convolution() {
    on_each_adapter(|| {
        // Independent reference: a direct Conv2d (kernel = stride = p) loop, not im2col.
        let c = ctx();
        let (bt, ch, h, w, p, d) = (2, 3, 28, 42, 14, 65);
        let mut r = rng(80);
        let img = rand_vec(&mut r, bt * ch * h * w, 1.0);
        let wt = rand_vec(&mut r, d * ch * p * p, 0.1);
        let bias = rand_vec(&mut r, d, 0.5);
        let (gh, gw) = (h / p, w / p);
        let mut want = vec![0f32; bt * gh * gw * d];
        for b in 0..bt {
            for gy in 0..gh {
                for gx in 0..gw {
                    for o in 0..d {
                        let mut acc = bias[o] as f64;
                        for ci in 0..ch {
                            for ky in 0..p {
                                for kx in 0..p {
                                    acc += img[((b * ch + ci) * h + gy * p + ky) * w + gx * p + kx]
                                        as f64
                                        * wt[((o * ch + ci) * p + ky) * p + kx] as f64;
                                }
                            }
                        }
                        want[((b * gh + gy) * gw + gx) * d + o] = acc as f32;
                    }
                }
            }
        }
        let it = c.upload_f32(&[bt, ch, h, w], &img).unwrap();
        let wtt = c.upload_f32(&[d, ch, p, p], &wt).unwrap();
        let btt = c.upload_f32(&[d], &bias).unwrap();
        let mut rec = c.recorder("patch");
        let y = ops::patch_embed(&mut rec, &it, &wtt, Some(&btt)).unwrap();
        let cols = ops::im2col(&mut rec, &it, p).unwrap();
        rec.submit();
        assert_eq!(y.shape(), &[bt, gh * gw, d]);
        assert_close(&read(&y), &want, TOL, "patch embed");
        assert_close(
            &read(&cols),
            &cpu::im2col(&img, bt, ch, h, w, p),
            0.0,
            "im2col",
        );
        let mut rec = c.recorder("patch err");
        let bad = c
            .upload_f32(&[1, 3, 15, 14], &vec![1.0; 3 * 15 * 14])
            .unwrap();
        let err = ops::patch_embed(&mut rec, &bad, &wtt, Some(&btt))
            .unwrap_err()
            .to_string();
        assert!(err.contains("not divisible by the patch size 14"), "{err}");
    });
}

#[test]
fn transpose_slice_concat() {
    on_each_adapter(|| {
        let c = ctx();
        let shape = [2, 7, 5, 3];
        let mut r = rng(90);
        let x = rand_vec(&mut r, shape.iter().product(), 1.0);
        let xt = c.upload_f32(&shape, &x).unwrap();
        let mut rec = c.recorder("layout");
        let perms: [&[usize]; 3] = [&[0, 2, 1, 3], &[3, 2, 1, 0], &[1, 0, 3, 2]];
        let outs: Vec<_> = perms
            .iter()
            .map(|p| ops::transpose(&mut rec, &xt, p).unwrap())
            .collect();
        let sl = ops::slice(&mut rec, &xt, 1, 2, 4).unwrap();
        let y = c
            .upload_f32(&[2, 3, 5, 3], &rand_vec(&mut r, 90, 1.0))
            .unwrap();
        let cat = ops::concat(&mut rec, &[&xt, &y], 1).unwrap();
        let m2 = c
            .upload_f32(&[7, 65], &rand_vec(&mut r, 7 * 65, 1.0))
            .unwrap();
        let t2 = ops::transpose(&mut rec, &m2, &[1, 0]).unwrap();
        rec.submit();
        for (p, o) in perms.iter().zip(&outs) {
            assert_close(
                &read(o),
                &cpu::transpose(&x, &shape, p),
                0.0,
                &format!("transpose {p:?}"),
            );
        }
        assert_eq!(sl.shape(), &[2, 4, 5, 3]);
        assert_close(&read(&sl), &cpu::slice(&x, &shape, 1, 2, 4), 0.0, "slice");
        let yv = read(&y);
        assert_close(
            &read(&cat),
            &cpu::concat(&[(&x, &shape), (&yv, &[2, 3, 5, 3])], 1),
            0.0,
            "concat",
        );
        let m2v = read(&m2);
        assert_close(
            &read(&t2),
            &cpu::transpose(&m2v, &[7, 65], &[1, 0]),
            0.0,
            "2-D transpose",
        );
    });
}

#[test]
fn gpu_noise_is_bit_identical_to_cpu_twin() {
    on_each_adapter(|| {
        let c = ctx();
        for &(seed, stream, offset, n) in &[
            (7u64, 0u64, 0u64, 100_003usize),
            (u64::MAX, 1 << 40, 5, 1),
            (123, 9, (1 << 33) + 3, 4099),
        ] {
            let y = poisoned(&[n]);
            let mut rec = c.recorder("rng");
            ops::normal_into(&mut rec, seed, stream, offset, &y).unwrap();
            rec.submit();
            let got = read(&y);
            let want = engine::rng::normal(seed, stream, offset, n);
            let diff = got
                .iter()
                .zip(&want)
                .filter(|(g, w)| g.to_bits() != w.to_bits())
                .count();
            assert_eq!(diff, 0, "seed {seed} stream {stream} offset {offset}: {diff} of {n} values differ in bits (first: {:?} vs {:?})", got.first(), want.first());
        }
    });
}

#[test]
fn resample_normalize_matches_reference_on_odd_shapes() {
    on_each_adapter(|| {
        use rand::Rng;
        let c = ctx();
        for (i, &(b, h, w, oh, ow)) in [
            (1, 1, 1, 1, 1),
            (2, 7, 65, 5, 33),
            (3, 65, 7, 130, 9),
            (1, 257, 33, 224, 65),
        ]
        .iter()
        .enumerate()
        {
            let mut r = rng(300 + i as u64);
            let frames: Vec<u8> = (0..b * h * w * 3)
                .map(|_| r.random_range(0..=255u32) as u8)
                .collect();
            // random taps of varying width (the widest sets k; others are padded with zero weights)
            let taps =
                |r: &mut rand::rngs::StdRng, out: usize, inp: usize| -> Vec<Vec<(usize, f64)>> {
                    (0..out)
                        .map(|_| {
                            (0..r.random_range(1..=4))
                                .map(|_| (r.random_range(0..inp), r.random_range(-0.5..1.5)))
                                .collect()
                        })
                        .collect()
                };
            let (rows, cols) = (taps(&mut r, oh, h), taps(&mut r, ow, w));
            let k = rows.iter().chain(&cols).map(Vec::len).max().unwrap();
            let (mean, std) = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]);
            let ft = c.upload_rgb8(b, h, w, &frames).unwrap();
            let (rt, ct) = (
                c.upload_taps(&rows, k).unwrap(),
                c.upload_taps(&cols, k).unwrap(),
            );
            let mut rec = c.recorder("resample");
            let y = ops::resample_normalize(&mut rec, &ft, b, h, w, &rt, &ct, mean, std).unwrap();
            rec.submit();
            let want = cpu::resample_normalize(&frames, b, h, w, &rows, &cols, mean, std);
            assert_close(
                &read(&y),
                &want,
                TOL,
                &format!("resample {b}x{h}x{w} -> {oh}x{ow}"),
            );
        }
    });
}

#[test]
fn modulated_layer_norm_matches_reference() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            let c = ctx();
            for (i, &(groups, group, d)) in [(1, 1, 1), (3, 16, 65), (2, 7, 257), (5, 1, 384)]
                .iter()
                .enumerate()
            {
                let mut r = rng(400 + i as u64);
                let rows = groups * group;
                let x: Vec<f32> = rand_vec(&mut r, rows * d, 2.0)
                    .iter()
                    .map(|v| v + 0.3)
                    .collect();
                // modulation rows as a batched conditioning GEMM writes them: [.., shift, scale, gate, ..]
                let cols = 4 * d + 3;
                let m = rand_vec(&mut r, groups * cols, 0.8);
                let (xt, mt) = (
                    c.upload_f32(&[rows, d], &x).unwrap(),
                    c.upload_f32(&[groups, cols], &m).unwrap(),
                );
                let mut rec = c.recorder("adaln");
                let y = ops::modulated_layer_norm(
                    &mut rec,
                    &xt,
                    ModRows::contiguous(&mt),
                    group,
                    3 + d,
                    3 + 2 * d,
                    1e-6,
                )
                .unwrap();
                rec.submit();
                let want =
                    cpu::modulated_layer_norm(&x, d, &m, cols, group, 3 + d, 3 + 2 * d, 1e-6);
                assert_close(
                    &read(&y),
                    &want,
                    TOL,
                    &format!("adaLN {groups}x{group}x{d}"),
                );
            }
            let xt = c.upload_f32(&[6, 4], &[1.0; 24]).unwrap();
            let mt = c.upload_f32(&[2, 8], &[0.5; 16]).unwrap();
            let mut rec = c.recorder("adaln err");
            assert!(ops::modulated_layer_norm(
                &mut rec,
                &xt,
                ModRows::contiguous(&mt),
                4,
                0,
                4,
                1e-6
            )
            .unwrap_err()
            .to_string()
            .contains("whole groups"));
        })
    });
}

#[test]
fn matmul_gate_rows_per_group() {
    on_each_adapter(|| {
        // adaLN-zero: Y = (X·Wᵀ + b)·gate[row / group] + R, gate rows strided inside a wider
        // conditioning tensor (one row per environment, at a column offset).
        let c = ctx();
        for (i, &(groups, group, n, k)) in [
            (1, 1, 1, 1),
            (3, 16, 65, 33),
            (2, 7, 257, 7),
            (5, 1, 24, 129),
        ]
        .iter()
        .enumerate()
        {
            let mut r = rng(500 + i as u64);
            let m = groups * group;
            let x = rand_vec(&mut r, m * k, 1.0);
            let w = rand_vec(&mut r, n * k, 0.5);
            let bias = rand_vec(&mut r, n, 0.5);
            let res = rand_vec(&mut r, m * n, 2.0);
            let (stride, off) = (3 * n + 5, n + 2);
            let g = rand_vec(&mut r, groups * stride, 1.5);
            let (xt, wt, bt, rt, gt) = (
                c.upload_f32(&[m, k], &x).unwrap(),
                c.upload_f32(&[n, k], &w).unwrap(),
                c.upload_f32(&[n], &bias).unwrap(),
                c.upload_f32(&[m, n], &res).unwrap(),
                c.upload_f32(&[groups, stride], &g).unwrap(),
            );
            let y = poisoned(&[m, n]);
            let spec = Matmul {
                batch: 1,
                m,
                n,
                k,
                x: View::contiguous(&xt),
                x_transposed: false,
                w: View::contiguous(&wt),
                w_transposed: false,
                bias: Some(&bt),
                scale: None,
                residual: Some(View::contiguous(&rt)),
                gate: Some(Gate {
                    tensor: &gt,
                    offset: off,
                    row_stride: stride,
                    group,
                }),
                act: Activation::Identity,
                alpha: 1.0,
                accumulate: false,
                prologue: None,
            };
            let mut rec = c.recorder("gate");
            ops::matmul_into(&mut rec, &spec, View::contiguous(&y)).unwrap();
            rec.submit();
            let core = cpu::linear(&x, m, k, &w, n, Some(&bias), Activation::Identity);
            let want: Vec<f32> = (0..m * n)
                .map(|e| {
                    let (row, col) = (e / n, e % n);
                    (core[e] as f64 * g[off + (row / group) * stride + col] as f64 + res[e] as f64)
                        as f32
                })
                .collect();
            assert_close(
                &read(&y),
                &want,
                TOL,
                &format!("gate {groups}x{group} n {n} k {k}"),
            );
        }
    });
}

#[test]
fn modulated_layer_norm_reads_strided_rows() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            // the modulation rows of integration step s inside a (G, steps, width) tensor
            let c = ctx();
            let (groups, group, d, steps, s) = (3, 16, 65, 5, 3);
            let width = 3 * d + 1;
            let mut r = rng(510);
            let x = rand_vec(&mut r, groups * group * d, 2.0);
            let m = rand_vec(&mut r, groups * steps * width, 0.8);
            let (xt, mt) = (
                c.upload_f32(&[groups * group, d], &x).unwrap(),
                c.upload_f32(&[groups, steps, width], &m).unwrap(),
            );
            let rows = ModRows {
                tensor: &mt,
                offset: s * width,
                row_stride: steps * width,
            };
            let mut rec = c.recorder("adaln strided");
            let y = ops::modulated_layer_norm(&mut rec, &xt, rows, group, 1, 1 + d, 1e-6).unwrap();
            rec.submit();
            let picked: Vec<f32> = (0..groups)
                .flat_map(|g| m[(g * steps + s) * width..(g * steps + s + 1) * width].to_vec())
                .collect();
            let want = cpu::modulated_layer_norm(&x, d, &picked, width, group, 1, 1 + d, 1e-6);
            assert_close(&read(&y), &want, TOL, "adaLN strided rows");
            let mut rec = c.recorder("adaln strided err");
            let past = ModRows {
                offset: (s + 2) * width,
                ..rows
            };
            assert!(
                ops::modulated_layer_norm(&mut rec, &xt, past, group, 1, 1 + d, 1e-6)
                    .unwrap_err()
                    .to_string()
                    .contains("does not hold")
            );
        })
    });
}

/// Grouped-query attention (SmolLM2: 15 query heads over 5 key/value heads) against the CPU
/// twin, with the key mask and the causal offset, q/k/v read as column slices of one fused
/// projection row `[Q | K | V]` of (H + 2·KV)·hd values.
#[test]
fn grouped_query_attention_matches_reference() {
    on_each_adapter(|| {
        // (batch, lq, lk, heads, kv_heads, hd, mask, causal)
        let cases = [
            (1, 1, 1, 2, 1, 2, false, false),
            (2, 9, 9, 6, 2, 16, true, false),
            (3, 5, 13, 15, 5, 8, true, true),
            (1, 67, 67, 4, 4, 33, false, true),
            (2, 7, 70, 9, 3, 64, true, false),
        ];
        for (n, &(batch, lq, lk, heads, kv, hd, masked, causal)) in cases.iter().enumerate() {
            let mut r = rng(700 + n as u64);
            let c = ctx();
            let (w, kw) = (heads * hd, kv * hd);
            let q = rand_vec(&mut r, batch * lq * w, 1.0);
            let k = rand_vec(&mut r, batch * lk * kw, 1.0);
            let v = rand_vec(&mut r, batch * lk * kw, 1.0);
            let mask: Vec<u32> = (0..batch * lk)
                .map(|i| (i % lk == 0 || i * 5 % 7 != 0) as u32)
                .collect();
            // q in a row of its own with 3 leading columns; k and v side by side in one row
            let qrow = w + 3;
            let mut qbuf = vec![0f32; batch * lq * qrow];
            for (row, chunk) in q.chunks(w).enumerate() {
                qbuf[row * qrow + 3..row * qrow + 3 + w].copy_from_slice(chunk);
            }
            let mut kvbuf = vec![0f32; batch * lk * 2 * kw];
            for row in 0..batch * lk {
                kvbuf[row * 2 * kw..row * 2 * kw + kw].copy_from_slice(&k[row * kw..][..kw]);
                kvbuf[row * 2 * kw + kw..][..kw].copy_from_slice(&v[row * kw..][..kw]);
            }
            let qt = c.upload_f32(&[batch, lq, qrow], &qbuf).unwrap();
            let kvt = c.upload_f32(&[batch, lk, 2 * kw], &kvbuf).unwrap();
            let mt = c.upload_u32(&[batch, lk], &mask).unwrap();
            let out = poisoned(&[batch, lq, w]);
            let scale = 1.0 / (hd as f32).sqrt();
            let kview = View {
                tensor: &kvt,
                offset: 0,
                row_stride: 2 * kw,
                batch_stride: lk * 2 * kw,
            };
            let spec = Attention {
                batch,
                lq,
                lk,
                heads,
                kv_heads: kv,
                head_dim: hd,
                q: View {
                    tensor: &qt,
                    offset: 3,
                    row_stride: qrow,
                    batch_stride: lq * qrow,
                },
                k: kview,
                v: View {
                    offset: kw,
                    ..kview
                },
                scale,
                bias: None,
                key_mask: masked.then_some(&mt),
                causal,
            };
            let mut rec = c.recorder("gqa");
            ops::attention_into(&mut rec, &spec, View::contiguous(&out)).unwrap();
            rec.submit();
            let want = cpu::attention_grouped(
                &q,
                &k,
                &v,
                batch,
                lq,
                lk,
                heads,
                kv,
                hd,
                scale,
                None,
                masked.then_some(&mask[..]),
                causal,
            );
            assert_close(
                &read(&out),
                &want,
                TOL,
                &format!(
                    "gqa B{batch} Lq{lq} Lk{lk} H{heads}/{kv} hd{hd} mask {masked} causal {causal}"
                ),
            );
            // with kv_heads = heads it is the multi-head kernel: the twin agrees with itself
            if kv == heads {
                let mha = cpu::attention(
                    &q,
                    &k,
                    &v,
                    batch,
                    lq,
                    lk,
                    heads,
                    hd,
                    scale,
                    None,
                    masked.then_some(&mask[..]),
                    causal,
                );
                assert_eq!(mha, want);
            }
        }
        // a group that does not divide is refused, naming the heads
        let t = ctx().upload_f32(&[1, 1, 6], &[0.0; 6]).unwrap();
        let bad = Attention {
            batch: 1,
            lq: 1,
            lk: 1,
            heads: 3,
            kv_heads: 2,
            head_dim: 2,
            q: View::contiguous(&t),
            k: View::contiguous(&t),
            v: View::contiguous(&t),
            scale: 1.0,
            bias: None,
            key_mask: None,
            causal: false,
        };
        let mut rec = ctx().recorder("gqa bad");
        let e = ops::attention(&mut rec, &bad).unwrap_err().to_string();
        assert!(
            e.contains("2 key/value heads do not divide 3 query heads"),
            "{e}"
        );
    });
}

/// RoPE in place on the Q and K heads of a fused projection row (other columns untouched),
/// against the twin; and the table against lerobot's formula evaluated here in f64.
#[test]
fn rope_rotates_heads_in_place_like_reference() {
    on_each_adapter(|| {
        // (rows, heads, hd, offset, row_stride)
        let cases = [
            (1, 1, 2, 0, 2),
            (7, 3, 16, 5, 60),
            (65, 20, 64, 0, 1600),
            (33, 2, 6, 1, 20),
        ];
        for (n, &(rows, heads, hd, offset, rs)) in cases.iter().enumerate() {
            let mut r = rng(800 + n as u64);
            let x = rand_vec(&mut r, rows * rs, 1.0);
            let positions: Vec<i64> = (0..rows as i64).map(|p| (p * 37) % 211).collect();
            let table = ops::rope_table(&positions, hd, 10_000.0);
            for (row, &p) in positions.iter().enumerate() {
                for i in 0..hd / 2 {
                    let theta = p as f64 / 10_000f64.powf(2.0 * i as f64 / hd as f64);
                    let (c, s) = (
                        table[row * hd + i] as f64,
                        table[row * hd + hd / 2 + i] as f64,
                    );
                    assert!((c - theta.cos()).abs() < 1e-4 && (s - theta.sin()).abs() < 1e-4);
                }
            }
            let c = ctx();
            let xt = c.upload_f32(&[rows, rs], &x).unwrap();
            let tt = c.upload_f32(&[rows, hd], &table).unwrap();
            let mut rec = c.recorder("rope");
            ops::rope(&mut rec, &xt, &tt, heads, hd, offset, rs).unwrap();
            rec.submit();
            let want = cpu::rope(&x, &table, heads, hd, offset, rs, false);
            let got = read(&xt);
            assert_close(
                &got,
                &want,
                TOL,
                &format!("rope {rows}x{heads}x{hd} at {offset}"),
            );
            for row in 0..rows {
                for col in (0..rs).filter(|&j| j < offset || j >= offset + heads * hd) {
                    assert_eq!(got[row * rs + col], x[row * rs + col], "column {col} moved");
                }
            }
        }
        let t = ctx().upload_f32(&[2, 8], &[0.0; 16]).unwrap();
        let tab = ctx().upload_f32(&[2, 4], &[0.0; 8]).unwrap();
        let mut rec = ctx().recorder("rope bad");
        let e = ops::rope(&mut rec, &t, &tab, 2, 4, 1, 8)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not fit rows of 8"), "{e}");
    });
}

#[test]
fn adaln_prologue_in_the_gemm_matches_norm_then_gemm() {
    on_each_adapter(|| {
        // linear_modulated_into: (LN(x)·(1 + scale) + shift)·Wᵀ + b, gated residual; the modulation
        // rows of integration step `step` inside a (G, steps, width) tensor, as the expert reads
        // them. Fused (one dispatch) where the shape allows, else norm + GEMM (two): both against
        // the CPU twins, outputs poisoned.
        for c in [ctx(), gpu_defaults_ctx()] {
            for (i, &(groups, group, n, k, dtype, fused)) in [
                (1, 4, 1, 4, DType::F32, true),
                (3, 16, 65, 36, DType::F32, true),
                (2, 8, 257, 136, DType::F16, true),
                (5, 4, 37, 40, DType::BF16, true),
                (2, 16, 33, 12, DType::F16, false), // K not a multiple of 8 for halves
                (3, 6, 19, 20, DType::F32, false),  // group not a multiple of 4
                (2, 7, 9, 13, DType::F32, false),   // K not a multiple of 4
            ]
            .iter()
            .enumerate()
            {
                let mut r = rng(900 + i as u64);
                let m = groups * group;
                let x: Vec<f32> = rand_vec(&mut r, m * k, 1.0)
                    .iter()
                    .enumerate()
                    .map(|(e, v)| v + 3.0 * ((e / k) % 3) as f32) // rows with non-zero means
                    .collect();
                let w = rand_vec(&mut r, n * k, 0.5);
                let bias = rand_vec(&mut r, n, 0.5);
                let res = rand_vec(&mut r, m * n, 2.0);
                let (steps, step) = (3, 1);
                // per step: [shift (k) | scale (k) | gate (n)], padded to a multiple of 4
                let width = (2 * k + n).div_ceil(4) * 4;
                let modv = rand_vec(&mut r, groups * steps * width, 0.7);
                let (wt, wref) = match dtype {
                    DType::F32 => (c.upload_f32(&[n, k], &w).unwrap(), w.clone()),
                    DType::F16 => {
                        let h: Vec<half::f16> = w.iter().map(|&v| half::f16::from_f32(v)).collect();
                        (
                            c.upload_f16(&[n, k], &h).unwrap(),
                            h.iter().map(|v| v.to_f32()).collect(),
                        )
                    }
                    _ => {
                        let h: Vec<half::bf16> =
                            w.iter().map(|&v| half::bf16::from_f32(v)).collect();
                        (
                            c.upload_bf16(&[n, k], &h).unwrap(),
                            h.iter().map(|v| v.to_f32()).collect(),
                        )
                    }
                };
                let (xt, bt, rt, mt) = (
                    c.upload_f32(&[m, k], &x).unwrap(),
                    c.upload_f32(&[n], &bias).unwrap(),
                    c.upload_f32(&[m, n], &res).unwrap(),
                    c.upload_f32(&[groups, steps, width], &modv).unwrap(),
                );
                let rows = ModRows {
                    tensor: &mt,
                    offset: step * width,
                    row_stride: steps * width,
                };
                let mut rec = c.recorder("prologue");
                let epi = Epilogue {
                    residual: Some(&rt),
                    gate: Some(Gate {
                        tensor: &mt,
                        offset: step * width + 2 * k,
                        row_stride: steps * width,
                        group,
                    }),
                    ..Default::default()
                };
                let y = c.upload_f32(&[m, n], &vec![f32::NAN; m * n]).unwrap();
                let p = ops::Prologue {
                    rows,
                    group,
                    shift_col: 0,
                    scale_col: k,
                    eps: 1e-6,
                    affine: false,
                };
                ops::linear_modulated_into(&mut rec, &xt, p, &wt, Some(&bt), epi, &y).unwrap();
                let want_dispatches = if fused && c.norm_prologue() { 1 } else { 2 };
                assert_eq!(rec.dispatches(), want_dispatches, "case {i}: dispatches");
                rec.submit();
                let picked: Vec<f32> = (0..groups)
                    .flat_map(|g| {
                        modv[(g * steps + step) * width..(g * steps + step + 1) * width].to_vec()
                    })
                    .collect();
                let h = cpu::modulated_layer_norm(&x, k, &picked, width, group, 0, k, 1e-6);
                let core = cpu::linear(&h, m, k, &wref, n, Some(&bias), Activation::Identity);
                let want: Vec<f32> = (0..m * n)
                    .map(|e| {
                        let (row, col) = (e / n, e % n);
                        (core[e] as f64 * picked[(row / group) * width + 2 * k + col] as f64
                            + res[e] as f64) as f32
                    })
                    .collect();
                assert_close(
                    &c.read_f32(&y).unwrap(),
                    &want,
                    TOL,
                    &format!("prologue case {i}: {groups}x{group} n {n} k {k} {dtype:?}"),
                );
            }
        }
    });
}

/// `w` uploaded to `c` as `dtype`, with the values the GPU decodes.
fn upload_weights(
    c: &engine::Context,
    dtype: DType,
    shape: &[usize],
    w: &[f32],
) -> (Tensor, Vec<f32>) {
    match dtype {
        DType::F32 => (c.upload_f32(shape, w).unwrap(), w.to_vec()),
        DType::F16 => {
            let h: Vec<half::f16> = w.iter().map(|&v| half::f16::from_f32(v)).collect();
            (
                c.upload_f16(shape, &h).unwrap(),
                h.iter().map(|v| v.to_f32()).collect(),
            )
        }
        _ => {
            let h: Vec<half::bf16> = w.iter().map(|&v| half::bf16::from_f32(v)).collect();
            (
                c.upload_bf16(shape, &h).unwrap(),
                h.iter().map(|v| v.to_f32()).collect(),
            )
        }
    }
}

#[test]
fn attention_sublayer_matches_its_ops() {
    on_each_adapter(|| {
        // y = x + g ⊙ (attn(q, K, V)·Woᵀ + bo), q = norm(x)·Wqᵀ + bq (adaLN rows per sequence or
        // an affine LayerNorm) or the Q columns of a fused QKV: one dispatch on the GPU-defaults
        // context, against the CPU twin; outputs poisoned. Shapes: rows per workgroup not
        // dividing lq, the widest head, keys shared across the batch, masked keys.
        #[derive(Clone, Copy, PartialEq)]
        enum Q {
            AdaLn,
            Affine,
            Given,
        }
        // both kernels: vec4 loads where the widths allow (the default), scalar loads
        let scalar = testkit::fresh_ctx();
        scalar.set_fused_sublayers(true);
        scalar.set_vec4_matmul(false);
        for c in [gpu_defaults_ctx(), &scalar] {
            for (i, &(batch, lq, lk, heads, hd, d, q_kind, gate, mask, shared_kv, dtype)) in [
                (3, 30, 7, 3, 5, 300, Q::AdaLn, true, true, false, DType::F32),
                (
                    2,
                    9,
                    11,
                    2,
                    64,
                    40,
                    Q::Affine,
                    false,
                    false,
                    true,
                    DType::BF16,
                ),
                (
                    2,
                    70,
                    70,
                    4,
                    8,
                    24,
                    Q::Given,
                    true,
                    false,
                    false,
                    DType::F16,
                ),
                (1, 5, 3, 16, 4, 33, Q::AdaLn, false, true, false, DType::F16),
                (4, 17, 17, 5, 3, 7, Q::Given, false, true, false, DType::F32),
                (2, 40, 9, 4, 8, 36, Q::AdaLn, true, true, false, DType::F32),
            ]
            .iter()
            .enumerate()
            {
                let mut r = rng(1600 + i as u64);
                let inner = heads * hd;
                let x: Vec<f32> = rand_vec(&mut r, batch * lq * d, 1.0)
                    .iter()
                    .enumerate()
                    .map(|(e, v)| v + 2.0 * ((e / d) % 3) as f32) // rows with non-zero means
                    .collect();
                let xt = c.upload_f32(&[batch * lq, d], &x).unwrap();
                let (wo, wo_ref) =
                    upload_weights(c, dtype, &[d, inner], &rand_vec(&mut r, d * inner, 0.4));
                let (bo, bo_ref) = upload_weights(c, dtype, &[d], &rand_vec(&mut r, d, 0.3));
                let (wq, wq_ref) =
                    upload_weights(c, dtype, &[inner, d], &rand_vec(&mut r, inner * d, 0.4));
                let (bq, bq_ref) =
                    upload_weights(c, dtype, &[inner], &rand_vec(&mut r, inner, 0.3));
                // per sequence: [shift (d) | scale (d) | gate (d) | pad]; for the affine norm, one
                // [γ | β] row
                let width = 3 * d + 1;
                let modv = rand_vec(&mut r, batch * width, 0.6);
                let pair: Vec<f32> = rand_vec(&mut r, 2 * d, 0.5)
                    .iter()
                    .enumerate()
                    .map(|(e, v)| if e < d { 1.0 + v } else { *v })
                    .collect();
                let mt = c.upload_f32(&[batch, width], &modv).unwrap();
                let pt = c.upload_f32(&[2 * d], &pair).unwrap();
                // keys and values: the K and V columns of (B, lk, 3·inner) (Q first, read if Given);
                // shared: one (lk, 3·inner) for every sequence
                let kv_batches = if shared_kv { 1 } else { batch };
                let kv = rand_vec(&mut r, kv_batches * lk * 3 * inner, 1.0);
                let kvt = c.upload_f32(&[kv_batches * lk, 3 * inner], &kv).unwrap();
                let base = View {
                    tensor: &kvt,
                    offset: 0,
                    row_stride: 3 * inner,
                    batch_stride: if shared_kv { 0 } else { lk * 3 * inner },
                };
                let maskv: Vec<u32> = (0..batch * lk)
                    .map(|e| u32::from(e % lk == 0 || (e * 7 + i) % 3 != 0))
                    .collect();
                let maskt = c.upload_u32(&[batch, lk], &maskv).unwrap();
                let queries = match q_kind {
                    Q::AdaLn => ops::Queries::Projected {
                        norm: ops::Prologue {
                            rows: ModRows {
                                tensor: &mt,
                                offset: 0,
                                row_stride: width,
                            },
                            group: lq,
                            shift_col: 0,
                            scale_col: d,
                            eps: 1e-6,
                            affine: false,
                        },
                        w: &wq,
                        b: &bq,
                    },
                    Q::Affine => ops::Queries::Projected {
                        norm: ops::Prologue::layer_norm(&pt, d, 1e-5),
                        w: &wq,
                        b: &bq,
                    },
                    Q::Given => ops::Queries::Given(base),
                };
                let s = ops::AttentionSublayer {
                    batch,
                    lq,
                    lk,
                    heads,
                    head_dim: hd,
                    scale: 0.37,
                    x: &xt,
                    queries,
                    k: View {
                        offset: inner,
                        ..base
                    },
                    v: View {
                        offset: 2 * inner,
                        ..base
                    },
                    key_mask: mask.then_some(&maskt),
                    wo: &wo,
                    bo: &bo,
                    gate: gate.then_some(Gate {
                        tensor: &mt,
                        offset: 2 * d,
                        row_stride: width,
                        group: lq,
                    }),
                };
                // cases 1, 2 and 5 have whole quads (vec4 kernel), the others not (scalar)
                assert_eq!(s.vec4_fits(), [1, 2, 5].contains(&i), "case {i}: vec4 fit");
                let mut rec = c.recorder("sublayer");
                assert!(ops::sublayer_fuses(&rec, &s), "case {i} fuses");
                let y = c
                    .upload_f32(&[batch * lq, d], &vec![f32::NAN; batch * lq * d])
                    .unwrap();
                ops::attention_sublayer_into(&mut rec, &s, &y).unwrap();
                assert_eq!(rec.dispatches(), 1, "case {i}: one dispatch");
                rec.submit();

                let cols = |part: usize, batches: usize, len: usize| -> Vec<f32> {
                    (0..batch)
                        .flat_map(|b| {
                            let b = if batches == 1 { 0 } else { b };
                            (0..len).flat_map(move |j| {
                                let row = (b * len + j) * 3 * inner;
                                row + part * inner..row + (part + 1) * inner
                            })
                        })
                        .map(|e| kv[e])
                        .collect()
                };
                let shift: Vec<f32> = (0..batch)
                    .flat_map(|b| modv[b * width..][..d].to_vec())
                    .collect();
                let scale: Vec<f32> = (0..batch)
                    .flat_map(|b| modv[b * width + d..][..d].to_vec())
                    .collect();
                let gates: Vec<f32> = (0..batch)
                    .flat_map(|b| modv[b * width + 2 * d..][..d].to_vec())
                    .collect();
                let (gamma, beta) = pair.split_at(d);
                let given = cols(0, kv_batches, lk);
                let projected = match q_kind {
                    Q::AdaLn => Some((
                        cpu::SublayerNorm::AdaLn {
                            shift: &shift,
                            scale: &scale,
                        },
                        1e-6,
                        &wq_ref[..],
                        &bq_ref[..],
                    )),
                    Q::Affine => Some((
                        cpu::SublayerNorm::Affine { gamma, beta },
                        1e-5,
                        &wq_ref[..],
                        &bq_ref[..],
                    )),
                    Q::Given => None,
                };
                let want = cpu::attention_sublayer(
                    &x,
                    projected,
                    (q_kind == Q::Given).then_some(&given[..]),
                    &cols(1, kv_batches, lk),
                    &cols(2, kv_batches, lk),
                    mask.then_some(&maskv[..]),
                    &wo_ref,
                    &bo_ref,
                    gate.then_some(&gates[..]),
                    (batch, lq, lk, heads, hd, d),
                    0.37,
                );
                assert_close(
                    &c.read_f32(&y).unwrap(),
                    &want,
                    TOL,
                    &format!("sublayer case {i}"),
                );

                // the separate ops stay the default where the context says so, and a head wider than
                // the kernel's registers never fuses
                let plain = ctx().recorder("plain");
                assert_eq!(ops::sublayer_fuses(&plain, &s), ctx().fused_sublayers());
                let wide = ops::AttentionSublayer {
                    head_dim: ops::SUBLAYER_HEAD_DIM + 1,
                    ..s
                };
                assert!(!ops::sublayer_fuses(&rec_for(c), &wide));
            }
        }
    });
}

fn rec_for(c: &engine::Context) -> engine::Recorder {
    c.recorder("probe")
}

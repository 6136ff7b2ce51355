"""`paravla bench train`'s PyTorch side: one optimiser step of the same expert configuration
(the flow-matching loss, its gradient, global-norm clipping at 10 and torch.optim.AdamW) in
PyTorch eager on this machine's CPU, float32, on random features of the same shapes (2 x 257
visual tokens, every text of `--text-tokens` tokens). The model is the one of
tests/reference/expert_grad.py (written from docs/), batched; benches/train_expert_jax.py is
the same step in JAX.

usage: third_party/torch-reference/bin/python benches/train_expert_torch.py \\
           --config tiny|paper-a|paper-b --batch 8,32 [--text-tokens 24] [--repeat 3] [--threads N]
Prints one JSON object: ms per step for each batch.
"""

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(__file__))
import expert_params  # noqa: E402
from expert_params import A, C, CAMS, NV, PRESETS, S, SUBLAYERS  # noqa: E402



def params(preset, rng):
    p, _ = expert_params.params(preset, rng)
    return {k: torch.nn.Parameter(torch.from_numpy(v)) for k, v in p.items()}


def sincos(t, d):
    # openpi create_sinusoidal_pos_embedding, min period 4e-3, max 4, sin half first
    half = d // 2
    frac = torch.arange(half, dtype=torch.float64) / (half - 1)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    x = (2.0 * math.pi / period).float()[None, :] * t[:, None]
    return torch.cat([torch.sin(x), torch.cos(x)], dim=-1)


def attention(q, k, v, heads):
    b, lq, d = q.shape
    hd = d // heads
    split = lambda x: x.reshape(b, -1, heads, hd).transpose(1, 2)
    o = F.scaled_dot_product_attention(split(q), split(k), split(v))
    return o.transpose(1, 2).reshape(b, lq, d)


def velocity(p, preset, eps, vis, text, state, x, t):
    d, heads, blocks, _, dv, dt, adaptive = preset
    lin = lambda name, h: F.linear(h, p[name + ".weight"], p[name + ".bias"])
    per = vis.shape[1] // CAMS
    cam = p["vis.cam_embed"].repeat_interleave(per, 0)
    V = lin("vis.proj", F.layer_norm(vis + cam, (dv,), p["vis.norm.weight"], p["vis.norm.bias"], eps))
    T = lin("txt.proj", F.layer_norm(text, (dt,), p["txt.norm.weight"], p["txt.norm.bias"], eps))
    e_s = lin("state.fc2", F.silu(lin("state.fc1", state)))
    e_t = lin("time.fc2", F.silu(lin("time.fc1", sincos(t, d))))
    c = F.silu(e_t + e_s)
    X = lin("act.in_proj", x) + p["act.pos_embed"]
    for l in range(blocks):
        b = f"blocks.{l}."
        ada = lin(b + "ada", c) if any(adaptive) else None
        j = 0
        for s, name in enumerate(SUBLAYERS):
            if adaptive[s]:
                m = ada[:, None, j * 3 * d : (j + 1) * 3 * d]
                j += 1
                n = F.layer_norm(X, (d,), eps=eps) * (1.0 + m[..., d : 2 * d]) + m[..., :d]
                gate = m[..., 2 * d :]
            else:
                n = F.layer_norm(X, (d,), p[b + f"norm_{name}.weight"], p[b + f"norm_{name}.bias"], eps)
                gate = 1.0
            if name == "sa":
                out = attention(lin(b + "sa.q", n), lin(b + "sa.k", n), lin(b + "sa.v", n), heads)
            elif name in ("cv", "ct"):
                src = V if name == "cv" else T
                out = attention(lin(b + name + ".q", n), lin(b + name + ".k", src), lin(b + name + ".v", src), heads)
            else:
                out = lin(b + "mlp.fc2", F.gelu(lin(b + "mlp.fc1", n), approximate="tanh"))
            out = lin(b + name + ".o", out) if name != "mlp" else out
            X = X + gate * out
    fm = lin("final.ada", c)[:, None, :]
    n = F.layer_norm(X, (d,), eps=eps) * (1.0 + fm[..., d:]) + fm[..., :d]
    return lin("head", n)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--batch", default="8,32")
    ap.add_argument("--text-tokens", type=int, default=24)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    preset = PRESETS[a.config]
    rng = np.random.default_rng(0)
    p = params(preset, rng)
    opt = torch.optim.AdamW(p.values(), lr=1e-9, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-10)
    dv, dt = preset[4], preset[5]
    rows = []
    for b in [int(x) for x in a.batch.split(",")]:
        t32 = lambda *s: torch.from_numpy(rng.normal(size=s).astype(np.float32))
        vis, text, state = t32(b, NV, dv), t32(b, a.text_tokens, dt), t32(b, S)
        x_t, u = t32(b, C, A), t32(b, C, A)
        t = torch.from_numpy(np.linspace(0.05, 0.95, b).astype(np.float32))

        def step():
            opt.zero_grad(set_to_none=False)
            loss = ((velocity(p, preset, 1e-6, vis, text, state, x_t, t) - u) ** 2).mean()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(p.values(), 10.0)
            opt.step()
            return float(loss.detach())

        step()  # warm-up
        times = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
        ms = 1e3 * sorted(times)[len(times) // 2]
        rows.append({"batch": b, "ms_per_step": ms, "samples_per_s": b / ms * 1e3})
    print(json.dumps({"implementation": f"pytorch {torch.__version__} cpu (eager, f32)", "config": a.config,
                      "threads": a.threads, "rows": rows}))


if __name__ == "__main__":
    main()

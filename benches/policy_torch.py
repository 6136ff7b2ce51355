"""`paravla bench policy`'s PyTorch side: one ParaVLA control step in PyTorch eager, random
weights, on this machine's GPU (or CPU), for the ratio scripts/device-bench.sh reports.

The step is what `bench policy` times (models/src/bench.rs): DINOv2 (ViT-L/14 for paper-a and
paper-b; the tiny preset's 2 layers of width 48 for `tiny`) on the two 224 x 224 camera frames
of every environment, then the flow-matching expert's `--steps` Euler steps from noise with the
text given as features (`--text-tokens` tokens, as the per-task text cache serves them). The
expert is benches/train_expert_torch.py's `velocity` (the equations of docs/models/expert.md);
DINOv2 is Hugging Face's Dinov2Model written out in torch (pre-norm blocks with LayerScale,
exact GELU, eps 1e-6, the final LayerNorm), so only PyTorch is needed.

usage: python3 benches/policy_torch.py --config tiny|paper-a|paper-b --batch 1,16
           [--steps 20] [--text-tokens 64] [--repeat 3] [--device cuda|cpu] [--dtype f32|f16]
Prints one JSON object: median ms per control step for each batch.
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
import train_expert_torch  # noqa: E402
from expert_params import A, C, CAMS, PRESETS, S  # noqa: E402
from train_expert_torch import params as expert_params, velocity  # noqa: E402


def sincos(t, d):
    # train_expert_torch.sincos on t's device and dtype (its frequencies are made on the CPU)
    half = d // 2
    frac = torch.arange(half, dtype=torch.float64, device=t.device) / (half - 1)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    x = (2.0 * math.pi / period).to(t.dtype)[None, :] * t[:, None]
    return torch.cat([torch.sin(x), torch.cos(x)], dim=-1)


train_expert_torch.sincos = sincos  # velocity() looks it up in its module at each call

# hidden, layers, heads, mlp: DINOv2-L and the tiny preset's (models/src/paravla/init.rs)
VISION = {"paper-a": (1024, 24, 16, 4096), "paper-b": (1024, 24, 16, 4096), "tiny": (48, 2, 4, 192)}
PATCH, SIDE = 14, 224


def vision_params(cfg, gen, device, dtype):
    d, layers, _, mlp = cfg
    n = (SIDE // PATCH) ** 2 + 1
    r = lambda *s, std=0.02: (torch.randn(*s, generator=gen) * std).to(device, dtype)
    ones = lambda k: torch.ones(k, device=device, dtype=dtype)
    zeros = lambda k: torch.zeros(k, device=device, dtype=dtype)
    p = {"patch.w": r(d, 3, PATCH, PATCH), "patch.b": zeros(d), "cls": r(1, 1, d), "pos": r(1, n, d),
         "norm.w": ones(d), "norm.b": zeros(d), "layers": []}
    for _ in range(layers):
        p["layers"].append({
            "n1.w": ones(d), "n1.b": zeros(d), "qkv.w": r(3 * d, d), "qkv.b": zeros(3 * d),
            "o.w": r(d, d), "o.b": zeros(d), "ls1": ones(d) * 0.1,
            "n2.w": ones(d), "n2.b": zeros(d), "fc1.w": r(mlp, d), "fc1.b": zeros(mlp),
            "fc2.w": r(d, mlp), "fc2.b": zeros(d), "ls2": ones(d) * 0.1,
        })
    return p


def dinov2(p, cfg, px):
    d, _, heads, _ = cfg
    x = F.conv2d(px, p["patch.w"], p["patch.b"], stride=PATCH).flatten(2).transpose(1, 2)
    x = torch.cat([p["cls"].expand(x.shape[0], -1, -1), x], dim=1) + p["pos"]
    b, t, _ = x.shape
    for l in p["layers"]:
        h = F.layer_norm(x, (d,), l["n1.w"], l["n1.b"], 1e-6)
        q, k, v = F.linear(h, l["qkv.w"], l["qkv.b"]).reshape(b, t, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, t, d)
        x = x + l["ls1"] * F.linear(a, l["o.w"], l["o.b"])
        h = F.layer_norm(x, (d,), l["n2.w"], l["n2.b"], 1e-6)
        x = x + l["ls2"] * F.linear(F.gelu(F.linear(h, l["fc1.w"], l["fc1.b"])), l["fc2.w"], l["fc2.b"])
    return F.layer_norm(x, (d,), p["norm.w"], p["norm.b"], 1e-6)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="tiny", choices=sorted(VISION))
    ap.add_argument("--batch", default="1,16")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--text-tokens", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dtype", default="f32", choices=["f32", "f16"])
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dev, dtype = torch.device(a.device), {"f32": torch.float32, "f16": torch.float16}[a.dtype]
    preset, vcfg = PRESETS[a.config], VISION[a.config]
    ep = {k: v.detach().to(dev, dtype) for k, v in expert_params(preset, np.random.default_rng(0)).items()}
    gen = torch.Generator().manual_seed(0)
    vp = vision_params(vcfg, gen, dev, dtype)
    dt = preset[5]
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    rows = []
    for b in [int(x) for x in a.batch.split(",")]:
        r = lambda *s: torch.randn(*s, generator=gen).to(dev, dtype)
        frames, text, state, noise = r(b * CAMS, 3, SIDE, SIDE), r(b, a.text_tokens, dt), r(b, S), r(b, C, A)

        @torch.no_grad()
        def control_step():
            vis = dinov2(vp, vcfg, frames).reshape(b, -1, vcfg[0])
            x = noise
            for i in range(a.steps):  # Euler from t = 1 (noise) to 0, as the expert samples
                t = torch.full((b,), 1.0 - i / a.steps, device=dev, dtype=dtype)
                x = x - velocity(ep, preset, 1e-6, vis, text, state, x, t) / a.steps
            return x

        control_step()  # warm-up
        sync()
        times = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            out = control_step()
            sync()
            times.append(time.perf_counter() - t0)
        assert torch.isfinite(out.float()).all()
        rows.append({"batch": b, "ms_per_step": 1e3 * sorted(times)[len(times) // 2]})
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    print(json.dumps({"implementation": f"pytorch {torch.__version__} eager", "device": name, "dtype": a.dtype,
                      "config": a.config, "steps": a.steps, "text_tokens": a.text_tokens, "rows": rows}))


if __name__ == "__main__":
    main()

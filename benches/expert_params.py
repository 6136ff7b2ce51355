"""The expert configurations and random parameters (numpy, float32) that
benches/train_expert_jax.py and benches/train_expert_torch.py both time: the checkpoint's
tensor names (docs/paravla-checkpoint.md), linear weights N(0, 1/fan_in), zero biases, unit
norms, drawn in one order from `rng` so both benches train the same model."""

import numpy as np

SUBLAYERS = ["sa", "cv", "ct", "mlp"]
PRESETS = {
    # d, heads, blocks, mlp, Dv, Dt, adaptive (sa, cv, ct, mlp)
    "tiny": (64, 4, 2, 256, 48, 64, [True, False, False, True]),
    "paper-a": (384, 16, 8, 1536, 1024, 1024, [True, False, False, True]),
    "paper-b": (1024, 16, 8, 4096, 1024, 1024, [True, True, True, True]),
}
C, A, S, CAMS, NV = 16, 7, 8, 2, 2 * 257


def params(preset, rng):
    d, heads, blocks, mlp, dv, dt, adaptive = preset
    p = {}

    def lin(name, n, k):
        p[name + ".weight"] = (rng.normal(size=(n, k)) / np.sqrt(k)).astype(np.float32)
        p[name + ".bias"] = np.zeros(n, np.float32)

    def norm(name, n):
        p[name + ".weight"] = np.ones(n, np.float32)
        p[name + ".bias"] = np.zeros(n, np.float32)

    p["vis.cam_embed"] = (0.02 * rng.normal(size=(CAMS, dv))).astype(np.float32)
    norm("vis.norm", dv)
    lin("vis.proj", d, dv)
    norm("txt.norm", dt)
    lin("txt.proj", d, dt)
    lin("state.fc1", d, S)
    lin("state.fc2", d, d)
    lin("time.fc1", d, d)
    lin("time.fc2", d, d)
    lin("act.in_proj", d, A)
    p["act.pos_embed"] = (0.02 * rng.normal(size=(C, d))).astype(np.float32)
    n_ad = sum(adaptive)
    for l in range(blocks):
        b = f"blocks.{l}."
        if n_ad:
            lin(b + "ada", 3 * n_ad * d, d)
        for s, name in enumerate(SUBLAYERS):
            if not adaptive[s]:
                norm(b + f"norm_{name}", d)
        for att in ("sa", "cv", "ct"):
            for w in "qkvo":
                lin(b + f"{att}.{w}", d, d)
        lin(b + "mlp.fc1", mlp, d)
        lin(b + "mlp.fc2", d, mlp)
    lin("final.ada", 2 * d, d)
    lin("head", A, d)
    return p, heads

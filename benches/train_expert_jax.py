"""The CPU side of `paravla bench train`: one optimiser step of the same expert configuration
(the flow-matching loss, its gradient and an AdamW update) in JAX on this machine's CPU, jitted,
float32, on random features of the same shapes (2 x 257 visual tokens, every text of
`--text-tokens` tokens). The model is tests/reference/expert_grad.py's, written from docs/.

usage: train_expert_jax.py --config tiny|paper-a|paper-b --batch 8,32 [--text-tokens 24] [--repeat 3]
Prints one JSON object: ms per step for each batch.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "reference"))
sys.path.insert(0, os.path.dirname(__file__))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import expert_grad as ref  # noqa: E402

jax.config.update("jax_enable_x64", False)

from expert_params import C, A, S, NV, PRESETS  # noqa: E402
import expert_params  # noqa: E402


def params(preset, rng):
    p, heads = expert_params.params(preset, rng)
    return {k: jnp.asarray(v) for k, v in p.items()}, heads


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--batch", default="8,32")
    ap.add_argument("--text-tokens", type=int, default=24)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    preset = PRESETS[a.config]
    rng = np.random.default_rng(0)
    p, heads = params(preset, rng)
    cfg = {"heads": heads, "eps": 1e-6}
    d, dv, dt = preset[0], preset[4], preset[5]

    def loss_fn(p, vis, text, state, x_t, t, u):
        v = jax.vmap(lambda vi, te, st, x, tt: ref.velocity(p, cfg, vi, te, st, x, tt))(vis, text, state, x_t, t)
        return ((v - u) ** 2).mean()

    @jax.jit
    def step(p, m, v, k, vis, text, state, x_t, t, u):
        loss, g = jax.value_and_grad(loss_fn)(p, vis, text, state, x_t, t, u)
        norm = jnp.sqrt(sum((x**2).sum() for x in jax.tree_util.tree_leaves(g)))
        f = jnp.minimum(1.0, 10.0 / (norm + 1e-6))
        b1, b2, lr, eps, wd = 0.9, 0.95, 1e-9, 1e-8, 1e-10
        m = jax.tree_util.tree_map(lambda m, g: b1 * m + (1 - b1) * g * f, m, g)
        v = jax.tree_util.tree_map(lambda v, g: b2 * v + (1 - b2) * (g * f) ** 2, v, g)
        bc1, bc2 = 1 - b1**k, 1 - b2**k
        p = jax.tree_util.tree_map(
            lambda p, m, v: p * (1 - lr * wd) - lr * (m / bc1) / (jnp.sqrt(v / bc2) + eps), p, m, v
        )
        return p, m, v, loss

    rows = []
    for b in [int(x) for x in a.batch.split(",")]:
        vis = jnp.asarray(rng.normal(size=(b, NV, dv)).astype(np.float32))
        text = jnp.asarray(rng.normal(size=(b, a.text_tokens, dt)).astype(np.float32))
        state = jnp.asarray(rng.normal(size=(b, S)).astype(np.float32))
        x_t = jnp.asarray(rng.normal(size=(b, C, A)).astype(np.float32))
        u = jnp.asarray(rng.normal(size=(b, C, A)).astype(np.float32))
        t = jnp.asarray(np.linspace(0.05, 0.95, b).astype(np.float32))
        m = jax.tree_util.tree_map(jnp.zeros_like, p)
        v = jax.tree_util.tree_map(jnp.zeros_like, p)
        t0 = time.perf_counter()
        out = step(p, m, v, 1.0, vis, text, state, x_t, t, u)
        jax.block_until_ready(out)
        compile_s = time.perf_counter() - t0
        times = []
        for k in range(a.repeat):
            t0 = time.perf_counter()
            out = step(out[0], out[1], out[2], float(k + 2), vis, text, state, x_t, t, u)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t0)
        ms = 1e3 * sorted(times)[len(times) // 2]
        rows.append({"batch": b, "ms_per_step": ms, "samples_per_s": b / ms * 1e3, "compile_s": compile_s})
    print(json.dumps({"implementation": f"jax {jax.__version__} cpu (jit, f32)", "config": a.config,
                      "threads": os.cpu_count(), "rows": rows}))


if __name__ == "__main__":
    main()

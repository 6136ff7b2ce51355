"""The ParaVLA expert's flow-matching loss and its gradients in float64 with JAX, written from
docs/paravla-checkpoint.md and docs/models/expert.md (not from the Rust code), checked against
`paravla train grad`'s output.

usage: expert_grad.py POLICY_DIR BATCH.safetensors GRADS.safetensors

With `text_ids` in the batch, the text features come from the policy's BERT text encoder
(docs/models/bert.md, transformers' BertModel: post-LN, exact GELU), whose tensors are
differentiated too (`grad.text_encoder.<name>`).

Exits 1 unless the loss agrees within 1e-5 relative and every gradient tensor within 1e-3 of
its own max |reference gradient| (key biases, whose exact gradient is zero, within 1e-3 of a
floor of 1e-4 of the largest gradient); prints the worst tensors either way.
"""

import json
import struct
import sys

import jax
import jax.numpy as jnp
import jax.scipy.special
import numpy as np

jax.config.update("jax_enable_x64", True)


def read_safetensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        a, b = info["data_offsets"]
        buf = data[a:b]
        dt = info["dtype"]
        if dt == "F32":
            x = np.frombuffer(buf, dtype="<f4")
        elif dt == "F16":
            x = np.frombuffer(buf, dtype="<f2").astype(np.float32)
        elif dt == "BF16":
            x = (np.frombuffer(buf, dtype="<u2").astype(np.uint32) << 16).view(np.float32)
        else:
            raise SystemExit(f"{path}: tensor {name} has dtype {dt}")
        out[name] = x.reshape(info["shape"]).astype(np.float64)
    return out


SUBLAYERS = ["sa", "cv", "ct", "mlp"]


def layer_norm(x, eps, w=None, b=None):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    y = (x - mu) / jnp.sqrt(var + eps)
    if w is not None:
        y = y * w + b
    return y


def silu(x):
    return x / (1.0 + jnp.exp(-x))


def gelu_tanh(x):
    return 0.5 * x * (1.0 + jnp.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x**3)))


def gelu_erf(x):
    return 0.5 * x * (1.0 + jax.scipy.special.erf(x / np.sqrt(2.0)))


def bert(p, cfg, ids):
    # BertModel's last_hidden_state over the valid tokens only (a padded key is masked out
    # exactly, so the valid rows are the same): (word + token type 0) + position, LayerNorm,
    # then post-LN layers
    eps = cfg["layer_norm_eps"]
    e = "embeddings."
    x = p[e + "word_embeddings.weight"][ids] + p[e + "token_type_embeddings.weight"][0]
    x = x + p[e + "position_embeddings.weight"][: len(ids)]
    x = layer_norm(x, eps, p[e + "LayerNorm.weight"], p[e + "LayerNorm.bias"])
    lin = lambda name, h: h @ p[name + ".weight"].T + p[name + ".bias"]
    for l in range(cfg["num_hidden_layers"]):
        b = f"encoder.layer.{l}."
        s = b + "attention.self."
        a = attention(lin(s + "query", x), lin(s + "key", x), lin(s + "value", x), cfg["num_attention_heads"])
        o = b + "attention.output."
        x = layer_norm(x + lin(o + "dense", a), eps, p[o + "LayerNorm.weight"], p[o + "LayerNorm.bias"])
        h = lin(b + "output.dense", gelu_erf(lin(b + "intermediate.dense", x)))
        x = layer_norm(x + h, eps, p[b + "output.LayerNorm.weight"], p[b + "output.LayerNorm.bias"])
    return x


def sincos(t, d):
    # openpi create_sinusoidal_pos_embedding, min period 4e-3, max 4, sin half first
    half = d // 2
    frac = np.arange(half) / (half - 1)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    x = (2.0 * np.pi / period) * t
    return jnp.concatenate([jnp.sin(x), jnp.cos(x)])


def attention(q, k, v, heads):
    lq, d = q.shape
    hd = d // heads
    q = q.reshape(lq, heads, hd).transpose(1, 0, 2)
    k = k.reshape(-1, heads, hd).transpose(1, 0, 2)
    v = v.reshape(-1, heads, hd).transpose(1, 0, 2)
    s = q @ k.transpose(0, 2, 1) / np.sqrt(hd)
    p = jax.nn.softmax(s, axis=-1)
    return (p @ v).transpose(1, 0, 2).reshape(lq, d)


def velocity(p, cfg, vis, text, state, x, t):
    heads, eps = cfg["heads"], cfg["eps"]
    lin = lambda name, h: h @ p[name + ".weight"].T + p[name + ".bias"]
    d = p["act.in_proj.weight"].shape[0]
    cams = p["vis.cam_embed"].shape[0]
    per = vis.shape[0] // cams
    cam = jnp.repeat(p["vis.cam_embed"], per, axis=0)
    V = lin("vis.proj", layer_norm(vis + cam, eps, p["vis.norm.weight"], p["vis.norm.bias"]))
    T = lin("txt.proj", layer_norm(text, eps, p["txt.norm.weight"], p["txt.norm.bias"]))
    e_s = lin("state.fc2", silu(lin("state.fc1", state)))
    e_t = lin("time.fc2", silu(lin("time.fc1", sincos(t, d))))
    c = silu(e_t + e_s)
    X = lin("act.in_proj", x) + p["act.pos_embed"]
    blocks = 0
    while f"blocks.{blocks}.sa.q.weight" in p:
        blocks += 1
    adaptive = [f"blocks.0.norm_{s}.weight" not in p for s in SUBLAYERS]
    for l in range(blocks):
        b = f"blocks.{l}."
        ada = lin(b + "ada", c) if any(adaptive) else None
        j = 0
        for s, name in enumerate(SUBLAYERS):
            if adaptive[s]:
                m = ada[j * 3 * d : (j + 1) * 3 * d]
                j += 1
                n = layer_norm(X, eps) * (1.0 + m[d : 2 * d]) + m[:d]
                gate = m[2 * d :]
            else:
                n = layer_norm(X, eps, p[b + f"norm_{name}.weight"], p[b + f"norm_{name}.bias"])
                gate = 1.0
            if name == "sa":
                out = attention(lin(b + "sa.q", n), lin(b + "sa.k", n), lin(b + "sa.v", n), heads)
            elif name in ("cv", "ct"):
                src = V if name == "cv" else T
                out = attention(lin(b + name + ".q", n), lin(b + name + ".k", src), lin(b + name + ".v", src), heads)
            else:
                out = lin(b + "mlp.fc2", gelu_tanh(lin(b + "mlp.fc1", n)))
            out = lin(b + name + ".o", out) if name != "mlp" else out
            X = X + gate * out
    fm = lin("final.ada", c)
    n = layer_norm(X, eps) * (1.0 + fm[d:]) + fm[:d]
    return lin("head", n)


def main():
    folder, batch_path, grads_path = sys.argv[1:4]
    cfg_json = json.load(open(f"{folder}/config.json"))
    cfg = {"heads": cfg_json["expert"]["heads"], "eps": cfg_json["expert"]["eps"]}
    weights = read_safetensors(f"{folder}/model.safetensors")
    norm = {k: v for k, v in weights.items() if k.startswith("normalization.")}
    params = {k: jnp.asarray(v) for k, v in weights.items() if not k.startswith("normalization.")}
    b = read_safetensors(batch_path)
    text_cfg = None
    if "text_ids" in b:
        te = cfg_json["text_encoder"]["path"]
        te = te if te.startswith("/") else f"{folder}/{te}"
        text_cfg = json.load(open(f"{te}/config.json"))
        for k, v in read_safetensors(f"{te}/model.safetensors").items():
            params["text_encoder." + k] = jnp.asarray(v)
    n = b["vis"].shape[0]
    chunk = b["actions"].shape[1]
    pad = b.get("action_is_pad", np.zeros((n, chunk))) != 0
    state = (b["state"] - norm["normalization.state.mean"]) / norm["normalization.state.std"]
    actions = (b["actions"] - norm["normalization.action.mean"]) / norm["normalization.action.std"]

    def loss_fn(p):
        total, count = 0.0, 0
        for i in range(n):
            L = int(b["text_mask"][i].sum())
            t = b["t"][i]
            x_t = t * b["noise"][i] + (1.0 - t) * actions[i]
            u = b["noise"][i] - actions[i]
            if text_cfg is None:
                text = b["text"][i, :L]
            else:
                tp = {k[len("text_encoder.") :]: v for k, v in p.items() if k.startswith("text_encoder.")}
                text = bert(tp, text_cfg, b["text_ids"][i, :L].astype(np.int64))
            v = velocity(p, cfg, b["vis"][i], text, state[i], x_t, t)
            w = (~pad[i]).astype(np.float64)[:, None]
            total = total + (w * (v - u) ** 2).sum()
            count += int(w.sum()) * u.shape[1]
        return total / count

    loss, grads = jax.value_and_grad(loss_fn)(params)
    got = read_safetensors(grads_path)
    ok = True
    rel = abs(float(got["loss"]) - float(loss)) / abs(float(loss))
    print(f"loss: paravla {float(got['loss']):.9f}, reference {float(loss):.9f}, relative {rel:.2e}")
    ok &= rel <= 1e-5
    rows = []
    # the key biases' gradients are exactly zero (softmax ignores a score shift shared by all
    # keys): they are held to a floor of 1e-4 of the largest gradient instead of their own max
    floor = 1e-4 * max(float(np.abs(np.asarray(g)).max()) for g in grads.values())
    for name, g in grads.items():
        g = np.asarray(g)
        key = f"grad.{name}"
        if key not in got:
            print(f"{key}: missing from {grads_path}")
            ok = False
            continue
        scale = float(np.abs(g).max())
        err = float(np.abs(got[key] - g).max())
        rows.append((err / max(scale, floor), name, err, scale))
        if err > 1e-3 * max(scale, floor):
            ok = False
    extra = set(k[5:] for k in got if k.startswith("grad.")) - set(grads)
    if extra:
        print(f"gradients of unknown tensors: {sorted(extra)}")
        ok = False
    rows.sort(reverse=True)
    for r, name, err, scale in rows[:5]:
        print(f"{name}: max |paravla - reference| {err:.3e}, max |reference| {scale:.3e} ({r:.2e})")
    n_text = sum(1 for r in rows if r[1].startswith("text_encoder."))
    print(f"{len(rows)} gradients compared ({n_text} of the text encoder): {'ok' if ok else 'MISMATCH'}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()

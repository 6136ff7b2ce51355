"""The Goal-100 audit metrics (docs/probes.md, the issue's formulas) in numpy, vectorised, from a
`paravla probe score` file: an independent implementation the CLI is compared with. Reads the
safetensors layout by hand (8-byte header length, JSON header, raw little-endian data).

usage: probe_score.py FILE  -> prints the metrics as JSON
"""

import json
import struct
import sys

import numpy as np

DTYPES = {"F64": "<f8", "F32": "<f4", "I64": "<i8"}


def read_safetensors(path):
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=DTYPES[t["dtype"]]).reshape(t["shape"]).astype(
            np.float64 if t["dtype"] != "I64" else np.int64
        )
    return out


def unit(x, mu):
    d = x - mu
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-8)


def main():
    t = read_safetensors(sys.argv[1])
    c, p, w, y, mu = t["canonical"], t["paraphrase"], t["wrong"], t["label"], t["mean"]
    m, k = c.shape[:2]
    c = c.reshape(m, k, -1)
    p, w, mu = p.reshape(m, -1), w.reshape(m, -1), mu.reshape(-1)
    cu, pu, wu = unit(c, mu), unit(p, mu), unit(w, mu)
    d_all = np.linalg.norm(cu - pu[:, None, :], axis=-1)  # (M, K)
    retrieval = float(np.mean(np.argmin(d_all, axis=1) == y))
    cy = cu[np.arange(m), y]
    dp = float(np.mean(np.linalg.norm(cy - pu, axis=-1)))
    dw = float(np.mean(np.linalg.norm(cy - wu, axis=-1)))
    raw_c = c[np.arange(m), y]
    gap = float(np.mean(np.linalg.norm(raw_c - p, axis=-1) / np.maximum(np.linalg.norm(raw_c, axis=-1), 1e-8)))
    out = {
        "n": int(m),
        "retrieval_at_1": retrieval,
        "R": (dw - dp) / (dw + dp),
        "delta_para": dp,
        "delta_wrong": dw,
        "ratio": dw / dp,
        "gap": gap,
    }
    if "patched" in t:
        q = t["patched"].reshape(m, -1)
        out["recovery"] = 1.0 - np.mean(np.linalg.norm(q - raw_c, axis=-1)) / np.mean(
            np.linalg.norm(p - raw_c, axis=-1)
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()

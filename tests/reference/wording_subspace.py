"""The wording-subspace estimation (docs/probes.md, "Wording subspace") in numpy, from the
`directions.safetensors` and `subspace.json` that `paravla probe subspace` writes: an
independent implementation the CLI is compared with. Per fold it recomputes the wording
directions (leading eigenvectors of the uncentred second moment of paraphrase shifts on the
estimation tasks) and the task subspace (centred canonical features of the estimation tasks),
compares their projectors with the file's, checks the random directions are orthonormal, and
recomputes the feature shift left per condition.

usage: wording_subspace.py DIR  -> prints JSON
"""

import json
import sys

import numpy as np

from probe_score import read_safetensors  # the same hand-written safetensors reader


def projector(rows):
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, rows.shape[-1])
    return rows.T @ rows


def main():
    folder = sys.argv[1]
    t = read_safetensors(f"{folder}/directions.safetensors")
    report = json.load(open(f"{folder}/subspace.json"))
    k = report["k"]
    x, task, kind = t["features"], t["feature_task"], t["feature_kind"]
    canon = {int(tt): x[i] for i, tt in enumerate(task) if kind[i] == 0}
    folds = len(report["folds"])
    out = {"wording_projector_diff": 0.0, "task_projector_diff": 0.0, "random_orthonormal_err": 0.0}
    sums = {c: [0.0, 0.0] for c in ("none", "wording", "random", "task")}
    for f in range(folds):
        held = set(int(v) for v in t[f"fold{f}.held_out"])
        est = np.array([x[i] - canon[int(task[i])] for i in range(len(x)) if kind[i] == 2 and int(task[i]) not in held])
        vals, vecs = np.linalg.eigh(est.T @ est)
        top = vecs[:, np.argsort(vals)[::-1][:k]].T
        out["wording_projector_diff"] = max(
            out["wording_projector_diff"], float(np.abs(projector(top) - projector(t[f"fold{f}.wording"])).max())
        )
        train = np.array([canon[tt] for tt in range(10) if tt not in held])
        c = train - train.mean(axis=0)
        cv, ce = np.linalg.eigh(c.T @ c)
        keep = ce[:, cv > 1e-9 * cv.max()].T
        out["task_projector_diff"] = max(
            out["task_projector_diff"], float(np.abs(projector(keep) - projector(t[f"fold{f}.task"])).max())
        )
        out[f"fold{f}_task_rank"] = int(keep.shape[0])
        r = t[f"fold{f}.random"]
        out["random_orthonormal_err"] = max(
            out["random_orthonormal_err"], float(np.abs(r @ r.T - np.eye(r.shape[0])).max())
        )
        deltas = np.array([x[i] - canon[int(task[i])] for i in range(len(x)) if kind[i] in (1, 2) and int(task[i]) in held])
        for name in sums:
            if name == "none":
                left = deltas
            else:
                u = t[f"fold{f}.{name}"]
                left = deltas - (deltas @ u.T) @ u
            sums[name][0] += float((left**2).sum())
            sums[name][1] += float((deltas**2).sum())
    out["left"] = {c: s[0] / s[1] for c, s in sums.items()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()

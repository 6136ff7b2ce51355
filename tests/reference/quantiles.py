"""The 1st and 99th percentiles per dimension with numpy (np.quantile, its default linear
method), the reference for the `normalization.*.{q01,q99}` statistics `paravla train` writes.

  python3 tests/reference/quantiles.py rows.json   # {"state": [[...], ...], "action": [...]}

Prints {"state.q01": [...], "state.q99": [...], "action.q01": [...], "action.q99": [...]}.
"""
import json
import sys

import numpy as np

rows = json.load(open(sys.argv[1]))
out = {}
for key in ["state", "action"]:
    x = np.asarray(rows[key], dtype=np.float64)
    for q, name in [(0.01, "q01"), (0.99, "q99")]:
        out[f"{key}.{name}"] = np.quantile(x, q, axis=0).tolist()
print(json.dumps(out))

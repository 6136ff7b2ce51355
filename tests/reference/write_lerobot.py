"""Writes a paravla demonstration folder (docs/demonstrations.md) as a LeRobot v2.1 dataset in
the layout of `physical-intelligence/libero`, with pyarrow: PNG bytes inside parquet (struct
<bytes, path>, as Hugging Face `datasets` stores an Image feature), `state` and `actions` as
float32 lists, snappy compression, meta/info.json, tasks.jsonl and episodes.jsonl.

usage: write_lerobot.py DEMOS_DIR OUT_DIR [--first-index N]

The PNG encoder is written here (zlib, filter 0 per row): the bytes decode to exactly the
recorded frames.
"""

import json
import os
import struct
import sys
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def read_safetensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    meta = header.pop("__metadata__", {})
    dtypes = {"U8": np.uint8, "F32": "<f4", "F64": "<f8"}
    out = {}
    for name, info in header.items():
        a, b = info["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=dtypes[info["dtype"]]).reshape(info["shape"])
    return out, meta


def png(rgb):
    h, w, _ = rgb.shape
    rows = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows, 6)) + chunk(b"IEND", b"")


def main():
    src, out = sys.argv[1], sys.argv[2]
    first = int(sys.argv[sys.argv.index("--first-index") + 1]) if "--first-index" in sys.argv else 0
    index = [json.loads(l) for l in open(os.path.join(src, "index.jsonl")) if l.strip()]
    os.makedirs(os.path.join(out, "meta"), exist_ok=True)
    tasks, episodes, size, total = {}, [], None, 0
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    for k, entry in enumerate(index):
        ep = first + k
        t, meta = read_safetensors(os.path.join(src, entry["file"]))
        task = tasks.setdefault(meta["instruction"], len(tasks))
        steps, size = t["action"].shape[0], t["agentview"].shape[1]
        table = pa.table(
            {
                "image": pa.array([{"bytes": png(f), "path": None} for f in t["agentview"]], type=image_type),
                "wrist_image": pa.array([{"bytes": png(f), "path": None} for f in t["wrist"]], type=image_type),
                "state": pa.array(list(t["state"].astype(np.float32)), type=pa.list_(pa.float32())),
                "actions": pa.array(list(t["action"].astype(np.float32)), type=pa.list_(pa.float32())),
                "timestamp": pa.array(np.arange(steps, dtype=np.float32) / 10.0),
                "frame_index": pa.array(np.arange(steps, dtype=np.int64)),
                "episode_index": pa.array(np.full(steps, ep, dtype=np.int64)),
                "index": pa.array(np.arange(total, total + steps, dtype=np.int64)),
                "task_index": pa.array(np.full(steps, task, dtype=np.int64)),
            }
        )
        path = os.path.join(out, "data", f"chunk-{ep // 1000:03d}", f"episode_{ep:06d}.parquet")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pq.write_table(table, path, compression="snappy", row_group_size=64)
        episodes.append({"episode_index": ep, "tasks": [meta["instruction"]], "length": steps})
        total += steps
    image = {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channel"]}
    info = {
        "codebase_version": "v2.1",
        "robot_type": "panda",
        "total_episodes": len(episodes),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "fps": 10,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None,
        "features": {
            "image": image,
            "wrist_image": image,
            "state": {"dtype": "float32", "shape": [8], "names": ["state"]},
            "actions": {"dtype": "float32", "shape": [7], "names": ["actions"]},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }
    json.dump(info, open(os.path.join(out, "meta", "info.json"), "w"), indent=2)
    with open(os.path.join(out, "meta", "tasks.jsonl"), "w") as f:
        for text, i in sorted(tasks.items(), key=lambda x: x[1]):
            f.write(json.dumps({"task_index": i, "task": text}) + "\n")
    with open(os.path.join(out, "meta", "episodes.jsonl"), "w") as f:
        for e in episodes:
            f.write(json.dumps(e) + "\n")
    print(f"{len(episodes)} episodes, {total} frames")


if __name__ == "__main__":
    main()

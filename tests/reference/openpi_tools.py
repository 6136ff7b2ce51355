"""openpi's side of the serving tests (tests/serve_cli.rs), on the `openpi-client` package from
PyPI (scripts/setup_openpi_client.sh), which no one here wrote:

  client-check    openpi_client.WebsocketClientPolicy against `paravla serve`: metadata, one
                  inference on a given observation (twice, on fresh connections), and a
                  malformed observation whose server error text is kept.
  standin-server  a stand-in for openpi's policy server (openpi_client.msgpack_numpy over the
                  websockets package) that replays recorded actions per connection, as
                  openpi's LIBERO client would receive them, and records what it was sent.
  compare-frames  the observation the stand-in received against a rendered PNG passed through
                  openpi_client.image_tools.resize_with_pad, as openpi's LIBERO client does.

Arrays cross to and from the Rust test as raw little-endian files with a JSON header.
"""

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np


def read_raw(path: Path) -> np.ndarray:
    head = json.loads(path.with_suffix(".json").read_text())
    return np.fromfile(path, dtype=np.dtype(head["dtype"])).reshape(head["shape"])


def write_raw(path: Path, a: np.ndarray) -> None:
    a = np.ascontiguousarray(a)
    a.tofile(path)
    path.with_suffix(".json").write_text(json.dumps({"dtype": a.dtype.str, "shape": list(a.shape)}))


def client_check(args) -> None:
    from openpi_client import websocket_client_policy as wcp

    d = Path(args.obs)
    obs = {
        "observation/image": read_raw(d / "agentview.bin"),
        "observation/wrist_image": read_raw(d / "wrist.bin"),
        "observation/state": read_raw(d / "state.bin"),
        "prompt": (d / "prompt.txt").read_text(),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    client = wcp.WebsocketClientPolicy(host="127.0.0.1", port=args.port)
    (out / "metadata.json").write_text(json.dumps(client.get_server_metadata(), default=str))
    first = client.infer(obs)
    write_raw(out / "actions.bin", first["actions"])
    # a fresh connection starts from the same seed: the same request gets the same actions
    again = wcp.WebsocketClientPolicy(host="127.0.0.1", port=args.port).infer(obs)
    write_raw(out / "actions_fresh.bin", again["actions"])
    bad = dict(obs)
    del bad["observation/state"]
    try:
        wcp.WebsocketClientPolicy(host="127.0.0.1", port=args.port).infer(bad)
        (out / "error.txt").write_text("")
    except RuntimeError as e:
        (out / "error.txt").write_text(str(e))
    # the server keeps serving after another connection's error
    third = wcp.WebsocketClientPolicy(host="127.0.0.1", port=args.port).infer(obs)
    write_raw(out / "actions_after_error.bin", third["actions"])


def standin_server(args) -> None:
    from websockets.sync.server import serve
    from openpi_client import msgpack_numpy

    actions = np.asarray(json.loads(Path(args.actions).read_text()), dtype=np.float64)
    wait = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
    record = Path(args.record) if args.record else None
    state = {"requests": 0, "recorded": False}
    packer = msgpack_numpy.Packer()

    def handler(ws):
        ws.send(packer.pack({"model": "replay stand-in", "action_dim": 7, "chunk": args.chunk}))
        calls = 0
        for message in ws:
            obs = msgpack_numpy.unpackb(message)
            state["requests"] += 1
            if args.die_after and state["requests"] > args.die_after:
                os._exit(3)  # the server dies mid-run, replies unsent
            if record is not None and not state["recorded"]:
                record.mkdir(parents=True, exist_ok=True)
                kinds = {}
                for k, v in obs.items():
                    name = k.replace("/", "_")
                    if isinstance(v, np.ndarray):
                        write_raw(record / f"{name}.bin", v)
                        kinds[k] = {"dtype": v.dtype.str, "shape": list(v.shape)}
                    else:
                        kinds[k] = {"type": type(v).__name__, "value": v}
                (record / "keys.json").write_text(json.dumps(kinds))
                state["recorded"] = True
            start = calls * args.replan
            chunk = [actions[i] if i < len(actions) else wait for i in range(start, start + args.chunk)]
            ws.send(packer.pack({"actions": np.stack(chunk)}))
            calls += 1

    with serve(handler, "127.0.0.1", args.port, compression=None, max_size=None) as server:
        print(f"port {server.socket.getsockname()[1]}", flush=True)
        server.serve_forever()


def compare_frames(args) -> None:
    from PIL import Image
    from openpi_client import image_tools

    rec = Path(args.recorded)
    out = {}
    for key, png in (("observation_image", args.agentview), ("observation_wrist_image", args.wrist)):
        got = read_raw(rec / f"{key}.bin")
        want = image_tools.convert_to_uint8(
            image_tools.resize_with_pad(np.asarray(Image.open(png).convert("RGB")), 224, 224)
        )
        out[key] = {
            "shape": list(got.shape),
            "dtype": got.dtype.str,
            "max_abs_diff": int(np.abs(got.astype(int) - want.astype(int)).max()),
            # the same frame unrotated differs: the orientation is checked, not just the pixels
            "max_abs_diff_unrotated": int(
                np.abs(got.astype(int) - want[::-1, ::-1].astype(int)).max()
            ),
        }
    print(json.dumps(out))


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("client-check")
    c.add_argument("--port", type=int, required=True)
    c.add_argument("--obs", required=True)
    c.add_argument("--out", required=True)
    s = sub.add_parser("standin-server")
    s.add_argument("--port", type=int, default=0)
    s.add_argument("--actions", required=True)
    s.add_argument("--chunk", type=int, default=10)
    s.add_argument("--replan", type=int, default=5)
    s.add_argument("--record")
    s.add_argument("--die-after", type=int, default=0)
    f = sub.add_parser("compare-frames")
    f.add_argument("--recorded", required=True)
    f.add_argument("--agentview", required=True)
    f.add_argument("--wrist", required=True)
    a = p.parse_args()
    {"client-check": client_check, "standin-server": standin_server, "compare-frames": compare_frames}[
        a.cmd
    ](a)


if __name__ == "__main__":
    sys.exit(main())

"""lerobot's side of `paravla bench policy --config smolvla`: one control step of SmolVLA
(`SmolVLAPolicy.predict_action_chunk`: SigLIP on both cameras, the 16 SmolLM2 layers over the
prefix, 10 Euler steps of the expert) in lerobot 0.4.4's own PyTorch code on this machine's CPU,
float32, random weights at smolvla_base's sizes (SmolVLM2-500M backbone config built locally,
as tests/reference/smolvla_fixture.py builds its tiny ones), LIBERO-shaped inputs: two 256 x 256
cameras, an 8-d state, one instruction.

  third_party/torch-reference/bin/python benches/smolvla_torch.py [--config base|tiny] [--batch 1,4] [--repeat 3] [--threads 2]

Prints one JSON object: ms per control step for each batch.
"""
import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "reference"))
import torch  # noqa: E402

import smolvla_fixture as fx  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig  # noqa: E402
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # noqa: E402

BASE = dict(
    vision=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                image_size=512, patch_size=16),
    text=dict(hidden_size=960, intermediate_size=2560, num_hidden_layers=16, num_attention_heads=15,
              num_key_value_heads=5, head_dim=64),
    scale_factor=4,
)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="base", choices=["base", "tiny"])
    ap.add_argument("--batch", default="1")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    vlm = tempfile.mkdtemp()
    sizes = BASE if a.config == "base" else fx.CONFIGS["tiny_a"]
    tok = fx.write_vlm(vlm, sizes)
    # the real vocabulary's size (the tokenizer here is small; ids stay below it)
    cfgp = os.path.join(vlm, "config.json")
    c = json.load(open(cfgp))
    if a.config == "base":
        c["text_config"]["vocab_size"] = 49280
    json.dump(c, open(cfgp, "w"))
    cfg = SmolVLAConfig(
        input_features={
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
            "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        vlm_model_name=vlm, load_vlm_weights=False, device="cpu",
        resize_imgs_with_padding=(sizes["vision"]["image_size"],) * 2,
    )
    t0 = time.time()
    policy = SmolVLAPolicy(cfg).eval()
    setup = time.time() - t0
    results = []
    for b in [int(x) for x in a.batch.split(",")]:
        enc = tok(["put the bowl on the plate\n"] * b, padding="longest", return_tensors="pt")
        batch = {
            "observation.images.image": torch.rand(b, 3, 256, 256),
            "observation.images.image2": torch.rand(b, 3, 256, 256),
            "observation.state": torch.randn(b, 8),
            "observation.language.tokens": enc["input_ids"],
            "observation.language.attention_mask": enc["attention_mask"].bool(),
        }
        with torch.no_grad():
            policy.predict_action_chunk(dict(batch))  # warm-up
            times = []
            for _ in range(a.repeat):
                t = time.time()
                policy.predict_action_chunk(dict(batch))
                times.append((time.time() - t) * 1e3)
        times.sort()
        results.append({"batch": b, "ms_per_step": times[len(times) // 2]})
    print(json.dumps({"lerobot": "0.4.4", "torch": torch.__version__, "threads": a.threads,
                      "setup_seconds": setup, "results": results}))


if __name__ == "__main__":
    main()

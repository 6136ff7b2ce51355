"""Writes the SmolVLA parity fixtures under models/tests/fixtures/smolvla/ with lerobot's own
PyTorch code (not run by CI; its outputs are committed). Needs third_party/torch-reference
(scripts/setup_torch_reference.sh: torch 2.10 CPU, transformers 4.57, lerobot 0.4.4).

For each configuration in CONFIGS it writes a folder:

  vlm/               the tiny SmolVLM2 backbone lerobot's builder reads with from_pretrained
                     (config.json, the processor, a byte-level BPE tokenizer trained here on the
                     LIBERO-Goal instructions, carrying SmolVLM's special tokens)
  policy/            `SmolVLAPolicy.save_pretrained`: config.json (its `vlm_model_name` names
                     ../vlm) and model.safetensors in the smolvla_base layout, every tensor
                     random and non-trivial (norm weights 1 + noise), f32
  io.safetensors     inputs and lerobot's outputs of one batch (below)
  io.json            the instructions of the batch and the fixture's shapes

io.safetensors (f32 unless named):
  image, image2            (B, 3, H, W) in [0, 1], as lerobot's policies take frames; H != W
  state                    (B, state_dim), already normalised (0.4.4's policy takes it so)
  lang_tokens (I64), lang_mask (U8)
                           the tokenizer's ids of each instruction + "\\n", right-padded to the
                           longest (SmolVLA's processor: SmolVLANewLineProcessor, then
                           TokenizerProcessorStep, max length 48)
  noise                    (B, chunk, max_action_dim) for predict_action_chunk(noise=...)
  vision_<cam>             the connector's output per camera, before the sqrt(width) scaling
  prefix_embs, prefix_pad (U8), prefix_att (U8)
                           embed_prefix's outputs
  key_<l>, value_<l>       the prefix K/V cache of VLM layer l (B, L, kv_heads, head_dim), keys
                           after RoPE
  velocity_<s>             v_t of Euler step s (B, chunk, max_action_dim)
  actions                  predict_action_chunk's output (B, chunk, action_dim), normalised
  train_actions, train_noise, train_time
                           a training batch for SmolVLAPolicy.forward(batch, noise, time)
  loss                     (1,) its mean loss
  grad.<name>              the gradient of every trainable tensor (lerobot's train_expert_only)
  pipeline_frames_<cam> (U8), pipeline_state, pipeline_noise, pipeline_actions
                           the whole processor pipeline (make_smolvla_pre_post_processors with
                           random dataset stats, saved beside the policy as lerobot saves it):
                           frames (B, H, W, 3) uint8 as a simulator gives them (taken as
                           float / 255), the raw state and the instructions in, the
                           unnormalised actions (B, chunk, action_dim) out

and position_buckets.json: for n = 1..64 patches per side, the position-embedding row of each
patch row/column that transformers' SmolVLMVisionEmbeddings computes at full resolution
(bucketize of i / n * (1 - 1e-6) against arange(1/n, 1, 1/n), f32).

  third_party/torch-reference/bin/python tests/reference/smolvla_fixture.py
"""
import json
import os
import shutil
import sys

import torch
from safetensors.torch import save_file
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import (PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor,
                          T5EncoderModel)
from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

sys.path.insert(0, os.path.dirname(__file__))
import smolvla_gsr  # noqa: E402

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "models", "tests", "fixtures", "smolvla")

# The LIBERO-Goal instructions (tokenizer training text) and the batch's instructions, of
# different lengths so that the language is padded.
INSTRUCTIONS = [
    "open the middle drawer of the cabinet",
    "put the bowl on the stove",
    "put the wine bottle on top of the cabinet",
    "open the top drawer and put the bowl inside",
    "put the bowl on top of the cabinet",
    "push the plate to the front of the stove",
    "put the cream cheese in the bowl",
    "turn on the stove",
    "put the bowl on the plate",
    "put the wine bottle on the rack",
]
SPECIAL = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}

CONFIGS = {
    # 4 of 5 VLM layers kept, expert 0.75 wide, cross-attention every other layer, GQA 3/1
    "tiny_a": dict(
        vision=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                    image_size=64, patch_size=8),
        text=dict(hidden_size=48, intermediate_size=96, num_hidden_layers=5, num_attention_heads=3,
                  num_key_value_heads=1, head_dim=16),
        scale_factor=2, num_vlm_layers=4, num_expert_layers=-1, self_attn_every_n_layers=2,
        expert_width_multiplier=0.75, chunk=5, steps=3, batch=2, frame=(40, 56), state_dim=8,
        action_dim=7, texts=[1, 3], seed=1,
    ),
    # expert half as deep (VLM layers 1 and 3 have no expert layer), GQA 4/2, a square
    # patch grid of 6 x 6 shuffled by 3, three samples
    "tiny_b": dict(
        vision=dict(hidden_size=24, intermediate_size=40, num_hidden_layers=3, num_attention_heads=2,
                    image_size=72, patch_size=12),
        text=dict(hidden_size=64, intermediate_size=80, num_hidden_layers=4, num_attention_heads=4,
                  num_key_value_heads=2, head_dim=16),
        scale_factor=3, num_vlm_layers=4, num_expert_layers=2, self_attn_every_n_layers=2,
        expert_width_multiplier=0.5, chunk=7, steps=4, batch=3, frame=(33, 33), state_dim=8,
        action_dim=7, texts=[7, 2, 5], seed=2,
    ),
}


def write_vlm(folder, c):
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    specials = ["<|endoftext|>", "<|im_start|>"] + list(SPECIAL.values())
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=specials,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator([t + "\n" for t in INSTRUCTIONS], trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<|endoftext|>",
                                   eos_token="<|endoftext|>", bos_token="<|im_start|>",
                                   extra_special_tokens=SPECIAL)
    vocab = fast.vocab_size + 0
    config = SmolVLMConfig(
        vision_config=dict(model_type="smolvlm_vision", **c["vision"]),
        text_config=dict(model_type="llama", vocab_size=vocab, rms_norm_eps=1e-5,
                         max_position_embeddings=256, pad_token_id=fast.pad_token_id, **c["text"]),
        scale_factor=c["scale_factor"],
        image_token_id=fast.convert_tokens_to_ids(SPECIAL["image_token"]),
        pad_token_id=fast.pad_token_id,
    )
    config.save_pretrained(folder)
    size = c["vision"]["image_size"]
    image_processor = SmolVLMImageProcessor(size={"longest_edge": size},
                                            max_image_size={"longest_edge": size})
    video_processor = SmolVLMVideoProcessor()
    seq = (size // c["vision"]["patch_size"]) ** 2 // c["scale_factor"] ** 2
    processor = SmolVLMProcessor(image_processor=image_processor, tokenizer=fast,
                                 video_processor=video_processor, image_seq_len=seq)
    processor.save_pretrained(folder)
    return fast


def randomise(module, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if p.ndim == 1 and ("norm" in name or "layernorm" in name) and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=g))
            elif p.ndim == 1:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
            else:
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=g) * (1.5 / fan_in ** 0.5))


def position_buckets():
    out = {}
    for n in range(1, 65):
        boundaries = torch.arange(1 / n, 1.0, 1 / n)
        f = torch.arange(n, dtype=torch.float32) / torch.tensor(n) * (1 - 1e-6)
        out[n] = torch.bucketize(f, boundaries, right=True).tolist()
    os.makedirs(OUT, exist_ok=True)
    json.dump(out, open(os.path.join(OUT, "position_buckets.json"), "w"))


# (folder, base configuration, variant): the GSR and Native+T5 fixtures reuse their base's
# backbone folder, weights and batch, with the grounding module added (tests/reference/
# smolvla_gsr.py) and the vendored tiny T5 (t5_tiny/) as the text encoder
FIXTURES = [
    ("tiny_a", "tiny_a", "native"),
    ("tiny_b", "tiny_b", "native"),
    ("tiny_a_gsr", "tiny_a", "gsr"),
    ("tiny_b_gsr", "tiny_b", "gsr"),
    ("tiny_a_t5", "tiny_a", "native-t5"),
    ("tiny_b_t5", "tiny_b", "native-t5"),
]
T5_DIR = os.path.join(OUT, "t5_tiny")


def main():
    torch.set_grad_enabled(True)
    position_buckets()
    tokenizers = {}
    for name, base, variant in FIXTURES:
        c = CONFIGS[base]
        root = os.path.join(OUT, name)
        shutil.rmtree(root, ignore_errors=True)
        vlm = os.path.join(OUT, base, "vlm")
        os.makedirs(root)
        if variant == "native":
            os.makedirs(vlm)
            tokenizers[base] = write_vlm(vlm, c)
        tokenizer = tokenizers[base]
        h, w = c["frame"]
        size = c["vision"]["image_size"]
        cfg = SmolVLAConfig(
            input_features={
                "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, h, w)),
                "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, h, w)),
                "observation.state": PolicyFeature(FeatureType.STATE, (c["state_dim"],)),
            },
            output_features={"action": PolicyFeature(FeatureType.ACTION, (c["action_dim"],))},
            vlm_model_name=os.path.abspath(vlm),
            load_vlm_weights=False,
            num_vlm_layers=c["num_vlm_layers"],
            num_expert_layers=c["num_expert_layers"],
            self_attn_every_n_layers=c["self_attn_every_n_layers"],
            expert_width_multiplier=c["expert_width_multiplier"],
            chunk_size=c["chunk"],
            n_action_steps=c["chunk"],
            num_steps=c["steps"],
            resize_imgs_with_padding=(size, size),
            device="cpu",
        )
        torch.manual_seed(c["seed"])
        policy = SmolVLAPolicy(cfg)
        randomise(policy, c["seed"])
        if variant != "native":
            t5 = T5EncoderModel.from_pretrained(T5_DIR).eval()
            t5_tok = PreTrainedTokenizerFast(tokenizer_file=os.path.join(T5_DIR, "tokenizer.json"),
                                             pad_token="<pad>", eos_token="</s>")
            gsr = smolvla_gsr.attach(policy, t5.config.d_model)
            randomise(gsr, 50 + c["seed"])
            with torch.no_grad():
                gsr.gate.fill_(0.7)
        policy.eval()
        m = policy.model

        b = c["batch"]
        g = torch.Generator().manual_seed(100 + c["seed"])
        texts = [INSTRUCTIONS[i] for i in c["texts"]]
        # the native route reads the neutral prompt under GSR, the instruction otherwise
        routed = [smolvla_gsr.PROMPT] * b if variant == "gsr" else texts
        enc = tokenizer([t + "\n" for t in routed], padding="longest", padding_side="right",
                        max_length=48, truncation=True, return_tensors="pt")
        io = {
            "image": torch.rand((b, 3, h, w), generator=g),
            "image2": torch.rand((b, 3, h, w), generator=g),
            "state": torch.randn((b, c["state_dim"]), generator=g),
            "lang_tokens": enc["input_ids"].to(torch.int64),
            "lang_mask": enc["attention_mask"].to(torch.uint8),
            "noise": torch.randn((b, c["chunk"], cfg.max_action_dim), generator=g),
        }
        if variant != "native":
            t5_enc = t5_tok(texts, padding="longest", return_tensors="pt")
            with torch.no_grad():
                text = t5(input_ids=t5_enc["input_ids"], attention_mask=t5_enc["attention_mask"]).last_hidden_state
            smolvla_gsr.set_text(policy, text, t5_enc["attention_mask"])
            io["text_ids"] = t5_enc["input_ids"].to(torch.int64)
            io["text_mask"] = t5_enc["attention_mask"].to(torch.uint8)
            io["text_features"] = text
        batch = {
            "observation.images.image": io["image"],
            "observation.images.image2": io["image2"],
            "observation.state": io["state"],
            "observation.language.tokens": io["lang_tokens"],
            "observation.language.attention_mask": io["lang_mask"].bool(),
        }

        # capture the intermediates by wrapping the modules' methods
        captured = {"vision": [], "velocity": []}
        vwe = m.vlm_with_expert
        embed_image, embed_prefix, vlm_forward, denoise = (
            vwe.embed_image, m.embed_prefix, vwe.forward, m.denoise_step)
        vwe.embed_image = lambda img: captured["vision"].append(embed_image(img)) or captured["vision"][-1]

        def prefix(*a, **k):
            out = embed_prefix(*a, **k)
            captured["prefix"] = out
            return out

        def forward(**k):
            out = vlm_forward(**k)
            if k.get("fill_kv_cache"):
                captured["kv"] = out[1]
            return out

        def step(*a, **k):
            v = denoise(*a, **k)
            captured["velocity"].append(v)
            return v

        m.embed_prefix, vwe.forward, m.denoise_step = prefix, forward, step
        with torch.no_grad():
            actions = policy.predict_action_chunk(dict(batch), noise=io["noise"].clone())
        m.embed_prefix, vwe.forward, m.denoise_step = embed_prefix, vlm_forward, denoise
        vwe.embed_image = embed_image

        for cam, v in zip(["image", "image2"], captured["vision"]):
            io[f"vision_{cam}"] = v
        embs, pad, att = captured["prefix"]
        io["prefix_embs"] = embs
        io["prefix_pad"] = pad.to(torch.uint8)
        io["prefix_att"] = att.to(torch.uint8)
        for layer, kv in captured["kv"].items():
            io[f"key_{layer}"] = kv["key_states"]
            io[f"value_{layer}"] = kv["value_states"]
        for s, v in enumerate(captured["velocity"]):
            io[f"velocity_{s}"] = v
        io["actions"] = actions

        # one training forward and backward (the policy's own loss, train_expert_only)
        policy.train()
        io["train_actions"] = torch.randn((b, c["chunk"], c["action_dim"]), generator=g)
        io["train_noise"] = torch.randn((b, c["chunk"], cfg.max_action_dim), generator=g)
        io["train_time"] = torch.rand((b,), generator=g) * 0.999 + 0.001
        tb = dict(batch)
        tb["action"] = io["train_actions"]
        policy.zero_grad()
        loss, _ = policy.forward(tb, noise=io["train_noise"].clone(), time=io["train_time"].clone())
        loss.backward()
        io["loss"] = loss.detach().reshape(1)
        trainable = []
        for pname, p in policy.named_parameters():
            if p.requires_grad:
                trainable.append(pname)
                io[f"grad.{pname}"] = (p.grad if p.grad is not None else torch.zeros_like(p))
        policy.eval()

        # the whole pipeline: raw observations -> preprocessor -> policy -> postprocessor
        sd, ad = c["state_dim"], c["action_dim"]
        stats = {
            "observation.state": {"mean": torch.randn((sd,), generator=g), "std": torch.rand((sd,), generator=g) + 0.5},
            "action": {"mean": torch.randn((ad,), generator=g), "std": torch.rand((ad,), generator=g) + 0.5},
        }
        pre, post = make_smolvla_pre_post_processors(cfg, stats)
        frames = {cam: torch.randint(0, 256, (b, h, w, 3), generator=g, dtype=torch.uint8)
                  for cam in ["image", "image2"]}
        io["pipeline_state"] = torch.randn((b, sd), generator=g) * 2.0
        io["pipeline_noise"] = torch.randn((b, c["chunk"], cfg.max_action_dim), generator=g)
        raw = {f"observation.images.{cam}": f.permute(0, 3, 1, 2).float() / 255.0 for cam, f in frames.items()}
        raw["observation.state"] = io["pipeline_state"].clone()
        raw["task"] = routed
        with torch.no_grad():
            processed = pre(raw)
            chunk = policy.predict_action_chunk(processed, noise=io["pipeline_noise"].clone())
            io["pipeline_actions"] = post(chunk)
        for cam, f in frames.items():
            io[f"pipeline_frames_{cam}"] = f

        policy.save_pretrained(os.path.join(root, "policy"))
        pre.save_pretrained(os.path.join(root, "policy"))
        post.save_pretrained(os.path.join(root, "policy"))
        # the saved config names the backbone relative to the policy folder
        pc = os.path.join(root, "policy", "config.json")
        saved = json.load(open(pc))
        saved["vlm_model_name"] = f"../../{base}/vlm" if variant != "native" else "../vlm"
        if variant != "native":
            saved["gsr"] = {"variant": variant, "text_encoder": {"path": "../../t5_tiny"},
                            "heads": 8, "prompt": smolvla_gsr.PROMPT}
        json.dump(saved, open(pc, "w"), indent=4)
        saved_vlm = f"../../{base}/vlm" if variant != "native" else "../vlm"
        pp = os.path.join(root, "policy", "policy_preprocessor.json")
        saved = json.load(open(pp))
        for step in saved["steps"]:
            if step["registry_name"] == "tokenizer_processor":
                step["config"]["tokenizer_name"] = saved_vlm
        json.dump(saved, open(pp, "w"), indent=2)

        save_file({k: v.detach().contiguous() for k, v in io.items()}, os.path.join(root, "io.safetensors"))
        json.dump({"instructions": texts, "variant": variant, "trainable": trainable,
                   "versions": {"torch": torch.__version__,
                                "transformers": __import__("transformers").__version__,
                                "lerobot": __import__("importlib.metadata").metadata.version("lerobot")}},
                  open(os.path.join(root, "io.json"), "w"), indent=1)
        print(name, "actions", tuple(actions.shape), "loss", float(loss), "trainable", len(trainable))


if __name__ == "__main__":
    sys.exit(main())

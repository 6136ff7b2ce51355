"""Grounded Semantic Re-binding for SmolVLA (../shared/spec/models.md §5.2) as a small PyTorch
module around lerobot 0.4.4's SmolVLA: lerobot has no GSR, so this is the reference the engine's
GSR and Native+T5 configurations are checked against. Choices pinned by the issue:

  P  = proj(T)                                   T: the text encoder's token features (valid)
  h~ = h + g * MHA(LN_q(h), LN_kv(P), LN_kv(P), key_padding_mask = not m)
       h: the language slots of the prefix after lerobot's x sqrt(width) scaling
       MHA = nn.MultiheadAttention(width, 8, batch_first=True); LN = nn.LayerNorm(width), eps 1e-5
       g: one learned scalar (stored as shape [1]), initialised to 1.0

Tensor names: model.gsr.proj.{weight,bias}, model.gsr.ln_q.*, model.gsr.ln_kv.*,
model.gsr.attn.{in_proj_weight,in_proj_bias,out_proj.weight,out_proj.bias}, model.gsr.gate.
Variants: "gsr" feeds the native route the neutral prompt "perform the task." and the text encoder
the instruction; "native-t5" keeps the instruction in both.
"""
import types

import torch
from torch import nn

PROMPT = "perform the task."


class Grounding(nn.Module):
    def __init__(self, text_width, width, heads=8):
        super().__init__()
        self.proj = nn.Linear(text_width, width)
        self.ln_q = nn.LayerNorm(width)
        self.ln_kv = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.gate = nn.Parameter(torch.ones(1))

    def forward(self, h, text, text_mask):
        kv = self.ln_kv(self.proj(text))
        a, _ = self.attn(self.ln_q(h), kv, kv, key_padding_mask=~text_mask.bool(), need_weights=False)
        return h + self.gate * a


def attach(policy, text_width, heads=8):
    """Adds model.gsr to a SmolVLAPolicy and routes its prefix through it; set the text features
    with `set_text(policy, T, mask)` before each call."""
    m = policy.model
    width = m.vlm_with_expert.config.text_config.hidden_size
    m.gsr = Grounding(text_width, width, heads)
    original = m.embed_prefix

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
        embs, pad, att = original(images, img_masks, lang_tokens, lang_masks, state=state)
        # the language slots follow the image tokens (no special image tokens, no prefix padding)
        n_img = embs.shape[1] - lang_tokens.shape[1] - 1
        lang = embs[:, n_img:n_img + lang_tokens.shape[1]]
        grounded = self.gsr(lang, self._gsr_text, self._gsr_mask)
        embs = torch.cat([embs[:, :n_img], grounded, embs[:, n_img + lang_tokens.shape[1]:]], dim=1)
        return embs, pad, att

    m.embed_prefix = types.MethodType(embed_prefix, m)
    return m.gsr


def set_text(policy, text, mask):
    policy.model._gsr_text = text
    policy.model._gsr_mask = mask

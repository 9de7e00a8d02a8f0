"""``Backbone``: the sequence model over Z = [Z_mem; Z_2D; Z_L; Z_S] (paper section "LLM Backbone and
Action Generation").

The paper's backbone is Prismatic's Llama-2-7B; its weights cannot be fetched here, so the default
core is a small causal transformer trained from scratch (``CausalTransformer``); any local
Hugging Face causal LM serves through ``gm_rl.modules.hf_backbone.HFCausalLM`` (LoRA via ``peft``).
A learned readout token is appended last: under causal attention it sees the whole sequence, and
its output is the context the action and completion heads read (the role of the LLM's action
token in CogACT-style diffusion heads).

Reads ``("uma","z_mem")`` [B,K,d] (absent for ``memory=False``), ``("policy","z_2d")`` [B,P,d],
``("task","text_embedding")`` [B,D_text], ``("policy","z_s")`` [B,1,d]; writes
``("policy","context")`` [B,d].
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn


class CausalTransformer(nn.Module):
    """Pre-norm causal transformer: tokens [B,S,d] -> [B,S,d]."""

    def __init__(self, dim: int, layers: int, heads: int, max_len: int = 512):
        super().__init__()
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True)
        self.layers = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.position = nn.Parameter(torch.randn(max_len, dim) * 0.02)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        s = tokens.shape[1]
        mask = torch.triu(torch.full((s, s), float("-inf"), device=tokens.device), diagonal=1)
        return self.norm(self.layers(tokens + self.position[:s], mask=mask, is_causal=True))


class Backbone(TensorDictModuleBase):
    out_keys = [("policy", "context")]

    def __init__(self, dim: int, text_dim: int, core: nn.Module, use_memory: bool = True, extra_keys=()):
        super().__init__()
        self.use_memory = use_memory
        # more token streams [B,n,d] (e.g. ("policy","z_target")): in the sequence before the readout, and
        # added to the context, since the action is nearly a function of the pointer's offsets and a
        # policy that read them only through attention stayed timid closed loop (docs/RESULTS.md)
        self.extra_keys = list(extra_keys)
        self.core = core
        self.proj_text = nn.Linear(text_dim, dim)
        self.stream = nn.Parameter(torch.randn(4, dim) * 0.02)  # which of Z_mem, Z_2D, Z_L, Z_S a token is
        self.readout = nn.Parameter(torch.randn(dim) * 0.02)
        keys = [("policy", "z_2d"), ("task", "text_embedding"), ("policy", "z_s")]
        self.in_keys = ([("uma", "z_mem")] if use_memory else []) + keys + self.extra_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z_2d = tensordict.get(("policy", "z_2d")) + self.stream[1]
        z_l = self.proj_text(tensordict.get(("task", "text_embedding"))).unsqueeze(-2) + self.stream[2]
        z_s = tensordict.get(("policy", "z_s")) + self.stream[3]
        parts = [z_2d, z_l, z_s]
        if self.use_memory:
            parts.insert(0, tensordict.get(("uma", "z_mem")) + self.stream[0])
        parts += [tensordict.get(key) for key in self.extra_keys]
        readout = self.readout.expand(z_s.shape[0], 1, -1)
        hidden = self.core(torch.cat([*parts, readout], -2))
        context = hidden[:, -1]
        for key in self.extra_keys:  # a skip connection: e.g. the pointer's offsets reach the heads directly
            context = context + tensordict.get(key).mean(-2)
        tensordict.set(("policy", "context"), context)
        return tensordict

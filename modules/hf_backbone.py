"""``HFCausalLM``: any Hugging Face causal LM as the policy backbone core, tokens [B, S, dim] -> [B, S, dim].

The paper's backbone is Prismatic's Llama-2-7B (fine-tuned with LoRA). For that ``paper`` preset on a
GPU, pass the local folder of the Llama-2-7B weights as ``model``; weights are never downloaded
(``local_files_only=True``). On the CPU and in tests, use ``tiny_llama_config()`` (random weights).

Built on Hugging Face ``transformers`` (``AutoModelForCausalLM``) and ``peft`` (LoRA, Hu et al. 2021).
"""
from __future__ import annotations

import os

import torch
from torch import nn

DEFAULT_LORA_TARGETS = ["q_proj", "v_proj"]  # Llama-family attention names, as in the LoRA paper


def tiny_llama_config(hidden_size: int = 64, layers: int = 2, heads: int = 4, vocab_size: int = 128):
    """A random-weight ``LlamaConfig`` small enough for tests and CPU smoke runs."""
    from transformers import LlamaConfig

    return LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=hidden_size,
        intermediate_size=2 * hidden_size,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        num_key_value_heads=heads,
        max_position_embeddings=512,
    )


def _build_causal_lm(model):
    from transformers import AutoModelForCausalLM, PretrainedConfig, PreTrainedModel

    if isinstance(model, PreTrainedModel):
        return model
    if isinstance(model, PretrainedConfig):
        return AutoModelForCausalLM.from_config(model)
    if isinstance(model, (str, os.PathLike)):
        if not os.path.isdir(model):
            raise FileNotFoundError(f"HFCausalLM: no local model folder at {str(model)!r} (weights are never downloaded)")
        return AutoModelForCausalLM.from_pretrained(model, local_files_only=True)
    raise TypeError(f"HFCausalLM: model must be a PreTrainedModel, PretrainedConfig or local path, got {type(model).__name__}")


class HFCausalLM(nn.Module):
    """Causal LM core: ``out_proj(LM(inputs_embeds=in_proj(tokens)).hidden_states[-1])``.

    Args:
        model: a ``transformers`` causal LM, its config (random weights), or a local folder path.
        dim: width of the policy tokens on both sides; ``in_proj: dim -> hidden``, ``out_proj: hidden -> dim``.
        lora_rank: with a rank, the LM is frozen and wrapped by ``peft`` LoRA, so only LoRA and the
            projections train; ``None`` trains the whole LM.
        lora_alpha, target_modules: LoRA scaling and module names (default ``q_proj``/``v_proj``).

    Shapes: ``forward(tokens [B, S, dim]) -> [B, S, dim]``; position s only sees tokens 0..s (the LM's
    causal mask).
    """

    def __init__(self, model, dim: int, lora_rank: int | None = 8, lora_alpha: int = 16, target_modules=None):
        super().__init__()
        lm = _build_causal_lm(model)
        self.dim = dim
        self.hidden_size = lm.config.hidden_size
        if lora_rank is not None:
            from peft import LoraConfig, get_peft_model

            for p in lm.parameters():
                p.requires_grad_(False)
            config = LoraConfig(
                r=lora_rank,
                lora_alpha=lora_alpha,
                target_modules=list(target_modules or DEFAULT_LORA_TARGETS),
                lora_dropout=0.0,
                bias="none",
            )
            lm = get_peft_model(lm, config)
        self.lm = lm
        self.in_proj = nn.Linear(dim, self.hidden_size)
        self.out_proj = nn.Linear(self.hidden_size, dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        if tokens.dim() != 3 or tokens.shape[-1] != self.dim:
            raise ValueError(f"HFCausalLM expects tokens [B, S, {self.dim}], got {list(tokens.shape)}")
        # use_cache=False: a policy step re-reads the whole sequence, and a KV cache only costs memory.
        out = self.lm(inputs_embeds=self.in_proj(tokens), output_hidden_states=True, use_cache=False)
        return self.out_proj(out.hidden_states[-1])

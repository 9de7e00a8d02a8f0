"""CLIP's text tower (Radford et al. 2021, via Hugging Face ``transformers``) from a local folder.

The paper embeds instructions with CLIP's text encoder; ``modules/text_encoder.py`` calls these when
given a CLIP folder. Nothing is downloaded (``local_files_only=True``).
"""
from __future__ import annotations

import os

import torch


def load_clip_text(path: str):
    """``(tokenizer, model)``: the folder's tokenizer and its ``CLIPTextModelWithProjection``, eval and frozen."""
    from transformers import AutoTokenizer, CLIPTextModelWithProjection

    if not os.path.isdir(path):
        raise FileNotFoundError(f"load_clip_text: no local CLIP folder at {str(path)!r} (weights are never downloaded)")
    tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    # A full CLIP checkpoint (vision + text) also loads: the vision weights are skipped.
    model = CLIPTextModelWithProjection.from_pretrained(path, local_files_only=True).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return tokenizer, model


@torch.no_grad()
def embed_clip_text(tokenizer, model, texts: list[str]) -> torch.Tensor:
    """Unit-norm ``text_embeds`` [len(texts), projection_dim], float32; texts truncated to the model's length (77)."""
    max_len = model.config.max_position_embeddings
    batch = tokenizer(list(texts), padding=True, truncation=True, max_length=max_len, return_tensors="pt")
    batch = {k: v.to(model.device) for k, v in batch.items() if k in ("input_ids", "attention_mask")}
    return torch.nn.functional.normalize(model(**batch).text_embeds.float(), dim=-1)

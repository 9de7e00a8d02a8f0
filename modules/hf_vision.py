"""``HFVisionTower``: a DINOv2 or SigLIP vision transformer as the image encoder, images -> tokens [B, P, dim].

Models come from Hugging Face ``transformers`` (DINOv2: Oquab et al. 2023; SigLIP: Zhai et al. 2023):
a config (random weights, for tests), a model instance, or a local folder (``local_files_only=True``,
nothing is downloaded). ``tiny_dinov2_config()`` / ``tiny_siglip_config()`` are test-sized configs.
"""
from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import nn

# Each tower's own training normalisation: ImageNet statistics for DINOv2, [-1, 1] for SigLIP.
_IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
_HALF = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))


def tiny_dinov2_config():
    from transformers import Dinov2Config

    return Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                        image_size=32, patch_size=8)


def tiny_siglip_config():
    from transformers import SiglipVisionConfig

    return SiglipVisionConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                              image_size=32, patch_size=8)


def _build_vision(model):
    from transformers import AutoConfig, AutoModel, PretrainedConfig, PreTrainedModel, SiglipVisionConfig, SiglipVisionModel

    if isinstance(model, PreTrainedModel):
        return model
    if isinstance(model, (str, os.PathLike)):
        if not os.path.isdir(model):
            raise FileNotFoundError(f"HFVisionTower: no local model folder at {str(model)!r} (weights are never downloaded)")
        config = AutoConfig.from_pretrained(model, local_files_only=True)
        # A full SigLIP checkpoint (vision + text) loads only its vision half.
        cls = SiglipVisionModel if config.model_type in ("siglip", "siglip_vision_model") else AutoModel
        return cls.from_pretrained(model, local_files_only=True)
    if isinstance(model, SiglipVisionConfig):
        return SiglipVisionModel(model)  # AutoModel has no mapping for the bare vision config
    if isinstance(model, PretrainedConfig):
        return AutoModel.from_config(model)
    raise TypeError(f"HFVisionTower: model must be a vision PreTrainedModel, config or local path, got {type(model).__name__}")


class HFVisionTower(nn.Module):
    """Images [B, 3, H, W] (float in [0, 1]) -> tokens [B, P, dim].

    Images are resized (bilinear) to ``image_size`` (default the model's ``config.image_size``) and
    normalised as the tower was trained; all of ``last_hidden_state`` is kept (P includes DINOv2's CLS
    token; SigLIP has none) and projected by ``proj: Linear(hidden, dim)``. ``frozen`` freezes the
    tower; the projection always trains.
    """

    def __init__(self, model, dim: int, image_size: int | None = None, frozen: bool = True):
        super().__init__()
        self.tower = _build_vision(model)
        config = self.tower.config
        self.image_size = int(image_size or config.image_size)
        mean, std = _IMAGENET if config.model_type == "dinov2" else _HALF
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.frozen = frozen
        if frozen:
            self.tower.eval()
            for p in self.tower.parameters():
                p.requires_grad_(False)
        self.proj = nn.Linear(config.hidden_size, dim)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.tower.eval()  # a frozen tower keeps eval behaviour (no dropout) while the policy trains
        return self

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"HFVisionTower expects images [B, 3, H, W], got {list(images.shape)}")
        x = images.float()
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        return self.proj(self.tower(pixel_values=x).last_hidden_state)

"""``VisualTokenizer``: per-view 2D tokens Z_2D for the backbone (the paper's fused DINOv2+SigLIP role).

Default: a small CNN over each view's RGB-D image, average-pooled to a ``grid x grid`` map, so each
view gives grid^2 tokens; a learned view embedding tells the views apart. Options (``PolicyConfig
.visual``): ``"dinov2"`` / ``"siglip"`` vision towers from ``transformers`` configs or local weights
(``gm_rl.modules.hf_vision.HFVisionTower``), frozen, with a trainable projection; ``"none"``: no
2D tokens (``z_2d`` [B, 0, d]), so the scene reaches the policy only through its Gaussian object
and memory tokens (a CNN trained from scratch on a few hundred layouts memorises them; see
docs/RESULTS.md, session 4).

Reads ``("obs","rgb")`` uint8 [B,V,H,W,3] and ``("obs","depth")`` float32 metres [B,V,H,W]; writes
``("policy","z_2d")`` [B, V*P, d].

Bad input: rgb that is not uint8 [B,V,H,W,3], more than ``MAX_VIEWS`` views, or depth that is not
float [B,V,H,W] with rgb's B,V,H,W raise ``ValueError`` naming the key. Depth NaN/inf/negative
(no hit) enters the CNN as 0; depth of another float dtype is cast to float32.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

MAX_VIEWS = 8
MAX_DEPTH = 3.0  # metres: depth beyond is clamped (the workspace is within ~1.5 m of every camera)


class ConvTokens(nn.Module):
    """images [BV,4,H,W] (rgb in [0,1], depth in metres) -> tokens [BV, grid^2, dim]."""

    def __init__(self, dim: int, hidden: int, grid: int):
        super().__init__()
        self.grid = grid
        self.net = nn.Sequential(
            nn.Conv2d(4, hidden, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, stride=2, padding=1), nn.ReLU(),
        )
        self.proj = nn.Linear(hidden, dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        fmap = F.adaptive_avg_pool2d(self.net(images), self.grid)  # [BV, C, g, g]
        return self.proj(fmap.flatten(2).transpose(1, 2))


class VisualTokenizer(TensorDictModuleBase):
    in_keys = [("obs", "rgb"), ("obs", "depth")]
    out_keys = [("policy", "z_2d")]

    def __init__(self, dim: int, backend: str = "cnn", hidden: int = 32, grid: int = 2, path: str | None = None):
        super().__init__()
        self.backend = backend
        self.dim = dim
        if backend in (None, "none"):  # no 2D tokens: the policy sees the scene only through its Gaussian tokens
            self.core = None
        elif backend == "cnn":
            self.core = ConvTokens(dim, hidden, grid)
        elif backend in ("dinov2", "siglip"):
            from gm_rl.modules import hf_vision

            model = path or (hf_vision.tiny_dinov2_config() if backend == "dinov2" else hf_vision.tiny_siglip_config())
            self.core = hf_vision.HFVisionTower(model, dim)
        else:
            raise ValueError(f"PolicyConfig.visual must be 'cnn', 'dinov2', 'siglip' or 'none', got {backend!r}")
        self.view_embedding = nn.Parameter(torch.randn(MAX_VIEWS, dim) * 0.02)

    def _check_inputs(self, rgb: torch.Tensor, depth: torch.Tensor | None) -> None:
        if rgb.dtype != torch.uint8 or rgb.dim() != 5 or rgb.shape[-1] != 3:
            raise ValueError(f"('obs','rgb') must be uint8 [B,V,H,W,3], got {rgb.dtype} {tuple(rgb.shape)}")
        if rgb.shape[1] > MAX_VIEWS:
            raise ValueError(f"VisualTokenizer takes at most {MAX_VIEWS} views in ('obs','rgb'), got {rgb.shape[1]}")
        if depth is not None and (depth.shape != rgb.shape[:-1] or not depth.is_floating_point()):
            raise ValueError(
                f"('obs','depth') must be float metres [B,V,H,W] = {tuple(rgb.shape[:-1])} (the shape of "
                f"('obs','rgb') without its channel dim), got {depth.dtype} {tuple(depth.shape)}"
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rgb = tensordict.get(("obs", "rgb"))
        depth = tensordict.get(("obs", "depth")) if self.backend == "cnn" else None
        self._check_inputs(rgb, depth)
        b, v, h, w, _ = rgb.shape
        if self.core is None:
            tensordict.set(("policy", "z_2d"), rgb.new_zeros((b, 0, self.dim), dtype=self.view_embedding.dtype))
            return tensordict
        images = rgb.float().permute(0, 1, 4, 2, 3).reshape(b * v, 3, h, w) / 255.0
        if depth is not None:
            depth = torch.nan_to_num(depth.float(), nan=0.0, posinf=0.0, neginf=0.0)
            images = torch.cat([images, depth.clamp(0, MAX_DEPTH).reshape(b * v, 1, h, w)], 1)
        tokens = self.core(images)  # [BV, P, d]
        tokens = tokens.reshape(b, v, tokens.shape[1], -1) + self.view_embedding[:v, None]
        tensordict.set(("policy", "z_2d"), tokens.reshape(b, -1, tokens.shape[-1]))
        return tensordict

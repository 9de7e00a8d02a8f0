"""``ProprioEncoder``: the paper's 2-layer MLP from proprioception to the state token Z_S.

Proprio entries differ in scale by two orders of magnitude (finger joints move within 4 cm, joint
velocities reach rad/s), so they are standardised first with per-entry statistics of the training
demonstrations (``set_statistics``; stored as buffers, so checkpoints carry them), as robomimic and
Diffusion Policy normalise their low-dimensional inputs.

Reads ``("obs","proprio")`` float32 [B,P] (robot qpos, qvel, TCP pose); writes ``("policy","z_s")`` [B,1,d].
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn


class ProprioEncoder(TensorDictModuleBase):
    in_keys = [("obs", "proprio")]
    out_keys = [("policy", "z_s")]

    def __init__(self, proprio_dim: int, dim: int):
        super().__init__()
        self.proprio_dim = proprio_dim
        self.mlp = nn.Sequential(nn.Linear(proprio_dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.register_buffer("mean", torch.zeros(proprio_dim))
        self.register_buffer("std", torch.ones(proprio_dim))

    @torch.no_grad()
    def set_statistics(self, proprio: torch.Tensor, min_std: float = 1e-3) -> None:
        """Standardise with the mean and std of ``proprio`` [..., P] (e.g. every demonstration step)."""
        flat = proprio.reshape(-1, self.proprio_dim).float()
        self.mean.copy_(flat.mean(0))
        self.std.copy_(flat.std(0).clamp(min=min_std))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proprio = tensordict.get(("obs", "proprio"))
        if proprio.shape[-1] != self.proprio_dim:
            raise ValueError(f"('obs','proprio') must have {self.proprio_dim} entries, got shape {tuple(proprio.shape)}")
        z = self.mlp((proprio.float() - self.mean) / self.std)
        tensordict.set(("policy", "z_s"), z.unsqueeze(-2))
        return tensordict

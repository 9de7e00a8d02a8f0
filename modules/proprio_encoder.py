"""``ProprioEncoder``: the paper's 2-layer MLP from proprioception to the state token Z_S.

Reads ``("obs","proprio")`` float32 [B,P] (robot qpos, qvel, TCP pose); writes ``("policy","z_s")`` [B,1,d].
"""
from __future__ import annotations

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

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proprio = tensordict.get(("obs", "proprio"))
        if proprio.shape[-1] != self.proprio_dim:
            raise ValueError(f"('obs','proprio') must have {self.proprio_dim} entries, got shape {tuple(proprio.shape)}")
        tensordict.set(("policy", "z_s"), self.mlp(proprio.float()).unsqueeze(-2))
        return tensordict

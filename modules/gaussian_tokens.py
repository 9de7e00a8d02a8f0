"""Gaussian tokens: g = MLP_enc([mu; vec Sigma; alpha; h]) + PE_3D(mu) (+ PE_T^rel(t_m, t) for memory).

h is the Gaussian's appearance: its colour c (the degree-0 SH term of 3DGS) and its learned feature
vector. The colour enters explicitly because instructions name objects by colour ("the red cube")
and a frozen or freshly initialised encoder's features need not carry it.

With ``MemoryConfig.tcp_relative`` object and memory tokens also get ``relative_encoding``: the
position relative to the TCP, raw (in units of the controller's 0.1 m step, clipped) and as Fourier
features. Beyond the paper, and why: a ``pd_ee_delta_pose`` action towards an object is that
object's offset from the TCP, so tokens that carry the offset let attention read an action off the
attended object instead of learning to subtract two world-frame encodings (the end-effector-centric
inputs of point-cloud policies).

Paper eq. (temporal_enc) for memory entries and the live-token form before eq. (obs_token); one
``GaussianTokenizer`` serves both, so observation and memory tokens live in the same space. The
Fourier encodings are mapped to width d by linear projections (their raw widths differ from d).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from gm_rl.config import MemoryConfig
from gm_rl.encodings import pe_3d, pe_3d_dim, pe_time, pe_time_relative
from gm_rl.memory.ops import cov_vec6


REL_UNIT = 0.1  # metres: one unit of pd_ee_delta_pose position action
REL_BOX = (0.6, 0.6, 0.6)  # metres: half extent of the relative Fourier box


class GaussianTokenizer(nn.Module):
    """Embed Gaussians [..., N] into tokens [..., N, d]."""

    def __init__(self, mem: MemoryConfig, dim: int):
        super().__init__()
        self.mem = mem
        in_dim = 3 + 6 + 1 + 3 + mem.feature_dim
        self.mlp_enc = nn.Sequential(nn.Linear(in_dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.proj_pos = nn.Linear(pe_3d_dim(mem.pe_bands), dim)
        self.proj_time = nn.Linear(2 * mem.time_bands, dim)
        self.register_buffer("low", torch.tensor(mem.workspace_low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(mem.workspace_high, dtype=torch.float32))
        self.proj_rel = None
        if mem.tcp_relative:
            # zero-initialised (as ControlNet's added branches): an untrained model tokenizes, and so
            # matches, exactly as without it; training grows the branch from there
            self.proj_rel = nn.Linear(3 + pe_3d_dim(mem.pe_bands), dim)
            nn.init.zeros_(self.proj_rel.weight)
            nn.init.zeros_(self.proj_rel.bias)

    def relative_encoding(self, points: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        """Encoding of positions relative to ``origin`` (the TCP): points [B,P,3], origin [B,3] metres,
        world frame -> [B,P,d]: the offset in 0.1 m units (clipped to +-3) and its Fourier features
        over a +-0.6 m box."""
        offset = points - origin.unsqueeze(-2)
        raw = (offset / REL_UNIT).clamp(-3.0, 3.0)
        return self.proj_rel(torch.cat([raw, pe_3d(offset, tuple(-x for x in REL_BOX), REL_BOX, self.mem.pe_bands)], -1))

    def pos_encoding(self, mean: torch.Tensor) -> torch.Tensor:
        """PE_3D(mu) projected to d: mean [..., 3] metres -> [..., d]."""
        return self.proj_pos(pe_3d(mean, self.low, self.high, self.mem.pe_bands))

    def time_features(self, t_m: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """PE_T^rel(t_m, t) = PE_T(t - t_m): t_m [..., N], t [...] -> [..., N, 2 N_T]."""
        return pe_time_relative(t_m, t.unsqueeze(-1), 2 * self.mem.time_bands, self.mem.t_max).float()

    def time_encoding(self, t: torch.Tensor) -> torch.Tensor:
        """PE_T(t) of absolute indices (e.g. the sub-task index tau): [...] -> [..., 2 N_T]."""
        return pe_time(t, 2 * self.mem.time_bands, self.mem.t_max).float()

    def forward(self, mean, log_scale, quat, opacity, color, feature, time_features=None) -> torch.Tensor:
        """mean [...,N,3], log_scale [...,N,3], quat [...,N,4], opacity [...,N,1], color [...,N,3] in
        [0,1], feature [...,N,F], optional time_features [...,N,2N_T] -> tokens [..., N, d]."""
        # a zero quaternion (free slots, degenerate input) has no rotation: read it as the identity
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=quat.dtype, device=quat.device)
        quat = torch.where(quat.norm(dim=-1, keepdim=True) < 1e-12, identity, quat)
        x = torch.cat([mean, cov_vec6(log_scale, quat), opacity, color, feature], -1)
        tokens = self.mlp_enc(x) + self.pos_encoding(mean)
        if time_features is not None:
            tokens = tokens + self.proj_time(time_features)
        return tokens


def pool_objects(tokens: torch.Tensor, group: torch.Tensor, n_o: int) -> torch.Tensor:
    """Mean-pool live tokens [B, M, d] per object slot ``group`` [B, M] (-1 = none) -> [B, N_o, d]."""
    onehot = F.one_hot(group.clamp(min=0), n_o).to(tokens.dtype) * (group >= 0).unsqueeze(-1).to(tokens.dtype)
    return onehot.transpose(1, 2) @ tokens / onehot.sum(1).clamp(min=1).unsqueeze(-1)

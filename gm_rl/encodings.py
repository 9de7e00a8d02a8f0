"""Positional encodings of the paper: PE_3D (3D Fourier features) and PE_T / PE_T^rel (time).

Paper, section "Temporal Gaussian Scene Memory", eq. (temporal_enc):

    g_i^mem = MLP_enc([mu_i; vec(Sigma_i); alpha_i; h_i]) + PE_3D(mu_i) + PE_T^rel(t_i^m, t)

with PE_3D "a 3D Fourier positional encoding" (Tancik et al. 2020) and the (unnumbered) equation

    PE_T(t) = (+)_{n=1}^{N_T} [ sin(w_n t), cos(w_n t) ],   w_n = 2^{n-1} pi / T_max,
    PE_T^rel(t_i^m, t) = PE_T(t - t_i^m),

T_max the maximum episode length, N_T the number of frequency bands, (+) concatenation.  The paper
does not bin time into buckets: N_T counts frequency bands, so the encoding has 2 N_T entries and
takes real-valued t.  PE_T also encodes the sub-task index in eq. (read_query), PE_T(tau_t).

The functions are plain tensor code; :class:`Fourier3D` and :class:`TimeEncoding` are thin
nn.Modules holding the constants (as buffers) for use inside TensorDictModules.
"""
from __future__ import annotations

import math
from typing import Sequence, Union

import torch
from torch import nn

__all__ = [
    "pe_3d",
    "pe_3d_dim",
    "normalize_to_workspace",
    "time_frequencies",
    "pe_time",
    "pe_time_relative",
    "Fourier3D",
    "TimeEncoding",
]

ArrayLike = Union[torch.Tensor, Sequence[float]]


def normalize_to_workspace(xyz: torch.Tensor, workspace_low: ArrayLike, workspace_high: ArrayLike) -> torch.Tensor:
    """Map positions to [-1, 1]^3 by the workspace box (outside the box goes beyond +-1).

    Args:
        xyz: [..., 3] metres, world frame.
        workspace_low, workspace_high: [3] (or broadcastable to xyz) box corners, metres.
    Returns:
        [..., 3] = 2 (xyz - low) / (high - low) - 1.
    """
    low = torch.as_tensor(workspace_low, dtype=xyz.dtype, device=xyz.device)
    high = torch.as_tensor(workspace_high, dtype=xyz.dtype, device=xyz.device)
    if bool((high <= low).any()):
        raise ValueError(f"workspace_high must exceed workspace_low, got low={low.tolist()} high={high.tolist()}")
    return 2.0 * (xyz - low) / (high - low) - 1.0


def pe_3d_dim(num_bands: int, include_input: bool = True) -> int:
    """Output width of :func:`pe_3d`: 3 * 2 * num_bands (+ 3 with include_input)."""
    return 6 * int(num_bands) + (3 if include_input else 0)


def pe_3d(
    xyz: torch.Tensor,
    workspace_low: ArrayLike,
    workspace_high: ArrayLike,
    num_bands: int,
    include_input: bool = True,
) -> torch.Tensor:
    """PE_3D: NeRF-style Fourier features of a position normalised to the workspace box.

    With x = :func:`normalize_to_workspace` (xyz) in [-1, 1]^3 and f_k = 2^k pi, k = 0..L-1:

        PE_3D(xyz) = [x (if include_input), sin(f_0 x), cos(f_0 x), ..., sin(f_{L-1} x), cos(f_{L-1} x)]

    each sin/cos block being the 3 coordinates; entries of the sin/cos part lie in [-1, 1].  The
    finest band resolves about (high - low) / 2^L.

    Args:
        xyz: [..., 3] metres, world frame.
        workspace_low, workspace_high: [3] metres.
        num_bands: L.
        include_input: prepend the normalised coordinates x.
    Returns:
        [..., 6 L (+3)] in the input's float dtype (float32 for integer input).
    """
    if not xyz.is_floating_point():
        xyz = xyz.float()
    x = normalize_to_workspace(xyz, workspace_low, workspace_high)
    freqs = (2.0 ** torch.arange(int(num_bands), dtype=x.dtype, device=x.device)) * math.pi  # [L]
    ang = x.unsqueeze(-2) * freqs.unsqueeze(-1)  # [..., L, 3]
    feat = torch.stack([torch.sin(ang), torch.cos(ang)], dim=-2)  # [..., L, 2, 3]
    feat = feat.flatten(-3)
    if include_input:
        feat = torch.cat([x, feat], dim=-1)
    return feat


def time_frequencies(dim: int, t_max: float, schedule: str = "paper", device=None) -> torch.Tensor:
    """Frequencies w_n (n = 1..N_T, N_T = dim / 2) of PE_T, float64 [N_T].

    * ``"paper"`` (default, the paper's equation): w_n = 2^{n-1} pi / T_max.  Note: for integer
      steps, bands with 2^{n-1} > T_max exceed the per-step Nyquist rate pi and alias; keep
      N_T <= log2(T_max) + 1 (about 8 for T_max = 200) for a smooth encoding, or use
    * ``"geometric"`` (transformer-style, beyond the paper): w_n geometric from pi / T_max
      (n = 1, same as the paper) to pi (n = N_T), w_n = (pi / T_max) * T_max^{(n-1)/(N_T-1)}.
    """
    dim = int(dim)
    if dim <= 0 or dim % 2:
        raise ValueError(f"PE_T dim must be a positive even number, got {dim}")
    if t_max <= 0:
        raise ValueError(f"t_max must be positive, got {t_max}")
    n_t = dim // 2
    n = torch.arange(n_t, dtype=torch.float64, device=device)
    if schedule == "paper":
        return (2.0 ** n) * math.pi / float(t_max)
    if schedule == "geometric":
        if n_t == 1:
            return torch.full((1,), math.pi / float(t_max), dtype=torch.float64, device=device)
        return (math.pi / float(t_max)) * float(t_max) ** (n / (n_t - 1))
    raise ValueError(f"unknown PE_T schedule {schedule!r}; expected 'paper' or 'geometric'")


def pe_time(t: torch.Tensor, dim: int, t_max: float, schedule: str = "paper") -> torch.Tensor:
    """PE_T(t) = (+)_{n=1}^{N_T} [sin(w_n t), cos(w_n t)], w_n = 2^{n-1} pi / T_max (paper).

    The output interleaves per band: [sin(w_1 t), cos(w_1 t), sin(w_2 t), cos(w_2 t), ...].
    Phases are computed in float64 (exact for integer steps), the result is float32 (or t's
    dtype when t is float64).  No bucketing: t may be any real number (negative too).

    Args:
        t: [...] step index (int or float tensor, or a Python number).
        dim: 2 N_T, even.
        t_max: T_max, the maximum episode length (steps).
        schedule: ``"paper"`` or ``"geometric"`` (see :func:`time_frequencies`).
    Returns:
        [..., dim] with entries in [-1, 1].
    """
    t = torch.as_tensor(t)
    out_dtype = torch.float64 if t.dtype == torch.float64 else torch.float32
    w = time_frequencies(dim, t_max, schedule, device=t.device)
    ang = t.to(torch.float64).unsqueeze(-1) * w  # [..., N_T]
    pe = torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(-2)
    return pe.to(out_dtype)


def pe_time_relative(
    t_m: torch.Tensor, t: torch.Tensor, dim: int, t_max: float, schedule: str = "paper"
) -> torch.Tensor:
    """PE_T^rel(t_m, t) = PE_T(t - t_m): encoding of the age of a memory entry.

    Args:
        t_m: [...] modification step t_i^m (e.g. memory ``t_modified`` [*B, N]).
        t: current step, broadcastable against t_m (e.g. [*B, 1] or a number; a [*B] vector
            needs ``t[..., None]``).
        dim, t_max, schedule: as in :func:`pe_time`.
    Returns:
        [broadcast(t_m, t).shape..., dim].
    """
    t_m = torch.as_tensor(t_m)
    t = torch.as_tensor(t, device=t_m.device)
    if t.is_floating_point() or t_m.is_floating_point():
        age = t.to(torch.float64) - t_m.to(torch.float64)
    else:
        age = t.to(torch.int64) - t_m.to(torch.int64)
    out = pe_time(age, dim, t_max, schedule)
    if not (t.dtype == torch.float64 or t_m.dtype == torch.float64):
        out = out.float()
    return out


class Fourier3D(nn.Module):
    """Thin module around :func:`pe_3d`; the workspace box is stored as buffers.

    forward(xyz [..., 3] metres) -> [..., out_dim].
    """

    def __init__(self, workspace_low: ArrayLike, workspace_high: ArrayLike, num_bands: int, include_input: bool = True):
        super().__init__()
        self.register_buffer("workspace_low", torch.as_tensor(workspace_low, dtype=torch.float32).clone())
        self.register_buffer("workspace_high", torch.as_tensor(workspace_high, dtype=torch.float32).clone())
        self.num_bands = int(num_bands)
        self.include_input = bool(include_input)
        self.out_dim = pe_3d_dim(self.num_bands, self.include_input)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        return pe_3d(xyz, self.workspace_low, self.workspace_high, self.num_bands, self.include_input)

    def extra_repr(self) -> str:
        return f"num_bands={self.num_bands}, include_input={self.include_input}, out_dim={self.out_dim}"


class TimeEncoding(nn.Module):
    """Thin module around :func:`pe_time` / :func:`pe_time_relative`.

    forward(t [...]) -> [..., dim];  relative(t_m [...], t) -> [..., dim].
    """

    def __init__(self, dim: int, t_max: float, schedule: str = "paper"):
        super().__init__()
        time_frequencies(dim, t_max, schedule)  # validate
        self.dim = int(dim)
        self.t_max = float(t_max)
        self.schedule = schedule
        self.out_dim = self.dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return pe_time(t, self.dim, self.t_max, self.schedule)

    def relative(self, t_m: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return pe_time_relative(t_m, t, self.dim, self.t_max, self.schedule)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, t_max={self.t_max}, schedule={self.schedule!r}"

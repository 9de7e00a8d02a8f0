"""``DecoupledMemoryAttention``: the paper's decoupled read/write baseline (Table "Ablation study",
"Decoupled (separate match + readout)", ``UMAConfig.readout="decoupled"``).

The paper's argument for UMA ("Why Unifying Read and Write Matters") is that a two-module pipeline,
separate matching for the update and a separate Q-Former for the readout, prevents the
bidirectional flow between what the policy reads and how the memory is written. This module is
that pipeline, with the same interface and outputs as ``UnifiedMemoryAttention`` so that
``GaussianMemory`` swaps it in:

- **Matcher** (write stream): ``L_m = ceil(L/2)`` layers over the observation tokens Q_obs only
  (self-attention among them, time-biased cross-attention against the memory tokens, FFN; the
  same ``UMALayer`` blocks as UMA). A_match is the last cross-attention's probabilities, with
  the same geometric matching prior and null slot as UMA, so the matching itself is no weaker.
- **Q-Former readout** (read stream): ``L_r = floor(L/2)`` layers over the K read queries only
  (self-attention among the queries, cross-attention against the memory tokens, FFN), then
  Z_mem = Linear(Q_read^(L_r)) as in UMA.

No token of one stream ever attends to a token of the other: the read queries never see the
observation (no read-to-write coupling through shared self-attention) and the observation rows
never see what the policy asks for (no write-to-read coupling). Each stream has its own
time-bias MLP_T. Splitting UMA's L layers between the two stacks keeps the parameter count
matched ("matched parameters" in the paper): the two stacks hold L layers of the same width,
and the only extra parameters are the second MLP_T (a few hundred; about 0.5 % at the tiny
sizes, far less at the paper's). ``tests/test_variants.py`` checks the ratio is within 10 %.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from gm_rl.modules.uma import UMALayer, attention_outputs, entry_bias, geometric_prior


def split_layers(layers: int) -> tuple:
    """(matcher layers, readout layers) for UMA's ``layers``: ceil(L/2), floor(L/2)."""
    if layers < 2:
        raise ValueError(
            f"UMAConfig.layers must be >= 2 with UMAConfig.readout='decoupled' (one matching and one "
            f"readout layer at UMA's parameter count), got {layers}"
        )
    return (layers + 1) // 2, layers // 2


class DecoupledMemoryAttention(nn.Module):
    """Separate matching and Q-Former readout over memory tokens (see the module docstring).

    forward(q_obs [B,N_o,d], obs_mask [B,N_o] bool, q_read [B,K,d], mem_tokens [B,N,d],
    mem_valid [B,N] bool, time_features [B,N,2N_T], existence [B,N], obs_centroid [B,N_o,3],
    mem_centroid [B,N,3]) ->
    dict(q_obs [B,N_o,d], q_read [B,K,d], z_mem [B,K,d_llm], match [B,N_o,N], null [B,N_o]),
    as ``UnifiedMemoryAttention``.
    """

    def __init__(
        self, dim: int, heads: int, layers: int, ffn_mult: int, time_dim: int, llm_dim: int,
        match_sigma: float | None = 0.05, existence_bias: bool = True,
    ):
        super().__init__()
        n_match, n_read = split_layers(layers)
        self.existence_bias = existence_bias
        self.log_sigma = None if match_sigma is None else nn.Parameter(torch.tensor(math.log(match_sigma)))
        self.match_layers = nn.ModuleList([UMALayer(dim, heads, ffn_mult) for _ in range(n_match)])
        self.read_layers = nn.ModuleList([UMALayer(dim, heads, ffn_mult) for _ in range(n_read)])
        self.match_time_bias = nn.Sequential(nn.Linear(time_dim, 32), nn.ReLU(), nn.Linear(32, 1))
        self.read_time_bias = nn.Sequential(nn.Linear(time_dim, 32), nn.ReLU(), nn.Linear(32, 1))
        self.read_proj = nn.Linear(dim, llm_dim)

    def match(self, q_obs, obs_mask, mem_tokens, mem_valid, time_features, existence, obs_centroid, mem_centroid):
        """The write stream alone: (q_obs^(L_m) [B,N_o,d], A_match [B,N_o,N])."""
        bias = entry_bias(self.match_time_bias, time_features, existence, self.existence_bias)
        prior = geometric_prior(self.log_sigma, obs_centroid, mem_centroid)
        # a frame without object tokens would leave self-attention nothing to attend to (NaN): let its
        # padded rows attend each other; their outputs are finite and their match is zeroed below
        pad = ~obs_mask & obs_mask.any(-1, keepdim=True)
        q, probs = q_obs, None
        for layer in self.match_layers:
            q, probs = layer(q, pad, mem_tokens, bias, mem_valid, prior)
        return q, probs * obs_mask.unsqueeze(-1)  # padded observation rows match nothing

    def read(self, q_read, mem_tokens, mem_valid, time_features, existence):
        """The read stream alone (Q-Former over the read queries): q_read^(L_r) [B,K,d]."""
        bias = entry_bias(self.read_time_bias, time_features, existence, self.existence_bias)
        q = q_read
        for layer in self.read_layers:
            q, _ = layer(q, None, mem_tokens, bias, mem_valid)
        return q

    def forward(self, q_obs, obs_mask, q_read, mem_tokens, mem_valid, time_features, existence, obs_centroid, mem_centroid):
        q_obs_out, match = self.match(
            q_obs, obs_mask, mem_tokens, mem_valid, time_features, existence, obs_centroid, mem_centroid
        )
        q_read_out = self.read(q_read, mem_tokens, mem_valid, time_features, existence)
        return attention_outputs(q_obs_out, q_read_out, self.read_proj, match)

"""``UnifiedMemoryAttention``: one attention stack that reads the memory and produces write signals.

Paper section "Unified Memory Attention (UMA)": Q_uni = [Q_obs; Q_read] goes through L layers of

    Q^ = LN(SelfAttn(Q) + Q)                 (eq. uma_self)
    Q- = LN(TimeAttn(Q^, G_mem) + Q^)        (eq. uma_cross)
    Q  = LN(FFN(Q-) + Q-)                    (eq. uma_ffn)

with TimeAttn = softmax(Q W_Q (G W_K)^T / sqrt(d_k) + B_T) G W_V. Read stream: Z_mem =
Linear(Q_read^(L)); write stream: A_match = the observation rows of the last cross-attention
(averaged over heads).

Beyond the paper, and why:
- B_T is one scalar per memory entry, MLP_T(PE_T^rel(t_m, t)), shared across heads (as the paper
  says) and across queries (the paper's (N_o+K) x N_m matrix, broadcast): it only depends on the
  entry's age, and sharing keeps the cost linear in N.
- log(e_k) is added to the logits (DESIGN section 5), so soft existence shapes the readout and
  the action loss reaches e_k; invalid slots are masked out. ``existence_bias=False``
  (``MemoryConfig.soft_existence=False``, the ablation without soft existence) leaves it out.
- A learned null key/value per layer ("attention sink") absorbs the attention of observations
  that match nothing, so an empty memory is well defined and 1 - mass-on-null measures matching.
- Observation rows get a geometric prior -||mu_bar_j - c_k||^2 / (2 sigma^2), c_k the centroid of
  entry k's memory object, with a learnable sigma (init ``MemoryConfig.match_sigma``): before
  training, attention is near uniform and an object token would match every memory entry alike;
  the prior makes an untrained UMA match tokens to the memory objects they overlap (centroids,
  not single Gaussians, so extended objects such as the table match as a whole), and learning
  can widen it for objects that move.
"""
from __future__ import annotations

import math

import torch
from torch import nn

NEG_INF = -1e9


def geometric_prior(log_sigma, obs_centroid, mem_centroid, num_read: int = 0):
    """-||mu_bar_j - c_k||^2 / (2 sigma^2) for the observation rows (obs_centroid [B,N_o,3] against
    mem_centroid [B,N,3]), then ``num_read`` rows of 0: [B, N_o+num_read, N]; None without sigma."""
    if log_sigma is None:
        return None
    dist2 = torch.cdist(obs_centroid, mem_centroid).square()
    prior = -dist2 / (2 * torch.exp(2 * log_sigma))
    if not num_read:
        return prior
    return torch.cat([prior, prior.new_zeros(prior.shape[0], num_read, prior.shape[2])], 1)


def entry_bias(time_bias: nn.Module, time_features, existence, use_existence: bool = True):
    """B_T = MLP_T(PE_T^rel(t_m, t)) [B,N] from time_features [B,N,2N_T], plus log(e_k) (existence
    [B,N]) when ``use_existence``."""
    bias = time_bias(time_features).squeeze(-1)
    return bias + torch.log(existence.clamp(min=1e-6)) if use_existence else bias


class TimeBiasedCrossAttention(nn.Module):
    """Multi-head cross-attention of queries [B,Q,d] against memory tokens [B,N,d] with an additive
    per-entry bias [B,N] and a null slot; returns (out [B,Q,d], probs over real slots [B,Q,N])."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"UMA dim {dim} must be divisible by heads {heads}")
        self.heads, self.dk = heads, dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.null_kv = nn.Parameter(torch.randn(2, heads, self.dk) * 0.02)

    def forward(self, query, memory, bias, valid, query_bias=None):
        """query [B,Q,d], memory [B,N,d], bias [B,N], valid [B,N], query_bias [B,Q,N] or None."""
        b, nq, _ = query.shape
        n = memory.shape[1]
        q = self.q(query).view(b, nq, self.heads, self.dk).transpose(1, 2)  # [B,H,Q,dk]
        k, v = self.kv(memory).view(b, n, 2, self.heads, self.dk).permute(2, 0, 3, 1, 4)  # [B,H,N,dk] each
        k = torch.cat([k, self.null_kv[0].view(1, self.heads, 1, self.dk).expand(b, -1, -1, -1)], 2)
        v = torch.cat([v, self.null_kv[1].view(1, self.heads, 1, self.dk).expand(b, -1, -1, -1)], 2)
        bias = torch.where(valid, bias, torch.full_like(bias, NEG_INF))
        bias = torch.cat([bias, bias.new_zeros(b, 1)], 1)  # the null slot is always there (also when N = 0)
        logits = q @ k.transpose(-1, -2) / math.sqrt(self.dk) + bias[:, None, None, :]
        if query_bias is not None:
            logits = logits + torch.cat([query_bias, query_bias.new_zeros(b, nq, 1)], -1).unsqueeze(1)
        probs = logits.softmax(-1)
        out = (probs @ v).transpose(1, 2).reshape(b, nq, -1)
        return self.out(out), probs[..., :n].mean(1)


class UMALayer(nn.Module):
    def __init__(self, dim: int, heads: int, ffn_mult: int):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross = TimeBiasedCrossAttention(dim, heads)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_mult * dim), nn.GELU(), nn.Linear(ffn_mult * dim, dim))
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(3)])

    def forward(self, q, query_pad, memory, bias, valid, query_bias=None):
        attn, _ = self.self_attn(q, q, q, key_padding_mask=query_pad, need_weights=False)
        q = self.norms[0](attn + q)
        cross, probs = self.cross(q, memory, bias, valid, query_bias)
        q = self.norms[1](cross + q)
        return self.norms[2](self.ffn(q) + q), probs


def attention_outputs(q_obs, q_read, read_proj, match) -> dict:
    """The outputs every memory attention returns (unified or decoupled): q_obs [B,N_o,d], q_read
    [B,K,d], z_mem = read_proj(q_read) [B,K,d_llm], match [B,N_o,N] and null = 1 - matched mass [B,N_o]."""
    return dict(q_obs=q_obs, q_read=q_read, z_mem=read_proj(q_read), match=match, null=1.0 - match.sum(-1))


class UnifiedMemoryAttention(nn.Module):
    """L UMA layers over [Q_obs; Q_read] against memory tokens.

    forward(q_obs [B,N_o,d], obs_mask [B,N_o] bool, q_read [B,K,d], mem_tokens [B,N,d],
    mem_valid [B,N] bool, time_features [B,N,2N_T], existence [B,N], obs_centroid [B,N_o,3],
    mem_centroid [B,N,3] (centroid of each entry's memory object)) ->
    dict(q_obs [B,N_o,d], q_read [B,K,d], z_mem [B,K,d_llm], match [B,N_o,N], null [B,N_o]).
    """

    def __init__(
        self, dim: int, heads: int, layers: int, ffn_mult: int, time_dim: int, llm_dim: int,
        match_sigma: float | None = 0.05, existence_bias: bool = True,
    ):
        super().__init__()
        self.existence_bias = existence_bias
        self.log_sigma = None if match_sigma is None else nn.Parameter(torch.tensor(math.log(match_sigma)))
        self.layers = nn.ModuleList([UMALayer(dim, heads, ffn_mult) for _ in range(layers)])
        self.time_bias = nn.Sequential(nn.Linear(time_dim, 32), nn.ReLU(), nn.Linear(32, 1))
        self.read_proj = nn.Linear(dim, llm_dim)

    def geometric_prior(self, obs_centroid, mem_centroid, num_read: int):
        """-||mu_bar_j - c_k||^2 / (2 sigma^2) for observation rows, 0 for read rows: [B, N_o+K, N]."""
        return geometric_prior(self.log_sigma, obs_centroid, mem_centroid, num_read)

    def entry_bias(self, time_features, existence):
        """Per-entry logit bias [B,N]: B_T = MLP_T(PE_T^rel) (+ log e_k with soft existence)."""
        return entry_bias(self.time_bias, time_features, existence, self.existence_bias)

    def forward(self, q_obs, obs_mask, q_read, mem_tokens, mem_valid, time_features, existence, obs_centroid, mem_centroid):
        n_o = q_obs.shape[1]
        q = torch.cat([q_obs, q_read], 1)
        pad = torch.cat([~obs_mask, torch.zeros(q_read.shape[:2], dtype=torch.bool, device=q.device)], 1)
        bias = self.entry_bias(time_features, existence)
        query_bias = self.geometric_prior(obs_centroid, mem_centroid, q_read.shape[1])
        probs = None
        for layer in self.layers:
            q, probs = layer(q, pad, mem_tokens, bias, mem_valid, query_bias)
        match = probs[:, :n_o] * obs_mask.unsqueeze(-1)  # padded observation rows match nothing
        return attention_outputs(q[:, :n_o], q[:, n_o:], self.read_proj, match)

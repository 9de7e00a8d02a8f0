"""``TokenMemory``: a MemoryVLA-style 2D token memory, the paper's "2D vs 3D memory" ablation
(``PolicyConfig.memory_type="token2d"``).

MemoryVLA (Shi et al. 2025, "Perceptual-cognitive memory in vision-language-action models for
robotic manipulation") keeps a bank of past 2D visual tokens with a temporal positional encoding,
retrieves from it by cross-attention and consolidates it when full by merging similar entries.
The GaussMemory paper replaces the 3D Gaussian memory by such "a 2D token buffer (same UMA
architecture, same backbone)" to show that the 3D representation, not the presence of memory, is
what helps. This module is that buffer:

- **Bank** (the recurrent state, in the env's tensordict like the Gaussian memory; the primer of
  ``make_tensordict_primer()`` empties it at reset): ``("memory","token")`` [B,S,d] past 2D tokens,
  ``("memory","time")`` int64 [B,S] the step each entry was written (or last merged into),
  ``("memory","valid")`` bool [B,S]; S = ``MemoryConfig.token_bank``, d = ``UMAConfig.dim``.
  Live entries are packed at the front, oldest first. The keys sit under ``("memory", ...)``
  because this bank *is* the policy's memory in this variant (there is no Gaussian memory):
  ``MemoryCommit``, the soak and the collectors' memory-dropping ``postproc`` treat it as such.
- **Write**: each step's 2D tokens, z_2d [B,P,d_llm] of the ``VisualTokenizer`` (all P = V x
  grid^2 tokens of the frame) through a learned linear projection to width d (MemoryVLA's
  perceptual compression in its simplest form), are pushed into the bank. When the bank is full,
  ``MemoryConfig.token_consolidation`` decides: ``"fifo"`` drops the oldest entries, ``"merge"``
  averages each new token into its most similar entry (cosine similarity), MemoryVLA's
  consolidation, so the bank keeps a summary of the whole episode. The bank ops are the pure
  tensor functions ``push_fifo`` and ``push_merge``.
- **Read**: UMA's layers (``UMALayer``: self-attention, time-biased cross-attention with a null
  slot, FFN) over [current tokens; read queries] against the bank, whose entries carry
  PE_T(t - t_entry) (``gm_rl.encodings.pe_time``, as MLP_T bias and as an added token
  encoding); Z_mem = Linear(Q_read^(L)) [B,K,d_llm], the shape of the Gaussian memory's.

The write lands under ``("next","memory", ...)`` every step (``MemoryCommit`` then keeps it where a
write is due, as for the Gaussian memory); with ``"write_memory"`` [B,1] False nowhere, the write
is skipped (single-step training). Gradients flow through the stored tokens across steps in
sequence-mode training (to the projection and the ``VisualTokenizer``).

- **Object queries** (``objects=True``; ``make_policy`` sets it where the policy has the
  ``TargetPointer``, whose candidates are object tokens): the frame is also perceived as Gaussians
  by the frozen FF-3DGS encoder, and its object tokens Q_obs [B,N_o,d] (``object_queries``, the
  same as ``GaussianMemory``'s) join the UMA rows, [Q_obs; current tokens; read queries], padded
  objects masked out of self-attention. The rows of Q_obs after the layers go to
  ``("uma","q_obs")``, as ``GaussianMemory`` writes them, so the pointer chooses among objects that
  have read the 2D bank instead of the 3D memory. Only the memory differs between the two variants:
  the perception of the current frame is the same.

Keys (batch dims [B]): reads ``("policy","z_2d")`` [B,P,d_llm], ``("uma","read_queries")`` [B,K,d],
``("memory", "token"|"time"|"valid")``, ``"step_count"`` [B,1] and optionally ``"write_memory"``
(with ``objects=True`` also ``live`` [B,M], ``("objects","centroid"|"mask")`` [B,N_o,3] / [B,N_o]
and, with ``memory.tcp_relative``, ``("obs","proprio")``); writes ``("uma","z_mem")`` [B,K,d_llm],
``("uma","inserted")`` [B] (tokens that took an entry of their own), ``("uma","pruned")`` [B]
(entries that left the bank: FIFO evictions, or new tokens merged into an existing entry),
``("next","memory", ...)`` and, with ``objects=True``, ``("uma","q_obs")`` [B,N_o,d].
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from gm_rl.config import Config, check_choice
from gm_rl.encodings import pe_time
from gm_rl.modules.gaussian_memory import LIVE_KEYS, object_queries, tracker_state
from gm_rl.modules.gaussian_tokens import GaussianTokenizer
from gm_rl.modules.uma import UMALayer

BANK_KEYS = ("token", "time", "valid")
MEMORY_KEYS = [("memory", k) for k in BANK_KEYS]


# --------------------------------------------------------------------------------------------
# bank operations (pure functions: new tensors, inputs untouched, differentiable in the tokens)
# --------------------------------------------------------------------------------------------


def _pack(tokens, time, valid):
    """Zero the free entries (stale values never linger in the state)."""
    return tokens * valid.unsqueeze(-1).to(tokens.dtype), torch.where(valid, time, torch.zeros_like(time)), valid


def push_fifo(tokens, time, valid, new, new_time, new_valid):
    """Append ``new`` tokens to a FIFO bank, dropping the oldest entries when it is full.

    Args:
        tokens: [B,S,D] bank entries, live ones packed at the front, oldest first.
        time: int64 [B,S] step of each entry; valid: bool [B,S].
        new: [B,M,D] tokens to push (in order); new_time: int64 [B] their step;
        new_valid: bool [B,M] which of them to push.
    Returns:
        (tokens [B,S,D], time [B,S], valid [B,S], inserted [B], evicted [B]): the newest S of the
        old live entries followed by the pushed ones, packed at the front in chronological order;
        free entries hold 0.
    """
    s, m = tokens.shape[1], new.shape[1]
    all_tokens = torch.cat([tokens, new.to(tokens.dtype)], 1)
    all_time = torch.cat([time, new_time.reshape(-1, 1).to(time.dtype).expand(-1, m)], 1)
    all_valid = torch.cat([valid, new_valid.to(torch.bool)], 1)
    order = torch.argsort((~all_valid).to(torch.int8), dim=1, stable=True)  # live first, in their order
    live = all_valid.sum(1)
    evicted = (live - s).clamp(min=0)
    idx = order.gather(1, (evicted.unsqueeze(1) + torch.arange(s, device=order.device)).clamp(max=s + m - 1))
    out_valid = torch.arange(s, device=order.device) < (live - evicted).unsqueeze(1)
    out_tokens = all_tokens.gather(1, idx.unsqueeze(-1).expand(-1, -1, all_tokens.shape[-1]))
    out = _pack(out_tokens, all_time.gather(1, idx), out_valid)
    return (*out, new_valid.sum(1), evicted)


def push_merge(tokens, time, valid, new, new_time, new_valid):
    """Push ``new`` tokens one at a time: into the first free entry while there is one, else merged
    into the most similar live entry by averaging, entry <- (entry + token) / 2, its time becoming
    ``new_time`` (MemoryVLA's similarity consolidation). Similarity is the cosine of detached
    tokens (a discrete choice, as slot selection in ``gm_rl.memory.ops``).

    Arguments as :func:`push_fifo`. Returns (tokens, time, valid, inserted [B], merged [B]).
    """
    s = tokens.shape[1]
    new_time = new_time.reshape(-1).to(time.dtype)
    inserted = torch.zeros_like(new_time)
    merged = torch.zeros_like(new_time)
    slots = torch.arange(s, device=tokens.device)
    for j in range(new.shape[1]):
        token, push = new[:, j].to(tokens.dtype), new_valid[:, j].to(torch.bool)
        live = valid.sum(1)
        full = live >= s
        sim = F.cosine_similarity(tokens.detach(), token.detach().unsqueeze(1), dim=-1)
        target = torch.where(valid, sim, torch.full_like(sim, -torch.inf)).argmax(1)
        slot = torch.where(full, target, live.clamp(max=s - 1))
        hit = (slots == slot.unsqueeze(1)) & push.unsqueeze(1)  # [B,S]: the entry this token lands in
        old = tokens.gather(1, slot.view(-1, 1, 1).expand(-1, 1, tokens.shape[-1])).squeeze(1)
        value = torch.where(full.unsqueeze(-1), 0.5 * (old + token), token)
        tokens = torch.where(hit.unsqueeze(-1), value.unsqueeze(1), tokens)
        time = torch.where(hit, new_time.unsqueeze(1), time)
        valid = valid | hit
        inserted = inserted + (push & ~full).long()
        merged = merged + (push & full).long()
    return (*_pack(tokens, time, valid), inserted, merged)


PUSH = {"fifo": push_fifo, "merge": push_merge}


# --------------------------------------------------------------------------------------------
# state
# --------------------------------------------------------------------------------------------


def token_memory_primer(cfg: Config) -> TensorDictPrimer:
    """The env transform of the token memory variant: an empty bank under ``("memory", ...)`` and
    the sub-task tracker's ``("policy","subtask"|"completed")``, zero at reset (``memory_primer``
    returns this one for ``policy.memory_type="token2d"``)."""
    s, d = cfg.memory.token_bank, cfg.uma.dim
    bank = Composite(
        token=Unbounded(shape=(s, d)),
        time=Unbounded(shape=(s,), dtype=torch.int64),
        valid=Categorical(2, shape=(s,), dtype=torch.bool),
    )
    tracker, reset = tracker_state(cfg)
    defaults = {("memory", k): 0 for k in BANK_KEYS}
    defaults.update(reset)
    return TensorDictPrimer(Composite(memory=bank, policy=tracker), default_value=defaults, expand_specs=True)


def empty_bank(batch: int, slots: int, dim: int, device=None) -> TensorDict:
    """An empty bank [batch] of ``slots`` entries of width ``dim``."""
    return TensorDict(
        token=torch.zeros(batch, slots, dim, device=device),
        time=torch.zeros(batch, slots, dtype=torch.int64, device=device),
        valid=torch.zeros(batch, slots, dtype=torch.bool, device=device),
        batch_size=[batch], device=device,
    )


# --------------------------------------------------------------------------------------------
# module
# --------------------------------------------------------------------------------------------


class TokenMemory(TensorDictModuleBase):
    """Read and write the 2D token bank (see the module docstring); ``objects=True``: the observation's
    object tokens read it too and are written to ``("uma","q_obs")``."""

    def __init__(self, cfg: Config, objects: bool = False):
        super().__init__()
        self.in_keys = [("policy", "z_2d"), ("uma", "read_queries"), *MEMORY_KEYS, "step_count"]
        self.out_keys = [("uma", "z_mem"), ("uma", "inserted"), ("uma", "pruned")] + [("next", *k) for k in MEMORY_KEYS]
        self.tokenizer = None
        if objects:  # the same object tokens as GaussianMemory's Q_obs, from the frozen encoder's live Gaussians
            self.tokenizer = GaussianTokenizer(cfg.memory, cfg.uma.dim)
            self.in_keys += LIVE_KEYS + [("objects", "centroid"), ("objects", "mask")]
            self.in_keys += [("obs", "proprio")] if cfg.memory.tcp_relative else []
            self.out_keys.append(("uma", "q_obs"))
        mem, uma = cfg.memory, cfg.uma
        check_choice("memory.token_consolidation", mem.token_consolidation)
        if mem.token_bank < 1:
            raise ValueError(f"MemoryConfig.token_bank must be >= 1 with policy.memory_type='token2d', got {mem.token_bank}")
        if uma.num_read < 1:
            raise ValueError(f"UMAConfig.num_read must be >= 1, got {uma.num_read}")
        self.cfg = cfg
        self.mem_keys = list(MEMORY_KEYS)
        self.push = PUSH[mem.token_consolidation]
        d, time_dim = uma.dim, 2 * mem.time_bands
        self.proj_in = nn.Linear(uma.llm_dim, d)  # z_2d (width d_llm, the backbone's) -> bank width d
        self.proj_time = nn.Linear(time_dim, d)
        self.time_bias = nn.Sequential(nn.Linear(time_dim, 32), nn.ReLU(), nn.Linear(32, 1))  # B_T, as UMA's
        self.layers = nn.ModuleList([UMALayer(d, uma.heads, uma.ffn_mult) for _ in range(uma.layers)])
        self.read_proj = nn.Linear(d, uma.llm_dim)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The env transform that makes the bank part of the env state (empty at reset)."""
        return token_memory_primer(self.cfg)

    def initial_state(self, batch: int, device=None) -> TensorDict:
        """An empty bank [batch] (what the primer gives at reset; sequence-mode training starts here)."""
        return empty_bank(batch, self.cfg.memory.token_bank, self.cfg.uma.dim, device)

    def time_features(self, age: torch.Tensor) -> torch.Tensor:
        """PE_T(age) [..., 2N_T] of ages (steps) [...]."""
        mem = self.cfg.memory
        return pe_time(age, 2 * mem.time_bands, mem.t_max).to(self.proj_time.weight.dtype)

    def _check_inputs(self, tensordict: TensorDictBase, memory: TensorDictBase, z_2d: torch.Tensor) -> None:
        if tensordict.batch_dims != 1:
            raise ValueError(f"TokenMemory expects one batch dim [B], got batch size {tuple(tensordict.batch_size)}")
        expected = (tensordict.batch_size[0], self.cfg.memory.token_bank, self.cfg.uma.dim)
        if tuple(memory.get("token").shape) != expected:
            raise ValueError(
                f"('memory','token') must be {list(expected)} (MemoryConfig.token_bank, UMAConfig.dim), got "
                f"{list(memory.get('token').shape)}: build the env with make_env(..., memory=config), the whole "
                "Config with policy.memory_type='token2d'"
            )
        if z_2d.shape[-1] != self.proj_in.in_features:
            raise ValueError(f"('policy','z_2d') must be [B,P,{self.proj_in.in_features}] (UMAConfig.llm_dim), "
                             f"got {tuple(z_2d.shape)}")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        memory = tensordict.get("memory", None)
        if memory is None or "token" not in memory.keys():
            raise KeyError(
                "TokenMemory reads ('memory','token'|'time'|'valid'): build the env with make_env(..., "
                "memory=config), passing the whole Config (policy.memory_type='token2d'), not config.memory"
            )
        z_2d = tensordict.get(("policy", "z_2d"))
        self._check_inputs(tensordict, memory, z_2d)
        t = tensordict.get("step_count").reshape(-1).long()
        tokens, time, valid = (memory.get(k) for k in BANK_KEYS)

        current = self.proj_in(z_2d)  # [B,P,d]: this frame's tokens, as they would be stored
        age_features = self.time_features((t.unsqueeze(1) - time).clamp(min=0))  # [B,S,2N_T]
        keys = tokens + self.proj_time(age_features)
        bias = self.time_bias(age_features).squeeze(-1)
        q_2d = current + self.proj_time(self.time_features(torch.zeros_like(t))).unsqueeze(1)  # age 0
        read = tensordict.get(("uma", "read_queries"))
        q, pad, n_o = torch.cat([q_2d, read], 1), None, 0
        if self.tokenizer is not None:
            q_obs, _ = object_queries(self.tokenizer, tensordict, self.cfg.encoder.max_objects, self.cfg.memory.tcp_relative)
            n_o = q_obs.shape[1]
            pad = torch.cat([~tensordict.get(("objects", "mask")), torch.zeros(q.shape[:2], dtype=torch.bool, device=q.device)], 1)
            q = torch.cat([q_obs, q], 1)
        for layer in self.layers:
            q, _ = layer(q, pad, keys, bias, valid)
        tensordict.set(("uma", "z_mem"), self.read_proj(q[:, n_o + current.shape[1]:]))
        if self.tokenizer is not None:
            tensordict.set(("uma", "q_obs"), q[:, :n_o])  # the object tokens after reading the bank (TargetPointer)

        write = tensordict.get("write_memory", None)
        write = torch.ones_like(t, dtype=torch.bool) if write is None else write.reshape(-1).bool()
        if bool(write.any()):
            push = write.unsqueeze(1).expand(-1, current.shape[1])
            tokens, time, valid, inserted, pruned = self.push(tokens, time, valid, current, t, push)
        else:  # nothing would land (single-step training): skip the write
            inserted = pruned = torch.zeros_like(t)
        tensordict.set(("next", "memory"), TensorDict(token=tokens, time=time, valid=valid, batch_size=memory.batch_size))
        tensordict.set(("uma", "inserted"), inserted)
        tensordict.set(("uma", "pruned"), pruned)
        return tensordict

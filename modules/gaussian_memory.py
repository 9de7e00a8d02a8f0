"""``GaussianMemory``: read + write of the 3D Gaussian scene memory as one TensorDictModule.

The memory is the policy's recurrent state, kept in the env's tensordict like ``LSTMModule``'s
hidden state (DESIGN section 5): this module reads ``("memory", ...)`` and writes the updated
memory to ``("next", "memory", ...)``; ``make_tensordict_primer()`` registers the keys with the env
(empty at reset), so ``step_mdp`` carries them from step to step.

Keys (batch dims [B]; one batch dim, as in a rollout step):
- reads ``("live", ...)``, ``("objects", ...)`` (from ``GaussianEncoder``), ``("memory", ...)``,
  ``("uma", "read_queries")`` [B,K,d], ``"step_count"`` [B,1] (TorchRL ``StepCounter``),
  the sub-task index tau [B,1] (``subtask_key``: ``("task","subtask")`` or ``("policy","subtask")``);
  optionally ``"write_memory"`` [B,1] bool (default: write every step) and, for the
  visibility-aware existence, ``("obs", "depth"|"intrinsics"|"cam2world")``;
- writes ``("uma", "z_mem")`` [B,K,d_llm], ``("uma", "q_obs")`` [B,N_o,d], ``("uma", "match")`` [B,N_o,N], ``("uma", "eta")`` [B,N],
  ``("uma", "p_new")`` [B,N_o], ``("uma", "displacement")`` [B,N,3] (each slot's step at eta = 1), ``("uma", "inserted")``/``("uma", "pruned")`` [B] and
  ``("next", "memory", ...)``, with ``MemoryConfig.ghost_capacity`` > 0 its ghost bank
  ``("next","memory","ghost", ...)`` updated by what the write retired (``gm_rl.memory.ghosts``).

Ablation switches (``gm_rl.config`` lists the rows): ``UMAConfig.readout="decoupled"`` swaps UMA for
``DecoupledMemoryAttention`` (separate matching + Q-Former readout); ``MemoryConfig.soft_existence
=False`` drops the log(e) attention bias and the writer's existence update; ``MemoryConfig.eta_mode``
and ``fixed_eta`` choose the writer's gate.

Bad input: a memory of another capacity or feature width than the config (e.g. an env built with
another ``memory=`` config) and a text embedding of another width than ``UMAConfig.text_dim``
raise ``ValueError`` naming the key. An empty memory (every slot free, e.g. all pruned) reads
well: the attention's null slot takes all the mass, so ``("uma","match")`` is 0 and ``z_mem`` is
finite. A frame without object tokens leaves the memory unchanged (``MemoryWriter``).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from gm_rl.config import Config, check_choice
from gm_rl.encodings import pe_time
from gm_rl.memory.ghosts import keep_ghosts
from gm_rl.memory.ops import object_centroid_of_slots
from gm_rl.memory.state import empty_memory, empty_slot_values, memory_keys, memory_specs
from gm_rl.modules.decoupled_memory_attention import DecoupledMemoryAttention
from gm_rl.modules.gaussian_tokens import GaussianTokenizer, pool_objects
from gm_rl.modules.memory_writer import MemoryWriter, contradicted_slots, visible_slots
from gm_rl.modules.uma import UnifiedMemoryAttention

IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)


SUBTASK = ("policy", "subtask")  # the policy's own sub-task index tau (SubtaskTracker)
COMPLETED = ("policy", "completed")  # whether its completion head fired at the previous step
STREAK = ("policy", "completion_streak")  # with completion_confirm > 1: the head's consecutive fires so far


def tracker_state(cfg: Config) -> tuple[Composite, dict]:
    """The sub-task tracker's state under ``"policy"`` and its reset values: ``("policy","subtask")``
    int64 [1] and ``("policy","completed")`` bool [1], zero; with ``cfg.policy.completion_confirm`` > 1
    also ``("policy","completion_streak")`` int64 [1], zero (``SubtaskTracker``); with
    ``cfg.policy.pointer_filter`` also the pointers' belief at the previous step (``TargetPointer``):
    ``("policy","pointer_belief"|"pointer_belief_centroid")`` float [2,N_o] / [N_o,3], zero, and
    ``("policy","pointer_belief_subtask")`` int64 [1], -1 (no belief yet)."""
    tracker = Composite(subtask=Unbounded(shape=(1,), dtype=torch.int64), completed=Binary(n=1, shape=(1,), dtype=torch.bool))
    defaults = {SUBTASK: 0, COMPLETED: 0}
    if cfg.policy.completion_confirm > 1:
        tracker["completion_streak"] = Unbounded(shape=(1,), dtype=torch.int64)
        defaults[STREAK] = 0
    if cfg.policy.pointer_filter:  # the pointers' belief at the previous step (TargetPointer), none at reset
        n_o = cfg.encoder.max_objects + (cfg.memory.ghost_capacity if cfg.policy.pointer_ghosts else 0)  # the candidates
        tracker["pointer_belief"] = Unbounded(shape=(2, n_o), dtype=torch.float32)
        tracker["pointer_belief_centroid"] = Unbounded(shape=(n_o, 3), dtype=torch.float32)
        tracker["pointer_belief_subtask"] = Unbounded(shape=(1,), dtype=torch.int64)
        defaults.update({("policy", "pointer_belief"): 0.0, ("policy", "pointer_belief_centroid"): 0.0,
                         ("policy", "pointer_belief_subtask"): -1})
    return tracker, defaults


def memory_primer(cfg: Config) -> TensorDictPrimer:
    """A ``TensorDictPrimer`` of the policy's recurrent state, zero at reset: an empty memory of
    ``cfg.memory`` under ``("memory", ...)`` and the sub-task tracker's ``("policy","subtask")``
    int64 [1] and ``("policy","completed")`` bool [1], with the pointers' belief where
    ``cfg.policy.pointer_filter`` is set (``tracker_state``).

    With ``cfg.policy.memory_type="token2d"`` the memory is the 2D token bank of
    ``gm_rl.modules.token_memory`` instead (its own ``("memory", ...)`` keys): pass the whole
    ``Config`` to ``make_env(..., memory=cfg)`` for that variant, since a ``MemoryConfig`` alone
    does not say which memory the policy has."""
    check_choice("policy.memory_type", cfg.policy.memory_type)
    if cfg.policy.memory_type == "token2d":
        from gm_rl.modules.token_memory import token_memory_primer  # (token_memory imports this module)

        return token_memory_primer(cfg)
    spec = cfg.memory.spec()
    leaves = memory_specs(spec, ())
    defaults = {}
    for key, value in empty_slot_values(spec).items():
        scalar = torch.as_tensor(value).flatten()[0].item()  # every free-slot value is constant per key,
        defaults[("memory", *((key,) if isinstance(key, str) else key))] = float(scalar)  # except quat (see tokens)
    tracker, reset = tracker_state(cfg)
    defaults.update(reset)
    return TensorDictPrimer(Composite(memory=leaves, policy=tracker), default_value=defaults, expand_specs=True)


class ReadQueries(TensorDictModuleBase):
    """q_k^read = q_k^learn + Proj_L(TextEnc(L)) + Proj_tau(PE_T(tau))  (eq. read_query).

    Reads ``("task","text_embedding")`` [B, text_dim] and tau [B, 1] from ``subtask_key``
    (``("policy","subtask")``, the policy's own index, or ``("task","subtask")``, the env's); writes
    ``("uma","read_queries")`` [B, K, d].
    """

    out_keys = [("uma", "read_queries")]

    def __init__(self, cfg: Config, subtask_key=("task", "subtask")):
        super().__init__()
        self.subtask_key = subtask_key
        self.in_keys = [("task", "text_embedding"), subtask_key]
        d, mem = cfg.uma.dim, cfg.memory
        self.mem = mem
        self.learned = nn.Parameter(torch.randn(cfg.uma.num_read, d) * 0.02)
        self.proj_text = nn.Linear(cfg.uma.text_dim, d)
        self.proj_tau = nn.Linear(2 * mem.time_bands, d)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        text = tensordict.get(("task", "text_embedding"))
        if text.shape[-1] != self.proj_text.in_features:
            raise ValueError(
                f"('task','text_embedding') must be [B, {self.proj_text.in_features}] (UMAConfig.text_dim; "
                f"set it to TextEncoder(path).dim for another text model), got {tuple(text.shape)}"
            )
        tau = tensordict.get(self.subtask_key).squeeze(-1)
        tau_encoding = pe_time(tau, 2 * self.mem.time_bands, self.mem.t_max).to(text.dtype)
        queries = self.learned + (self.proj_text(text) + self.proj_tau(tau_encoding)).unsqueeze(-2)
        tensordict.set(("uma", "read_queries"), queries)
        return tensordict


LIVE_KEYS = [("live", k) for k in ("mean", "log_scale", "quat", "opacity", "color", "feature", "valid", "group")]


def object_queries(tokenizer: GaussianTokenizer, tensordict: TensorDictBase, n_o: int, tcp_relative: bool):
    """Q_obs, the observation's object tokens before any attention: the live Gaussians' tokens
    mean-pooled per object slot plus PE_3D of the slot's centroid (and, with ``tcp_relative``, the
    centroid's encoding relative to the TCP). tensordict [B] with ``live`` [B,M], ``("objects","centroid")``
    [B,N_o,3] and, with ``tcp_relative``, ``("obs","proprio")`` [B,P] ending with the TCP pose (p, wxyz)
    -> (q_obs [B,N_o,d], the TCP position [B,3] or None)."""
    live = tensordict.get("live")
    centroid = tensordict.get(("objects", "centroid"))
    live_tokens = tokenizer(*(live.get(k) for k in ("mean", "log_scale", "quat", "opacity", "color", "feature")))
    q_obs = pool_objects(live_tokens, live.get("group"), n_o) + tokenizer.pos_encoding(centroid)
    if not tcp_relative:
        return q_obs, None
    proprio = tensordict.get(("obs", "proprio"), None)
    if proprio is None or proprio.shape[-1] < 7:
        raise ValueError(
            "MemoryConfig.tcp_relative needs ('obs','proprio') [B,P] ending with the TCP pose (p, wxyz), "
            f"got {None if proprio is None else tuple(proprio.shape)}; set memory.tcp_relative=False "
            "for an agent without a TCP"
        )
    origin = proprio[..., -7:-4].to(centroid.dtype)
    return q_obs + tokenizer.relative_encoding(centroid, origin), origin


TOKEN_KEYS = ("mean", "log_scale", "quat", "opacity", "color", "feature", "t_modified", "valid", "existence")


def _select_slots(memory: TensorDictBase, slots: torch.Tensor) -> TensorDict:
    """The entries of ``TOKEN_KEYS`` at slot indices ``slots`` [n] of a memory [B] of [B,N,...] -> [B] of [B,n,...]."""
    return TensorDict({k: memory.get(k).index_select(1, slots) for k in TOKEN_KEYS}, batch_size=memory.batch_size)


class GaussianMemory(TensorDictModuleBase):
    """Tokenize live and memory Gaussians, run UMA, and write the memory (see module docstring)."""

    def __init__(self, cfg: Config, subtask_key=("task", "subtask")):
        super().__init__()
        self.cfg = cfg
        self.subtask_key = subtask_key
        d, mem = cfg.uma.dim, cfg.memory
        if cfg.uma.num_read < 1:
            # with no read query, a frame without object tokens leaves self-attention nothing to attend to (NaN)
            raise ValueError(f"UMAConfig.num_read must be >= 1, got {cfg.uma.num_read}")
        time_dim = 2 * mem.time_bands
        self.tokenizer = GaussianTokenizer(mem, d)
        check_choice("uma.readout", cfg.uma.readout)
        # the decoupled baseline (separate matching + Q-Former readout) has UMA's interface and outputs
        attention = UnifiedMemoryAttention if cfg.uma.readout == "unified" else DecoupledMemoryAttention
        self.uma = attention(
            d, cfg.uma.heads, cfg.uma.layers, cfg.uma.ffn_mult, time_dim, cfg.uma.llm_dim, mem.match_sigma,
            existence_bias=mem.soft_existence,
        )
        self.writer = MemoryWriter(mem, d, time_dim, cfg.uma.eta_hidden)
        spec = mem.spec()
        self.mem_keys = [("memory", *((k,) if isinstance(k, str) else k)) for k in memory_keys(spec)]
        objects = [("objects", k) for k in ("centroid", "mask")]
        self.in_keys = LIVE_KEYS + objects + self.mem_keys + [("uma", "read_queries"), "step_count", subtask_key]
        if mem.tcp_relative:
            self.in_keys.append(("obs", "proprio"))
        self.out_keys = [("uma", k) for k in ("z_mem", "q_obs", "match", "eta", "p_new", "displacement", "inserted", "pruned")] + [
            ("next", *k) for k in self.mem_keys
        ]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The env transform that makes ``("memory", ...)`` part of the env state (empty at reset)."""
        return memory_primer(self.cfg)

    def initial_state(self, batch: int, device=None) -> TensorDict:
        """An empty memory [batch] (what the primer gives at reset; sequence-mode training starts here)."""
        return empty_memory(self.cfg.memory.spec(), batch, device=device)

    def memory_tokens(self, memory: TensorDictBase, t: torch.Tensor, origin: torch.Tensor | None = None):
        """Tokens [B,N,d] and PE_T^rel features [B,N,2N_T] of the memory at step ``t`` [B] (with the
        TCP-relative encoding when ``origin`` [B,3] is given)."""
        valid = memory.get("valid")
        quat = torch.where(valid.unsqueeze(-1), memory.get("quat"), memory.get("quat").new_tensor(IDENTITY_QUAT))
        time_features = self.tokenizer.time_features(memory.get("t_modified"), t)
        tokens = self.tokenizer(
            memory.get("mean"), memory.get("log_scale"), quat, memory.get("opacity"), memory.get("color"),
            memory.get("feature"), time_features,
        )
        if origin is not None:
            tokens = tokens + self.tokenizer.relative_encoding(memory.get("mean"), origin)
        return tokens, time_features

    def _check_inputs(self, tensordict: TensorDictBase, memory: TensorDictBase) -> None:
        """Shape-only checks (no pass over the data: this runs every env step)."""
        if tensordict.batch_dims != 1:
            raise ValueError(f"GaussianMemory expects one batch dim [B], got batch size {tuple(tensordict.batch_size)}")
        mem = self.cfg.memory
        b = tuple(tensordict.batch_size)
        for key, expected in (("valid", b + (mem.capacity,)), ("feature", b + (mem.capacity, mem.feature_dim))):
            got = tuple(memory.get(key).shape)
            if got != expected:
                raise ValueError(
                    f"('memory','{key}') must be {list(expected)} (MemoryConfig capacity={mem.capacity}, "
                    f"feature_dim={mem.feature_dim}), got {list(got)}: was the env built with another memory config?"
                )

    def geometric_write(self, tensordict: TensorDictBase, memory: TensorDictBase, t: torch.Tensor,
                        subtask: torch.Tensor, write: torch.Tensor):
        """The write of ``MemoryConfig.write_rule="geometric"`` alone (it reads no UMA output): the slots
        the views contradict fade, the live Gaussians the memory lacks are inserted, and what left joins
        the ghost bank. tensordict [B] with ``live``, ``("objects","mask")`` and ``("obs","depth"|"rgb"|
        "intrinsics"|"cam2world")``; memory [B]; t, subtask, write [B] -> (new memory [B], the writer's stats).
        ``gm_rl.ghost_replay`` calls it to replay demonstrations without the read."""
        new_memory, stats = self.writer.geometric_write(memory, tensordict.get("live"), tensordict.get(("objects", "mask")),
                                                        t, subtask, write, self.contradicted(tensordict, memory))
        return self._keep_ghosts(memory, new_memory, t), stats

    def contradicted(self, tensordict: TensorDictBase, memory: TensorDictBase) -> torch.Tensor:
        """The slots of ``memory`` [B] the views of ``tensordict`` contradict (:func:`contradicted_slots`
        with the config's margin and colour tolerance): [B, N] bool."""
        mem = self.cfg.memory
        return contradicted_slots(
            memory.get("mean"), memory.get("color"), memory.get("valid"),
            *(tensordict.get(("obs", k)) for k in ("depth", "rgb", "intrinsics", "cam2world")),
            margin=mem.carve_margin, colour_tol=mem.novelty_colour,
        )

    def _keep_ghosts(self, memory: TensorDictBase, new_memory: TensorDictBase, t: torch.Tensor) -> TensorDictBase:
        """What this write removed joins the ghost bank (``gm_rl.memory.ghosts``), where the memory has one."""
        mem = self.cfg.memory
        return keep_ghosts(memory, new_memory, t, mem.ghost_min_chroma) if mem.ghost_capacity else new_memory

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        live = tensordict.get("live")
        memory = tensordict.get("memory")
        self._check_inputs(tensordict, memory)
        t = tensordict.get("step_count").reshape(-1).long()
        subtask = tensordict.get(self.subtask_key).reshape(-1).long()
        n_o = self.cfg.encoder.max_objects
        obs_mask = tensordict.get(("objects", "mask"))
        centroid = tensordict.get(("objects", "centroid"))

        q_obs, origin = object_queries(self.tokenizer, tensordict, n_o, self.cfg.memory.tcp_relative)
        # Only the slots occupied in some env of the batch are tokenized and attended: a free slot's
        # logit is -1e9, so its attention weight is exactly 0 and leaving it out changes nothing
        # but the cost (an empty memory, e.g. at the start of every episode, costs no tokens).
        occupied = memory.get("valid").any(0).nonzero().squeeze(-1)
        read = _select_slots(memory, occupied)
        mem_tokens, read_time = self.memory_tokens(read, t, origin)
        out = self.uma(
            q_obs, obs_mask, tensordict.get(("uma", "read_queries")), mem_tokens, read.get("valid"),
            read_time, read.get("existence"), centroid, object_centroid_of_slots(memory).index_select(1, occupied),
        )
        match = out["match"].new_zeros(*out["match"].shape[:2], memory.get("valid").shape[-1])
        out["match"] = match.index_copy(2, occupied, out["match"])  # [B,N_o,N], 0 on free slots
        write = tensordict.get("write_memory", None)
        write = torch.ones_like(t, dtype=torch.bool) if write is None else write.reshape(-1).bool()
        if not bool(write.any()):  # nothing would land (e.g. single-step training): skip the write stream
            zero = torch.zeros_like(t)
            new_memory = memory.clone(False)
            stats = dict(eta=torch.zeros_like(memory.get("existence")), p_new=torch.zeros_like(obs_mask, dtype=centroid.dtype),
                         displacement=torch.zeros_like(memory.get("mean")), inserted=zero, pruned=zero)
        else:
            mem = self.cfg.memory
            if mem.write_rule == "geometric":
                new_memory, stats = self.geometric_write(tensordict, memory, t, subtask, write)
            else:
                time_features = self.tokenizer.time_features(memory.get("t_modified"), t)  # every slot: the writer's
                visible = None
                if mem.visibility_aware or mem.visibility_gate:
                    visible = visible_slots(
                        memory.get("mean"), memory.get("valid"),
                        *(tensordict.get(("obs", k)) for k in ("depth", "intrinsics", "cam2world")), margin=mem.visibility_margin,
                    )
                contradicted = self.contradicted(tensordict, memory) if mem.carve_learned else None
                new_memory, stats = self.writer(
                    memory, out["match"], out["q_obs"], obs_mask, centroid, live, time_features, t, subtask, write, visible,
                    contradicted,
                )
                new_memory = self._keep_ghosts(memory, new_memory, t)
        tensordict.set(("uma", "z_mem"), out["z_mem"])
        tensordict.set(("uma", "q_obs"), out["q_obs"])  # the observation tokens after UMA (TargetPointer)
        tensordict.set(("uma", "match"), out["match"])
        for key, value in stats.items():
            tensordict.set(("uma", key), value)
        tensordict.set(("next", "memory"), new_memory)
        return tensordict

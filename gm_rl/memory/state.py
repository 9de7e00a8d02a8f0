"""The fixed-capacity Temporal Gaussian Scene Memory as a TensorDict.

Paper, section "Temporal Gaussian Scene Memory": every memory entry is an augmented Gaussian

    G_i = (mu_i, Sigma_i, alpha_i, c_i, h_i,  t_i^c, t_i^m, tau_i, o_i, e_i)

The memory has a fixed number of slots N (``MemorySpec.capacity``) so that it batches, stacks
and lives in an env tensordict through a ``TensorDictPrimer`` (DESIGN section 5); the boolean
``valid`` marks the live slots.  The TensorDict returned here is the content of the env key
``"memory"`` (DESIGN section 4), i.e. its keys carry no ``"memory"`` prefix:

=====================  ==================  =========  =============================================
key                    shape               dtype      meaning
=====================  ==================  =========  =============================================
``mean``               [*B, N, 3]          float32    mu_i, metres, world frame
``log_scale``          [*B, N, 3]          float32    log of the per-axis std-devs (S = diag(exp))
``quat``               [*B, N, 4]          float32    rotation, wxyz, Sigma = R S S^T R^T
``opacity``            [*B, N, 1]          float32    alpha_i (activated, in [0, 1])
``color``              [*B, N, 3]          float32    c_i, RGB in [0, 1]
``feature``            [*B, N, F]          float32    h_i (semantic / SH features)
``t_created``          [*B, N]             int64      t_i^c, env step of insertion
``t_modified``         [*B, N]             int64      t_i^m, env step of the last update
``subtask``            [*B, N]             int64      tau_i, sub-task index at insertion
``object_id``          [*B, N]             int64      o_i, memory-assigned object id, -1 when free
``existence``          [*B, N]             float32    e_i in (0, 1); 0 in free slots
``valid``              [*B, N]             bool       slot holds a live Gaussian
``label/body_id``      [*B, N]             int64      (optional) ground-truth body, -1 = none
``label/body_coords``  [*B, N, 3]          float32    (optional) body-frame coordinates, metres
``ghost/mean``         [*B, G, 3]          float32    (optional) a retired object's mean position, metres
``ghost/color``        [*B, G, 3]          float32    (optional) its mean rgb in [0, 1]
``ghost/count``        [*B, G]             int64      (optional) how many of its Gaussians retired
``ghost/t_created``    [*B, G]             int64      (optional) the object's insertion step
``ghost/t_retired``    [*B, G]             int64      (optional) the step its last Gaussian retired
``ghost/object_id``    [*B, G]             int64      (optional) its memory object id, -1 when free
``ghost/valid``        [*B, G]             bool       (optional) the ghost slot holds a retired object
=====================  ==================  =========  =============================================

``*B`` is any leading batch shape (``[B]`` in a rollout, ``[B, T]`` in training); the TensorDict's
``batch_size`` is ``*B`` (the slot dimension N is *not* a batch dimension).  The ``label``
entries are supervision only: losses and metrics read them, policies must not.

The ``ghost`` entries (``MemorySpec.ghosts`` = G > 0, ``MemoryConfig.ghost_capacity``) are the
*ghost bank*: what the write removed, one entry per memory object, kept by
:func:`gm_rl.memory.ghosts.keep_ghosts`. Why: ``GM-PutBack-v1``'s goal is a place that nothing in
the scene marks any more; the memory's first copy of the cube marked it until the write retired it
(``docs/RESULTS.md``, the PutBack section: the retired copies put the cube within 2.5 cm in 12 of
12 put-backs). Slot operations (:func:`gm_rl.memory.ops.reset_slots`, ``insert``, ``prune``, ``cap``)
leave the bank alone.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple, Union

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded

__all__ = [
    "MemorySpec",
    "MemoryCheckError",
    "ATTRIBUTE_KEYS",
    "METADATA_KEYS",
    "LABEL_KEYS",
    "GHOST_KEYS",
    "memory_keys",
    "empty_memory",
    "empty_slot_values",
    "memory_specs",
    "check_memory",
]

# Gaussian attributes an observation carries (what ``insert`` copies from the new Gaussians).
ATTRIBUTE_KEYS: Tuple[str, ...] = ("mean", "log_scale", "quat", "opacity", "color", "feature")
# Temporal metadata and slot bookkeeping.
METADATA_KEYS: Tuple[str, ...] = (
    "t_created",
    "t_modified",
    "subtask",
    "object_id",
    "existence",
    "valid",
)
# Optional supervision labels (nested under "label").
LABEL_KEYS: Tuple[Tuple[str, str], ...] = (("label", "body_id"), ("label", "body_coords"))
# Optional ghost bank (nested under "ghost"): per retired memory object, not per slot.
GHOST_KEYS: Tuple[Tuple[str, str], ...] = tuple(
    ("ghost", k) for k in ("mean", "color", "count", "t_created", "t_retired", "object_id", "valid")
)

BatchSize = Union[int, Sequence[int], torch.Size]


@dataclass(frozen=True)
class MemorySpec:
    """Static description of the memory tensors.

    Args:
        capacity: N, the fixed number of slots (the paper's cap, 32768 in the "paper" preset).
        feature_dim: F, width of ``feature`` (h_i).
        label: whether the ``label/body_id`` and ``label/body_coords`` supervision entries exist.
        ghosts: G, the ghost bank's number of entries (0: no ``ghost/...`` keys).
    """

    capacity: int
    feature_dim: int
    label: bool = True
    ghosts: int = 0

    def __post_init__(self) -> None:
        if int(self.capacity) <= 0:
            raise ValueError(f"MemorySpec.capacity must be positive, got {self.capacity}")
        if int(self.feature_dim) < 0:
            raise ValueError(f"MemorySpec.feature_dim must be >= 0, got {self.feature_dim}")
        if int(self.ghosts) < 0:
            raise ValueError(f"MemorySpec.ghosts (MemoryConfig.ghost_capacity) must be >= 0, got {self.ghosts}")

    def trailing_shapes(self) -> Dict[Union[str, Tuple[str, str]], Tuple[Tuple[int, ...], torch.dtype]]:
        """Per-key (shape after the batch dims, dtype); the first entry of each shape is N (G for the
        ``ghost`` keys)."""
        n, f = int(self.capacity), int(self.feature_dim)
        out: Dict = {
            "mean": ((n, 3), torch.float32),
            "log_scale": ((n, 3), torch.float32),
            "quat": ((n, 4), torch.float32),
            "opacity": ((n, 1), torch.float32),
            "color": ((n, 3), torch.float32),
            "feature": ((n, f), torch.float32),
            "t_created": ((n,), torch.int64),
            "t_modified": ((n,), torch.int64),
            "subtask": ((n,), torch.int64),
            "object_id": ((n,), torch.int64),
            "existence": ((n,), torch.float32),
            "valid": ((n,), torch.bool),
        }
        if self.label:
            out[("label", "body_id")] = ((n,), torch.int64)
            out[("label", "body_coords")] = ((n, 3), torch.float32)
        g = int(self.ghosts)
        if g:
            out.update({
                ("ghost", "mean"): ((g, 3), torch.float32), ("ghost", "color"): ((g, 3), torch.float32),
                ("ghost", "count"): ((g,), torch.int64), ("ghost", "t_created"): ((g,), torch.int64),
                ("ghost", "t_retired"): ((g,), torch.int64), ("ghost", "object_id"): ((g,), torch.int64),
                ("ghost", "valid"): ((g,), torch.bool),
            })
        return out


class MemoryCheckError(ValueError):
    """Raised by :func:`check_memory`; the message names the offending key."""


def memory_keys(spec: MemorySpec):
    """The leaf keys of a memory TensorDict (nested keys as tuples), in a fixed order."""
    return list(spec.trailing_shapes().keys())


def _batch_tuple(batch_size: BatchSize) -> Tuple[int, ...]:
    if isinstance(batch_size, int):
        return (batch_size,)
    return tuple(int(b) for b in batch_size)


def empty_slot_values(
    spec: Optional[MemorySpec] = None, feature_dim: Optional[int] = None, device=None
) -> Dict[Union[str, Tuple[str, str]], torch.Tensor]:
    """The value one free slot holds, per key (shape = per-slot trailing shape, no N, no batch).

    mean/log_scale/color/opacity/feature/timestamps/subtask/body_coords = 0, quat = (1, 0, 0, 0)
    (identity, wxyz), object_id = -1, existence = 0, valid = False, label/body_id = -1; with
    ``spec.ghosts`` also the free ghost entry's (ghost/object_id = -1, ghost/valid = False, rest 0).
    Used by :func:`empty_memory` and by the ops that free slots; also suitable as per-leaf fill
    values for a ``TensorDictPrimer``.
    """
    if spec is None and feature_dim is None:
        raise ValueError("give spec or feature_dim")
    f = int(spec.feature_dim) if spec is not None else int(feature_dim)
    kw = dict(device=device)
    out: Dict = {
        "mean": torch.zeros(3, dtype=torch.float32, **kw),
        "log_scale": torch.zeros(3, dtype=torch.float32, **kw),
        "quat": torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float32, **kw),
        "opacity": torch.zeros(1, dtype=torch.float32, **kw),
        "color": torch.zeros(3, dtype=torch.float32, **kw),
        "feature": torch.zeros(f, dtype=torch.float32, **kw),
        "t_created": torch.zeros((), dtype=torch.int64, **kw),
        "t_modified": torch.zeros((), dtype=torch.int64, **kw),
        "subtask": torch.zeros((), dtype=torch.int64, **kw),
        "object_id": torch.full((), -1, dtype=torch.int64, **kw),
        "existence": torch.zeros((), dtype=torch.float32, **kw),
        "valid": torch.zeros((), dtype=torch.bool, **kw),
        ("label", "body_id"): torch.full((), -1, dtype=torch.int64, **kw),
        ("label", "body_coords"): torch.zeros(3, dtype=torch.float32, **kw),
    }
    if spec is not None and not spec.label:
        out.pop(("label", "body_id"))
        out.pop(("label", "body_coords"))
    if spec is not None and spec.ghosts:
        out.update({
            ("ghost", "mean"): torch.zeros(3, dtype=torch.float32, **kw),
            ("ghost", "color"): torch.zeros(3, dtype=torch.float32, **kw),
            **{("ghost", k): torch.zeros((), dtype=torch.int64, **kw) for k in ("count", "t_created", "t_retired")},
            ("ghost", "object_id"): torch.full((), -1, dtype=torch.int64, **kw),
            ("ghost", "valid"): torch.zeros((), dtype=torch.bool, **kw),
        })
    return out


def _nest(leaves: Dict, make):
    """Top-level leaves of ``leaves`` {key: value} and its nested ones grouped {"label": {...}, ...},
    each group made into a sub-container by ``make(dict)``."""
    top: Dict = {}
    groups: Dict = {}
    for key, value in leaves.items():
        if isinstance(key, tuple):
            groups.setdefault(key[0], {})[key[1]] = value
        else:
            top[key] = value
    top.update({name: make(group) for name, group in groups.items()})
    return top


def empty_memory(spec: MemorySpec, batch_size: BatchSize, device=None) -> TensorDict:
    """An all-free memory.

    Args:
        spec: the :class:`MemorySpec`.
        batch_size: leading batch shape ``*B`` (int or sequence; ``()`` for unbatched).
        device: torch device of every tensor.

    Returns:
        TensorDict with ``batch_size=*B`` and the keys of the module docstring, every slot free
        (``valid`` False, ``existence`` 0, ``object_id`` -1, ``quat`` identity (1,0,0,0), the rest 0,
        ``label/body_id`` -1), and an empty ghost bank when ``spec.ghosts``.
    """
    b = _batch_tuple(batch_size)
    fill = empty_slot_values(spec, device=device)
    shapes = spec.trailing_shapes()
    data = {key: v.expand(b + shapes[key][0]).clone() for key, v in fill.items()}
    return TensorDict(_nest(data, lambda group: TensorDict(group, batch_size=b, device=device)), batch_size=b, device=device)


def memory_specs(spec: MemorySpec, batch_size: BatchSize, device=None) -> Composite:
    """TorchRL specs of the memory entries (exact shapes and dtypes), for a ``TensorDictPrimer``.

    The Composite has ``shape=*B`` and the memory keys at its top level (no ``"memory"`` prefix);
    nest it as ``Composite(memory=memory_specs(...), shape=*B)`` in an env.  Float entries are
    ``Unbounded`` float32 except ``existence`` (``Bounded`` in [0, 1]); integer entries are
    ``Unbounded`` int64 (they hold -1 in free slots, so a ``Categorical`` would not contain them);
    ``valid`` is ``Categorical(n=2, dtype=bool)``.

    Note: ``spec.zero()`` is *not* the empty memory (quat and object_id differ); a primer should
    fill with :func:`empty_slot_values` / :func:`empty_memory`.
    """
    b = _batch_tuple(batch_size)
    leaves: Dict = {}
    for key, (shape, dtype) in spec.trailing_shapes().items():
        full = b + shape
        if dtype == torch.bool:
            leaves[key] = Categorical(2, shape=full, dtype=torch.bool, device=device)
        elif key == "existence":
            leaves[key] = Bounded(0.0, 1.0, shape=full, dtype=dtype, device=device)
        else:
            leaves[key] = Unbounded(shape=full, dtype=dtype, device=device)
    return Composite(_nest(leaves, lambda group: Composite(group, shape=b, device=device)), shape=b, device=device)


def _fmt(key) -> str:
    if isinstance(key, tuple):
        return "/".join(key)
    return str(key)


def check_memory(td: TensorDictBase, spec: MemorySpec, *, strict: bool = True) -> None:
    """Validate a memory TensorDict against ``spec``; raise :class:`MemoryCheckError` on a problem.

    Checks, for every key of the spec: presence, shape ``[*B, N, ...]`` with ``*B = td.batch_size``,
    dtype; then that no float entry holds NaN/inf in a valid slot, that ``existence`` lies in
    [0, 1], and that valid slots have ``object_id >= 0``.  With ``strict`` (default) keys that the
    spec does not name are errors too.  Every message names the key, the expected and the actual
    value.
    """
    if not isinstance(td, TensorDictBase):
        raise MemoryCheckError(f"memory must be a TensorDict, got {type(td).__name__}")
    b = tuple(td.batch_size)
    expected = spec.trailing_shapes()
    present = set(td.keys(include_nested=True, leaves_only=True))
    for key, (shape, dtype) in expected.items():
        if key not in present:
            raise MemoryCheckError(
                f"memory key '{_fmt(key)}' is missing (expected shape {list(b + shape)}, dtype {dtype})"
            )
        x = td.get(key)
        if tuple(x.shape) != b + shape:
            raise MemoryCheckError(
                f"memory key '{_fmt(key)}': expected shape {list(b + shape)}, got {list(x.shape)}"
            )
        if x.dtype != dtype:
            raise MemoryCheckError(f"memory key '{_fmt(key)}': expected dtype {dtype}, got {x.dtype}")
    if strict:
        extra = sorted(_fmt(k) for k in present if k not in expected)
        if extra:
            raise MemoryCheckError(
                f"memory has unexpected key(s) {extra}; expected exactly {[_fmt(k) for k in expected]}"
            )
    for key, (shape, dtype) in expected.items():
        if not dtype.is_floating_point:
            continue
        valid = td.get(("ghost", "valid") if isinstance(key, tuple) and key[0] == "ghost" else "valid")
        x = td.get(key)
        bad = ~torch.isfinite(x)
        if x.dim() > valid.dim():
            bad = bad.flatten(valid.dim()).any(-1)
        bad = bad & valid
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0])
            raise MemoryCheckError(
                f"memory key '{_fmt(key)}': NaN/inf in a valid slot at index {list(idx)} "
                f"(expected finite values where valid)"
            )
    e = td.get("existence")
    if bool(((e < 0) | (e > 1)).any()):
        raise MemoryCheckError(
            f"memory key 'existence': expected values in [0, 1], got range "
            f"[{float(e.min()):.4g}, {float(e.max()):.4g}]"
        )
    oid = td.get("object_id")
    if bool((td.get("valid") & (oid < 0)).any()):
        raise MemoryCheckError("memory key 'object_id': expected >= 0 in valid slots, got a negative id")

"""The ghost bank: what the memory's write removed, kept one entry per memory object.

Why (``docs/RESULTS.md``, the ``GM-PutBack-v1`` section): a put-back's goal is the cube's original
place, which nothing in the scene marks once the cube has moved. The memory marked it: the
geometric write (``MemoryConfig.write_rule="geometric"``) retires the cube's first copy when the
cameras see the table through it. Replayed through expert demonstrations (``recipes/ghost_probe.py``),
the retired copy of the named colour that no live Gaussian of that colour lies near put the cube
within 2.5 cm (xy) in 12 of 12 put-backs, with nothing trained. This is the same record an
occupancy mapper keeps of free space it carved (a cell's history), turned into candidates a
pointer can choose: the places an object of some colour has left.

The bank lives in the memory TensorDict under ``"ghost"`` (``gm_rl.memory.state``, ``GHOST_KEYS``):
G entries of ``mean`` [*B,G,3] metres world, ``color`` [*B,G,3], ``count``, ``t_created``,
``t_retired``, ``object_id`` [*B,G] int64 and ``valid`` [*B,G] bool. Only coloured Gaussians enter
it (chroma >= ``min_chroma``): the robot and the grey parts of the scene retire all the time and
name nothing a sub-task asks for. When more retired objects exist than G, the bank keeps the
earliest-created: a put-back needs the copy first seen, and later copies (the cube in transit)
retire after it.

Plain tensor functions, as :mod:`gm_rl.memory.ops`; ``GaussianMemory`` calls :func:`keep_ghosts`
after each write when ``MemoryConfig.ghost_capacity`` > 0.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .ops import _dense_rank, _per_batch, novel_live, retired_slots

_ORDER_STRIDE = 1 << 32  # t_created * stride + object_id orders the bank by (creation step, id)


def chroma(colour: torch.Tensor) -> torch.Tensor:
    """max - min of rgb: [..., 3] in [0, 1] -> [...] (0 for greys, about 0.8 for a palette cube)."""
    return colour.amax(-1) - colour.amin(-1)


def _per_object(values: torch.Tensor, idx: torch.Tensor, use: torch.Tensor, r: int) -> torch.Tensor:
    """Sum of ``values`` [*B,N,k] over the slots of each object bucket ``idx`` [*B,N] in [0, r] -> [*B,r,k]."""
    out = values.new_zeros(tuple(idx.shape[:-1]) + (r + 1, values.shape[-1]))
    src = torch.where(use.unsqueeze(-1), values, torch.zeros((), dtype=values.dtype, device=values.device))
    return out.scatter_add(-2, idx.unsqueeze(-1).expand(src.shape), src)[..., :r, :]


def retired_objects(before: TensorDictBase, after: TensorDictBase, max_objects: int, min_chroma: float = 0.1):
    """The coloured Gaussians ``after`` no longer holds, grouped by memory object.

    before, after: memory TensorDicts [*B] (one write apart). Returns a dict of [*B, R]
    (R = ``max_objects``; objects beyond it, the latest ids, are left out): ``sum_mean`` and
    ``sum_color`` [*B,R,3] (sums over the object's retired Gaussians), ``count``, ``t_created``
    (the earliest of them) and ``object_id`` int64 [*B,R], ``valid`` bool [*B,R]."""
    r = int(max_objects)
    retired = retired_slots(before, after) & (chroma(before.get("color").detach()) >= min_chroma)
    oid = before.get("object_id")
    rank, _ = _dense_rank(oid, retired)  # ascending id: the earliest objects first
    use = retired & (rank < r)
    idx = torch.where(use, rank, torch.full_like(rank, r))  # bucket r: left out
    shape = tuple(oid.shape[:-1]) + (r + 1,)
    count = torch.zeros(shape, dtype=torch.long, device=oid.device).scatter_add(-1, idx, use.long())[..., :r]
    big = torch.iinfo(torch.int64).max
    t_created = torch.full(shape, big, dtype=torch.long, device=oid.device).scatter_reduce(
        -1, idx, torch.where(use, before.get("t_created"), torch.full_like(oid, big)), reduce="amin")[..., :r]
    object_id = torch.full(shape, -1, dtype=torch.long, device=oid.device).scatter_reduce(
        -1, idx, torch.where(use, oid, torch.full_like(oid, -1)), reduce="amax")[..., :r]
    return dict(
        sum_mean=_per_object(before.get("mean").detach(), idx, use, r),
        sum_color=_per_object(before.get("color").detach(), idx, use, r),
        count=count, t_created=t_created, object_id=object_id, valid=count > 0,
    )


def keep_ghosts(before: TensorDictBase, after: TensorDictBase, t, min_chroma: float = 0.1) -> TensorDictBase:
    """``after`` with its ghost bank updated by what the write from ``before`` retired.

    before, after: memory TensorDicts [*B] with a ghost bank (``MemorySpec.ghosts`` = G > 0), one write
    apart; t: the write's env step, int or int64 [*B] (or [*B,1]). A retired object already in the
    bank (same ``object_id``: the geometric write fades an object's slots over a few steps) adds its
    Gaussians to its entry (running means; ``t_retired`` = t); a new one takes a free entry, and when
    the bank is full the G earliest-created objects are kept (ties: the lower id). Everything in the
    bank is detached. Returns a new TensorDict; the inputs are not written."""
    bank = before.get("ghost")
    g = bank.get("valid").shape[-1]
    new = retired_objects(before, after, g, min_chroma)
    valid, oid, count = bank.get("valid"), bank.get("object_id"), bank.get("count")
    t_b = _per_batch(t, tuple(oid.shape[:-1]), torch.long, oid.device).unsqueeze(-1)

    # objects already in the bank: same id (ids are unique among the bank's entries)
    same = (new["object_id"].unsqueeze(-1) == oid.unsqueeze(-2)) & new["valid"].unsqueeze(-1) & valid.unsqueeze(-2)
    w = same.to(new["sum_mean"].dtype).transpose(-1, -2)  # [*B,G,R]
    add = (w @ new["count"].unsqueeze(-1).to(w.dtype)).squeeze(-1).long()
    total = count + add
    denom = total.clamp(min=1).unsqueeze(-1).to(w.dtype)
    mean = (bank.get("mean") * count.unsqueeze(-1) + w @ new["sum_mean"]) / denom
    color = (bank.get("color") * count.unsqueeze(-1) + w @ new["sum_color"]) / denom
    seen = add > 0
    t_retired = torch.where(seen, t_b.expand_as(oid), bank.get("t_retired"))
    latest = torch.full((), torch.iinfo(torch.int64).max, dtype=torch.long, device=oid.device)
    earliest = torch.where(same, new["t_created"].unsqueeze(-1), latest).amin(-2)  # [*B,G]
    t_created = torch.where(seen, torch.minimum(bank.get("t_created"), earliest), bank.get("t_created"))

    # new objects join; the G earliest-created of the bank and them are kept
    fresh = new["valid"] & ~same.any(-1)
    n_new = new["count"].clamp(min=1).unsqueeze(-1).to(w.dtype)
    cand = dict(
        mean=torch.cat([mean, new["sum_mean"] / n_new], -2),
        color=torch.cat([color, new["sum_color"] / n_new], -2),
        count=torch.cat([total, new["count"]], -1),
        t_created=torch.cat([t_created, new["t_created"]], -1),
        t_retired=torch.cat([t_retired, t_b.expand_as(new["count"])], -1),
        object_id=torch.cat([oid, new["object_id"]], -1),
        valid=torch.cat([valid, fresh], -1),
    )
    key = torch.where(cand["valid"], cand["t_created"] * _ORDER_STRIDE + cand["object_id"], latest)
    keep = torch.argsort(key, dim=-1, stable=True)[..., :g]
    out = after.copy()
    kept = bank.empty()
    for name, value in cand.items():
        index = keep.unsqueeze(-1).expand(tuple(keep.shape) + tuple(value.shape[keep.dim():])) if value.dim() > keep.dim() else keep
        kept.set(name, value.gather(keep.dim() - 1, index))
    free = ~kept.get("valid")
    for name, fill in (("mean", 0.0), ("color", 0.0), ("count", 0), ("t_created", 0), ("t_retired", 0), ("object_id", -1)):
        value = kept.get(name)
        mask = free.unsqueeze(-1) if value.dim() > free.dim() else free
        kept.set(name, torch.where(mask, torch.full((), fill, dtype=value.dtype, device=value.device), value))
    out.set("ghost", kept)
    return out


def vanished_ghosts(memory: TensorDictBase, radius: float = 0.03, colour_tol: float = 0.2,
                    since_retired: bool = False) -> torch.Tensor:
    """bool [*B,G]: the bank's entries with no live memory Gaussian within ``radius`` metres whose rgb is
    within ``colour_tol`` of theirs: places their colour has left (``ops.novel_live``'s test, asked of
    the ghosts). A cube's marker keeps its colour where it is, so its retired pieces do not count.

    ``since_retired=False``: a cube put back covers its ghost again. ``since_retired=True``: only memory
    Gaussians created no later than the entry's ``t_retired`` cover it, so a ghost stays a place to go
    back to while its cube returns (the returning cube's new Gaussians would otherwise cover it before
    the release, and a goal pointer would lose its target mid-placement); the marker's own Gaussians
    are older than its retired pieces, so they still cover those."""
    bank = memory.get("ghost")
    if not since_retired:
        return novel_live(bank.get("mean"), bank.get("color"), bank.get("valid"), memory, radius, colour_tol)
    mem_mean, mem_color = memory.get("mean"), memory.get("color")
    near = torch.cdist(bank.get("mean").to(mem_mean.dtype), mem_mean) < radius  # [*B,G,N]
    alike = torch.cdist(bank.get("color").to(mem_color.dtype), mem_color) < colour_tol
    older = memory.get("t_created").unsqueeze(-2) <= bank.get("t_retired").unsqueeze(-1)
    covered = (near & alike & older & memory.get("valid").bool().unsqueeze(-2)).any(-1)
    return bank.get("valid").bool() & ~covered

"""Plain tensor operations on the Gaussian scene memory (pure functions, no nn.Module).

Conventions (see :mod:`gm_rl.memory.state` for the keys):

* ``*B`` is any leading batch shape (the memory TensorDict's ``batch_size``), N the number of
  slots, M the number of new (observed) Gaussians, N_o the number of observation tokens.
* Every function returns new tensors / a new TensorDict and never writes into its inputs, so it
  is safe on tensors that require grad and inside autograd graphs; the differentiable paths are
  the ones the paper trains (eta, the match matrix, existence, the inserted attributes).
* Slot selection (which slot to free, which to overwrite) is discrete and uses detached values.

Paper equations referenced (section "Unified Memory Attention (UMA)", stage 4):

* evidence      w_k = sum_j A^match_jk
* (soft_agg)    mu~_k^obs = sum_j A^match_jk mu_j^obs / (sum_j A^match_jk + eps),  eps = 1e-6
* (update)      mu_k^new = (1 - eta_k) mu_k^mem + eta_k mu~_k^obs
* existence     e_k^new = sigma(logit(e_k) + gamma * log(w_k + eps)), pruned when e_k < theta_e = 0.1
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import torch
from tensordict import TensorDictBase

from .state import ATTRIBUTE_KEYS, empty_slot_values

__all__ = [
    "quat_to_rotmat",
    "covariance",
    "cov_vec6",
    "num_live",
    "reset_slots",
    "insert",
    "update_positions",
    "update_existence",
    "prune",
    "retired_slots",
    "cap",
    "object_groups",
    "gather_objects",
    "object_centroid_of_slots",
    "match_evidence",
    "soft_aggregate",
    "soft_displacement",
]

_SENTINEL = torch.iinfo(torch.int64).max
Scalarish = Union[int, float, torch.Tensor]


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _bcast_slot(mask: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Append singleton dims to a slot mask [*B, N] so it broadcasts against x [*B, N, ...]."""
    return mask.reshape(tuple(mask.shape) + (1,) * (x.dim() - mask.dim()))


def _per_batch(value: Scalarish, batch_shape, dtype, device) -> torch.Tensor:
    """A scalar / [*B] / [*B, 1] value as a tensor of shape [*B]."""
    v = torch.as_tensor(value, device=device)
    if v.dim() == len(batch_shape) + 1 and v.shape[-1] == 1:
        v = v.squeeze(-1)
    return v.to(dtype).expand(tuple(batch_shape))


def _gather_slots(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """src [*B, M, ...], index [*B, N] (values in [0, M)) -> [*B, N, ...] (differentiable)."""
    d = index.dim() - 1
    idx = index.reshape(tuple(index.shape) + (1,) * (src.dim() - index.dim()))
    idx = idx.expand(tuple(index.shape) + tuple(src.shape[d + 1 :]))
    return torch.gather(src, d, idx)


def _dense_rank(values: torch.Tensor, use: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Dense rank (0, 1, ...) of the distinct values of ``values[use]`` along the last dim.

    Ranks follow ascending value. Entries with ``use`` False get -1. Returns (rank, num_distinct).
    """
    v = torch.where(use, values, torch.full_like(values, _SENTINEL))
    s, perm = torch.sort(v, dim=-1, stable=True)
    first = torch.ones_like(s[..., :1], dtype=torch.bool)
    new_group = torch.cat([first, s[..., 1:] != s[..., :-1]], dim=-1) & (s != _SENTINEL)
    rank_sorted = torch.cumsum(new_group.long(), dim=-1) - 1
    rank_sorted = torch.where(s != _SENTINEL, rank_sorted, torch.full_like(rank_sorted, -1))
    rank = torch.empty_like(rank_sorted).scatter(-1, perm, rank_sorted)
    return rank, new_group.sum(-1)


def _finite_rows(new: TensorDictBase, batch_shape, m: int, device) -> torch.Tensor:
    """bool [*B, M]: the new Gaussians whose attributes (and existence, if given) are all finite."""
    ok = torch.ones(tuple(batch_shape) + (m,), dtype=torch.bool, device=device)
    for key in ATTRIBUTE_KEYS + ("existence",):
        if key in new.keys():
            x = new.get(key)
            if x.is_floating_point():
                f = torch.isfinite(x.detach())
                ok = ok & (f.flatten(len(batch_shape) + 1).all(-1) if f.dim() > len(batch_shape) + 1 else f)
    return ok


def _finite_slots(memory: TensorDictBase) -> torch.Tensor:
    """bool [*B, N]: slots whose Gaussian attributes and existence are all finite."""
    d = memory.get("valid").dim()
    ok = torch.isfinite(memory.get("existence").detach())
    for key in ATTRIBUTE_KEYS:
        f = torch.isfinite(memory.get(key).detach())
        ok = ok & (f.flatten(d).all(-1) if f.dim() > d else f)
    return ok


def num_live(memory: TensorDictBase) -> torch.Tensor:
    """Number of valid slots. memory [*B] -> int64 [*B]."""
    return memory.get("valid").sum(-1)


def reset_slots(memory: TensorDictBase, free: torch.Tensor) -> TensorDictBase:
    """Return a copy of ``memory`` where the slots in ``free`` [*B, N] bool hold the empty values
    (valid False, existence 0, object_id -1, quat identity, label/body_id -1, rest 0). The ghost
    bank (``ghost/...``, one entry per retired object, not per slot) is left as it is."""
    fill = empty_slot_values(feature_dim=memory.get("feature").shape[-1], device=free.device)

    def _reset(key, x):
        k = key if len(key) > 1 else key[0]
        if key[0] == "ghost":
            return x
        if k not in fill:
            return torch.where(_bcast_slot(free, x), torch.zeros((), dtype=x.dtype, device=x.device), x)
        return torch.where(_bcast_slot(free, x), fill[k].to(x.dtype), x)

    return memory.named_apply(lambda k, x: _reset(k if isinstance(k, tuple) else (k,), x), nested_keys=True)


# --------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------


def quat_to_rotmat(quat: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from quaternions.

    Args:
        quat: [..., 4] wxyz, any norm (normalised here; a zero quaternion gives NaN).
    Returns:
        R: [..., 3, 3], with v_world = R @ v_local.
    """
    q = quat / quat.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(tuple(q.shape[:-1]) + (3, 3))


def covariance(log_scale: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """Full covariance Sigma = R S S^T R^T with S = diag(exp(log_scale)).

    Args:
        log_scale: [..., 3] log std-devs (metres).
        quat: [..., 4] wxyz.
    Returns:
        Sigma: [..., 3, 3] (m^2), symmetric positive definite.
    """
    m = quat_to_rotmat(quat) * torch.exp(log_scale).unsqueeze(-2)  # R S (scales the columns)
    return m @ m.transpose(-1, -2)


def cov_vec6(log_scale: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """The 6 unique entries of Sigma = R S S^T R^T (the paper's vec(Sigma_i) in eq. temporal_enc).

    Args:
        log_scale: [..., 3] log std-devs (metres).
        quat: [..., 4] wxyz.
    Returns:
        [..., 6] = (xx, xy, xz, yy, yz, zz) in m^2.
    """
    s = covariance(log_scale, quat)
    return torch.stack(
        [s[..., 0, 0], s[..., 0, 1], s[..., 0, 2], s[..., 1, 1], s[..., 1, 2], s[..., 2, 2]], dim=-1
    )


# --------------------------------------------------------------------------------------------
# insertion
# --------------------------------------------------------------------------------------------


def insert(
    memory: TensorDictBase,
    new: TensorDictBase,
    t: Scalarish,
    subtask: Scalarish,
    *,
    matched_object_id: Optional[torch.Tensor] = None,
    max_live: Optional[int] = None,
    priority: Optional[torch.Tensor] = None,
    init_existence: float = 0.5,
    return_index: bool = False,
):
    """Write new Gaussians into the memory (paper stage 4 (v), DESIGN section 5 "Insertion").

    Slots are taken in this order: free slots first (lowest index first), then, once the memory
    holds ``max_live`` live entries, the valid entries of lowest existence (ties: lowest index).
    At most ``min(#masked, max(max_live, live))`` Gaussians are written, so the live count never
    exceeds ``max_live`` (default: the capacity N).  When more Gaussians are masked than can be
    written, those of highest ``priority`` (default: lowest index) win.  Inserted slots get
    ``t_created = t_modified = t``, ``subtask``, ``valid = True`` and existence from
    ``new["existence"]`` if present, else ``init_existence``.

    Bad input: a masked Gaussian with any NaN/inf attribute (or existence) is skipped, as if its
    mask were False, so nothing non-finite ever enters the memory.  Valid slots whose existence
    is NaN (a corrupted memory) are the first to be overwritten once the memory is full.

    Object ids: ``new["object_id"]`` [*B, M] are labels local to this call (e.g. the observation
    token index); equal labels form one object.  Each distinct label of an inserted, unmatched
    Gaussian gets a fresh memory id ``base + rank`` with ``base = max(valid memory object_id) + 1``
    (0 for an empty memory) and ``rank`` the label's dense rank in ascending order, per batch
    element.  Where ``matched_object_id`` [*B, M] is >= 0 that existing memory id is used instead.

    Args:
        memory: memory TensorDict, batch ``*B``, N slots.
        new: TensorDict with batch ``*B`` holding ``mean [*B,M,3]``, ``log_scale [*B,M,3]``,
            ``quat [*B,M,4]``, ``opacity [*B,M,1]``, ``color [*B,M,3]``, ``feature [*B,M,F]``,
            ``object_id [*B,M]`` int64 and ``mask [*B,M]`` bool (which to insert); optionally
            ``existence [*B,M]`` and ``label/body_id [*B,M]``, ``label/body_coords [*B,M,3]``
            (inserted slots get body_id -1 / coords 0 when the memory has labels and ``new`` not).
        t: current env step, int or int64 [*B] (or [*B, 1]).
        subtask: current sub-task index, int or int64 [*B] (or [*B, 1]).
        matched_object_id: optional int64 [*B, M], memory object id to reuse, -1 = fresh.
        max_live: optional live-slot budget <= N; the memory is first :func:`cap` ped to it.
        priority: optional float [*B, M], insertion order among masked Gaussians (higher first).
        init_existence: existence of inserted Gaussians when ``new`` has none.
        return_index: also return ``source [*B, N]`` int64, the index into M written to each slot
            (-1 where the slot was not written).

    Returns:
        ``(memory, num_inserted [*B] int64)`` or, with ``return_index``,
        ``(memory, num_inserted, source)``.  Gradients flow from the inserted attributes
        (and ``new["existence"]``) into the returned memory.
    """
    valid0 = memory.get("valid")
    batch_shape = tuple(memory.batch_size)
    n = valid0.shape[-1]
    device = valid0.device
    mask = new.get("mask").to(torch.bool)
    m = mask.shape[-1]
    if tuple(mask.shape[:-1]) != batch_shape:
        raise ValueError(f"new['mask'] has shape {list(mask.shape)}, expected {list(batch_shape) + ['M']}")

    mask = mask & _finite_rows(new, batch_shape, m, device)

    limit = n if max_live is None else max(0, min(int(max_live), n))
    if max_live is not None:
        memory, _ = cap(memory, limit)
    if m == 0:
        zero = torch.zeros(batch_shape, dtype=torch.long, device=device)
        if return_index:
            return memory, zero, torch.full(batch_shape + (n,), -1, dtype=torch.long, device=device)
        return memory, zero
    valid = memory.get("valid")
    existence = memory.get("existence")
    live = valid.sum(-1)

    # --- slot order: eligible free slots (index order), then valid by ascending existence ---
    free = ~valid
    free_rank = torch.cumsum(free.long(), dim=-1) - 1
    free_budget = (limit - live).clamp(min=0)
    eligible_free = free & (free_rank < free_budget.unsqueeze(-1))
    # NaN existence (corrupted slot) sorts between free slots (-1) and the lowest real existence
    e_key = torch.nan_to_num(existence.detach().float(), nan=-0.5)
    key = torch.where(valid, e_key, torch.full_like(e_key, float("inf")))
    key = torch.where(eligible_free, torch.full_like(key, -1.0), key)
    slot_order = torch.argsort(key, dim=-1, stable=True)  # [*B, N]
    available = eligible_free.sum(-1) + live  # = max(limit, live)

    # --- candidate order: masked first, by descending priority (stable) ---
    if priority is None:
        ckey = torch.where(mask, torch.zeros(mask.shape, device=device), torch.full(mask.shape, float("inf"), device=device))
    else:
        p = priority.detach().float()
        ckey = torch.where(mask, -p, torch.full_like(p, float("inf")))
    cand_order = torch.argsort(ckey, dim=-1, stable=True)  # [*B, M]
    k = torch.minimum(mask.sum(-1), available)  # [*B]

    r = min(m, n)
    take = torch.arange(r, device=device) < k.unsqueeze(-1)  # [*B, r]
    slots = slot_order[..., :r]
    srcs = cand_order[..., :r]
    source = torch.full(batch_shape + (n,), -1, dtype=torch.long, device=device)
    source = source.scatter(-1, slots, torch.where(take, srcs, torch.full_like(srcs, -1)))
    written = source >= 0
    src_idx = source.clamp(min=0)

    # which new Gaussians were inserted
    inserted_new = torch.zeros(batch_shape + (m,), dtype=torch.bool, device=device)
    inserted_new = inserted_new.scatter(-1, srcs, take)

    # --- object ids ---
    new_oid = new.get("object_id").to(torch.long)
    if matched_object_id is not None:
        matched = matched_object_id.to(torch.long)
        fresh_needed = inserted_new & (matched < 0)
    else:
        matched = torch.full_like(new_oid, -1)
        fresh_needed = inserted_new
    old_oid = memory.get("object_id")
    base = torch.where(valid, old_oid, torch.full_like(old_oid, -1)).amax(dim=-1) + 1
    rank, _ = _dense_rank(new_oid, fresh_needed)
    mem_oid_new = torch.where(fresh_needed, base.unsqueeze(-1) + rank, matched)

    # --- assemble ---
    out = memory.copy()

    def _write(key, src):
        old = out.get(key)
        g = _gather_slots(src.to(old.dtype), src_idx)
        out.set(key, torch.where(_bcast_slot(written, old), g, old))

    for key in ATTRIBUTE_KEYS:
        if key not in new.keys():
            raise KeyError(f"insert: new Gaussians lack key '{key}'")
        _write(key, new.get(key))
    if "existence" in new.keys():
        _write("existence", new.get("existence"))
    else:
        _write("existence", torch.full(batch_shape + (m,), float(init_existence), device=device))
    _write("object_id", mem_oid_new)
    t_b = _per_batch(t, batch_shape, torch.long, device).unsqueeze(-1)
    s_b = _per_batch(subtask, batch_shape, torch.long, device).unsqueeze(-1)
    out.set("t_created", torch.where(written, t_b, out.get("t_created")))
    out.set("t_modified", torch.where(written, t_b, out.get("t_modified")))
    out.set("subtask", torch.where(written, s_b, out.get("subtask")))
    out.set("valid", valid | written)
    if ("label", "body_id") in memory.keys(include_nested=True):
        if ("label", "body_id") in new.keys(include_nested=True):
            _write(("label", "body_id"), new.get(("label", "body_id")))
        else:
            _write(("label", "body_id"), torch.full(batch_shape + (m,), -1, dtype=torch.long, device=device))
        if ("label", "body_coords") in new.keys(include_nested=True):
            _write(("label", "body_coords"), new.get(("label", "body_coords")))
        else:
            _write(("label", "body_coords"), torch.zeros(batch_shape + (m, 3), device=device))
    num = written.sum(-1)
    if return_index:
        return out, num, source
    return out, num


# --------------------------------------------------------------------------------------------
# position and existence updates
# --------------------------------------------------------------------------------------------


def novel_live(live_mean: torch.Tensor, live_color: torch.Tensor, live_ok: torch.Tensor, memory: TensorDictBase,
               radius: float, colour_tol: float) -> torch.Tensor:
    """Which live Gaussians the memory lacks: no valid memory Gaussian within ``radius`` metres whose
    rgb is within ``colour_tol`` (the geometric write rule's insertion; a mapping system's novelty test).

    live_mean [B,M,3] metres world; live_color [B,M,3] in [0,1]; live_ok [B,M] bool (candidates) ->
    [B,M] bool. Colour keeps a cube set down on the table new where it lies on the table's copy."""
    mem_mean, mem_color, valid = memory.get("mean"), memory.get("color"), memory.get("valid")
    near = torch.cdist(live_mean.to(mem_mean.dtype), mem_mean) < radius  # [B,M,N]
    alike = torch.cdist(live_color.to(mem_color.dtype), mem_color) < colour_tol
    covered = (near & alike & valid.unsqueeze(1)).any(-1)
    return live_ok & ~covered


def token_share(group: torch.Tensor, flag: torch.Tensor, n_tokens: int):
    """Per observation token, how many of its live Gaussians there are and how many are flagged.

    group [B,M] each live Gaussian's token (-1: none); flag [B,M] bool -> (flagged [B,N_o], size [B,N_o])
    float counts; a Gaussian with ``group`` -1 counts for neither."""
    ok = group >= 0
    tokens = group.clamp(min=0)
    flagged = torch.zeros(group.shape[0], n_tokens, device=group.device).scatter_add_(1, tokens, (flag & ok).float())
    size = torch.zeros_like(flagged).scatter_add_(1, tokens, ok.float())
    return flagged, size


def token_coverage(live: TensorDictBase, memory: TensorDictBase, n_tokens: int, radius: float, colour_tol: float):
    """c [B,N_o] in [0,1]: the share of each observation token's live Gaussians that ``memory`` holds,
    i.e. that :func:`novel_live` does not call new (0 for a token without live Gaussians).
    live: [B] TensorDict of [B,M] (``mean``, ``color``, ``valid``, ``group``); memory: [B] of [B,N]."""
    group = torch.where(live.get("valid"), live.get("group"), -1)
    novel = novel_live(live.get("mean"), live.get("color"), group >= 0, memory, radius, colour_tol)
    new, size = token_share(group, novel, n_tokens)
    return (size - new) / size.clamp(min=1)


def match_evidence(a_match: torch.Tensor) -> torch.Tensor:
    """Evidence w_k = sum_j A^match_jk (paper stage 4 (i)).

    Args:
        a_match: [*B, N_o, N] soft correspondence (observation rows of the last cross-attention).
    Returns:
        w: [*B, N].
    """
    return a_match.sum(-2)


def soft_aggregate(a_match: torch.Tensor, values: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Eq. (soft_agg): v~_k = sum_j A_jk v_j / (sum_j A_jk + eps); also the paper's h~_k^obs.

    Args:
        a_match: [*B, N_o, N].
        values: [*B, N_o, D] (e.g. observed object positions mu_j^obs in metres, or q_j^obs,(L)).
        eps: the paper's epsilon (1e-6).
    Returns:
        [*B, N, D].
    """
    w = match_evidence(a_match)
    return (a_match.transpose(-1, -2) @ values) / (w.unsqueeze(-1) + eps)


def soft_displacement(
    a_match: torch.Tensor,
    mu_obs: torch.Tensor,
    anchor: torch.Tensor,
    eps: float = 1e-6,
    literal: bool = False,
) -> torch.Tensor:
    """Displacement d_k fed to :func:`update_positions` (mean += eta * d).

    * ``literal=False`` (DESIGN section 5, centroid form):
      d_k = sum_j A_jk (mu_j^obs - anchor_k) / (w_k + eps) with anchor_k = centroid of k's memory
      object (:func:`object_centroid_of_slots`), so each object moves rigidly and d_k -> 0 as
      w_k -> 0.  With anchor = the memory means this is the literal target up to a factor
      w_k / (w_k + eps) on the anchor.
    * ``literal=True``: d_k = mu~_k^obs - anchor_k, i.e. with anchor = mu_k^mem exactly eq. (update):
      mu_k + eta_k d_k = (1 - eta_k) mu_k^mem + eta_k mu~_k^obs.

    Args:
        a_match: [*B, N_o, N]; mu_obs: [*B, N_o, 3] metres; anchor: [*B, N, 3] metres.
    Returns:
        [*B, N, 3] metres.
    """
    agg = soft_aggregate(a_match, mu_obs, eps)
    if literal:
        return agg - anchor
    w = match_evidence(a_match).unsqueeze(-1)
    return agg - anchor * (w / (w + eps))


def surface_displacement(
    a_match: torch.Tensor,
    live_mean: torch.Tensor,
    live_token: torch.Tensor,
    memory_mean: torch.Tensor,
    memory_group: torch.Tensor,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Displacement d_k from the observed surface instead of the observed centroid (beyond the paper).

    The centroid form (:func:`soft_displacement`) moves a memory object by the change of its matched
    token's centroid, which also changes when an occluder hides part of a body that did not move (the
    table under the arm). Here each live Gaussian g of token j is paired with the nearest memory
    Gaussian of object o, and delta_jo is the mean offset g - nn_o(g) over token j's Gaussians: a
    static body seen partly gives ~0 (what is seen sits where the memory has it), a body that moved
    by less than its Gaussians' spacing gives the motion (one nearest-neighbour step of ICP, Besl &
    McKay 1992, translation only). d_k = sum_j A_jk delta_{j,o(k)} / (w_k + eps), as in the centroid form.

    Args:
        a_match: [B, N_o, N]; live_mean: [B, M, 3] metres world; live_token: [B, M] int64 token of
        each live Gaussian (-1: none); memory_mean: [B, N, 3] metres; memory_group: [B, N] dense
        object index of each slot (:func:`object_groups`, -1 free).
    Returns:
        [B, N, 3] metres (0 on free slots and where no token matches).
    """
    b, n_o, n = a_match.shape
    n_obj = int(memory_group.max().clamp(min=0)) + 1
    used = memory_group >= 0
    dist = torch.cdist(live_mean.to(memory_mean.dtype), memory_mean.detach())  # [B,M,N]
    dist = dist.masked_fill(~used.unsqueeze(1), float("inf"))
    obj = memory_group.clamp(min=0).unsqueeze(1).expand_as(dist)
    nearest = torch.full(dist.shape[:2] + (n_obj,), float("inf"), dtype=dist.dtype, device=dist.device)
    nearest = nearest.scatter_reduce(2, obj, dist, reduce="amin")  # [B,M,O] distance to each object
    # [B,M,N]: g's nearest slot in that object (an exact tie of two slots, which two distinct
    # Gaussians of one object practically never give, would count both)
    hit = ((dist == nearest.gather(2, obj)) & used.unsqueeze(1)).to(dist.dtype)
    # mean over token j of (g - mu_nn): the memory means carry the gradient, the live ones are data
    token = torch.nn.functional.one_hot(live_token.clamp(min=0), n_o).to(dist.dtype) * (live_token >= 0).unsqueeze(-1)
    count = token.sum(1).clamp(min=1)  # [B,N_o]
    weighted = torch.cat([token, token.unsqueeze(-1).mul(live_mean.to(dist.dtype).unsqueeze(-2)).flatten(-2)], -1)
    pairs = weighted.transpose(1, 2) @ hit  # [B, N_o + 3 N_o, N]: one bmm, no [B,M,N_o,N] intermediate
    pull = pairs[:, :n_o]  # [B,N_o,N]: weight of slot k in token j's pairs
    live_part = pairs[:, n_o:].view(b, n_o, 3, n).transpose(2, 3)  # [B,N_o,N,3]: sum of their g
    per_slot = live_part - pull.unsqueeze(-1) * memory_mean.unsqueeze(1)  # [B,N_o,N,3]
    index = memory_group.clamp(min=0)[:, None, :, None].expand(b, n_o, n, 3)
    sums = torch.zeros(b, n_o, n_obj, 3, dtype=dist.dtype, device=dist.device).scatter_add(2, index, per_slot)
    per_k = (sums / count[..., None, None]).gather(2, index)  # delta_{j,o(k)}: [B,N_o,N,3]
    w = match_evidence(a_match)
    d = (a_match.unsqueeze(-1) * per_k).sum(1) / (w.unsqueeze(-1) + eps)
    return d * used.unsqueeze(-1)


def update_positions(
    memory: TensorDictBase,
    displacement: torch.Tensor,
    eta: torch.Tensor,
    t: Scalarish,
    *,
    touched: Optional[torch.Tensor] = None,
    threshold: float = 1e-4,
) -> TensorDictBase:
    """Gated position update, mean_k += eta_k * d_k on valid slots (eq. (update) in offset form).

    With d_k = mu~_k^obs - mu_k^mem this is eq. (update) literally; DESIGN section 5 uses the
    centroid-offset d_k of :func:`soft_displacement`.  ``t_modified`` becomes ``t`` on valid slots
    where ``|eta_k * d_k| > threshold`` (metres) or ``touched`` is True.  A slot whose step
    ``eta_k * d_k`` is NaN/inf does not move (bad input never enters the memory).

    Args:
        memory: memory TensorDict, batch ``*B``.
        displacement: [*B, N, 3] metres.
        eta: [*B, N] in (0, 1), the learned gate (gradients flow to it and to displacement).
        t: current step, int or int64 [*B] (or [*B, 1]).
        touched: optional bool [*B, N], slots to stamp as modified regardless of the motion.
        threshold: motion (metres) above which a slot counts as modified.
    Returns:
        A new memory TensorDict (free slots unchanged).
    """
    valid = memory.get("valid")
    mean = memory.get("mean")
    step = eta.unsqueeze(-1) * displacement
    keep = valid.unsqueeze(-1) & torch.isfinite(step.detach()).all(-1, keepdim=True)
    step = torch.where(keep, step, torch.zeros((), dtype=step.dtype, device=step.device))
    out = memory.copy()
    out.set("mean", mean + step)
    moved = valid & (step.detach().norm(dim=-1) > threshold)
    if touched is not None:
        moved = moved | (touched.to(torch.bool) & valid)
    t_b = _per_batch(t, tuple(memory.batch_size), torch.long, valid.device).unsqueeze(-1)
    out.set("t_modified", torch.where(moved, t_b, memory.get("t_modified")))
    return out


def update_existence(
    existence: torch.Tensor,
    w: torch.Tensor,
    gamma: Scalarish,
    eps: float = 1e-6,
    *,
    visibility_mask: Optional[torch.Tensor] = None,
    valid: Optional[torch.Tensor] = None,
    clamp: float = 1e-4,
) -> torch.Tensor:
    """Existence update of the paper (stage 4 (iv)), literally:

        e_k^new = sigma( logit(e_k) + gamma * log(w_k + eps) ),   logit(e) = log(e / (1 - e))

    e_k is clamped to [clamp, 1 - clamp] before the logit (so free slots with e = 0 stay finite)
    and the result is clamped to [clamp, 1 - clamp] (default (1e-4, 1 - 1e-4)).  For gamma > 0
    the result increases monotonically with w; w < 1 decays.

    Visibility-aware variant (DESIGN section 5, beyond the paper): where ``visibility_mask`` is
    given, only slots with mask True are updated (they may decay or grow); slots with mask False
    keep their existence exactly (an occluded / out-of-view Gaussian neither decays nor gains).
    ``valid`` likewise leaves free slots untouched.

    Bad input: where the update is NaN (NaN evidence or gamma, negative evidence) the slot keeps
    its existence; a NaN existence becomes 0, so :func:`prune` frees the slot.  Infinite
    evidence saturates at ``1 - clamp``.

    Args:
        existence: [*B, N] in [0, 1].
        w: [*B, N] evidence (:func:`match_evidence`), >= 0.
        gamma: learnable coefficient, float or tensor broadcastable to [*B, N] (gradients flow).
        eps: the paper's epsilon (1e-6).
        visibility_mask: optional bool [*B, N].
        valid: optional bool [*B, N].
        clamp: margin of the clamps.
    Returns:
        new existence [*B, N].
    """
    e = existence.clamp(clamp, 1.0 - clamp)
    logit = torch.log(e) - torch.log1p(-e)
    new = torch.sigmoid(logit + gamma * torch.log(w + eps)).clamp(clamp, 1.0 - clamp)
    old = torch.nan_to_num(existence.to(new.dtype), nan=0.0)
    new = torch.where(torch.isnan(new), old, new)
    update = None
    if visibility_mask is not None:
        update = visibility_mask.to(torch.bool)
    if valid is not None:
        update = valid.to(torch.bool) if update is None else update & valid.to(torch.bool)
    if update is not None:
        new = torch.where(update, new, old)
    return new


# --------------------------------------------------------------------------------------------
# pruning and capping
# --------------------------------------------------------------------------------------------


def prune(memory: TensorDictBase, threshold: float = 0.1) -> Tuple[TensorDictBase, torch.Tensor]:
    """Free every valid slot with existence < threshold (paper: theta_e = 0.1).

    valid_k <- valid_k & (e_k >= threshold); freed slots are reset to the empty values
    (:func:`reset_slots`).  A valid slot holding NaN/inf in its existence or a Gaussian attribute
    (a corrupted memory) is freed too and counted as pruned.

    Args:
        memory: memory TensorDict, batch ``*B``.
        threshold: theta_e.
    Returns:
        (memory, num_pruned [*B] int64).
    """
    valid = memory.get("valid")
    keep = (memory.get("existence").detach() >= threshold) & _finite_slots(memory)  # NaN >= t is False
    freed = valid & ~keep
    return reset_slots(memory, freed), freed.sum(-1)


def retired_slots(before: TensorDictBase, after: TensorDictBase) -> torch.Tensor:
    """The Gaussians of ``before`` that ``after`` no longer holds: bool [*B, N].

    A slot retires when it was valid and is now free, or now holds another Gaussian (an insert
    reused the slot a prune freed in the same write: its ``t_created`` changed). Used to keep what a
    write removed, e.g. where a moved body used to be (``recipes/ghost_probe.py``)."""
    was = before.get("valid")
    gone = ~after.get("valid") | (after.get("t_created") != before.get("t_created"))
    return was & gone


def cap(memory: TensorDictBase, max_live: int) -> Tuple[TensorDictBase, torch.Tensor]:
    """Keep at most ``max_live`` valid slots: drop the lowest-existence ones (ties: the higher
    slot index is dropped first); dropped slots are reset to the empty values.  A NaN existence
    ranks below every real one (dropped first).

    Args:
        memory: memory TensorDict, batch ``*B``.
        max_live: maximum number of live slots (>= 0).
    Returns:
        (memory, num_dropped [*B] int64).
    """
    valid = memory.get("valid")
    e = torch.nan_to_num(memory.get("existence").detach().float(), nan=-1.0)
    key = torch.where(valid, e, torch.full_like(e, float("-inf")))
    order = torch.argsort(key, dim=-1, descending=True, stable=True)
    ar = torch.arange(valid.shape[-1], device=valid.device).expand_as(order)
    rank = torch.empty_like(order).scatter(-1, order, ar)
    drop = valid & (rank >= int(max_live))
    return reset_slots(memory, drop), drop.sum(-1)


# --------------------------------------------------------------------------------------------
# objects
# --------------------------------------------------------------------------------------------


def object_groups(memory: TensorDictBase) -> Tuple[torch.Tensor, torch.Tensor]:
    """Dense object index of each slot.

    Returns:
        group [*B, N] int64: rank of the slot's object_id among the distinct ids of valid slots
        (ascending id), -1 for free slots; num_objects [*B] int64.
    """
    return _dense_rank(memory.get("object_id"), memory.get("valid"))


def gather_objects(memory: TensorDictBase, max_objects: int):
    """Per-object statistics of the memory (object = memory ``object_id`` over valid slots).

    Objects are listed by ascending id; those beyond ``max_objects`` are left out.
    The centroid is the paper's mu-bar_j = (1/|G_j|) sum_{i: o_i=j} mu_i (differentiable in mean).

    Args:
        memory: memory TensorDict, batch ``*B``.
        max_objects: O.
    Returns:
        centroid [*B, O, 3] metres (0 where empty), count [*B, O] int64, ids [*B, O] int64
        (-1 where empty), mask [*B, O] bool (object present).
    """
    o = int(max_objects)
    mean = memory.get("mean")
    oid = memory.get("object_id")
    group, _ = object_groups(memory)
    use = (group >= 0) & (group < o)
    idx = torch.where(use, group, torch.full_like(group, o))  # overflow bucket o
    batch_shape = tuple(group.shape[:-1])
    count = torch.zeros(batch_shape + (o + 1,), dtype=torch.long, device=mean.device)
    count = count.scatter_add(-1, idx, use.long())[..., :o]
    vals = torch.where(use.unsqueeze(-1), mean, torch.zeros((), dtype=mean.dtype, device=mean.device))
    sums = torch.zeros(batch_shape + (o + 1, 3), dtype=mean.dtype, device=mean.device)
    sums = sums.scatter_add(-2, idx.unsqueeze(-1).expand(vals.shape), vals)[..., :o, :]
    centroid = sums / count.clamp(min=1).unsqueeze(-1).to(mean.dtype)
    ids = torch.full(batch_shape + (o + 1,), -1, dtype=torch.long, device=mean.device)
    ids = ids.scatter_reduce(-1, idx, torch.where(use, oid, torch.full_like(oid, -1)), reduce="amax")[..., :o]
    return centroid, count, ids, count > 0


def object_centroid_of_slots(memory: TensorDictBase) -> torch.Tensor:
    """Centroid of each slot's memory object, broadcast back to the slots.

    Used as the anchor of DESIGN section 5's centroid-offset update (:func:`soft_displacement`).

    Returns:
        [*B, N, 3] metres; 0 in free slots. Differentiable in ``mean``.
    """
    n = memory.get("valid").shape[-1]
    centroid, _, _, _ = gather_objects(memory, n)
    group, _ = object_groups(memory)
    c = _gather_slots(centroid, group.clamp(min=0))
    return torch.where((group >= 0).unsqueeze(-1), c, torch.zeros((), dtype=c.dtype, device=c.device))


def where_batch(cond: torch.Tensor, a: TensorDictBase, b: TensorDictBase) -> TensorDictBase:
    """Per batch element, the entries of memory ``a`` where ``cond`` [B] is True, else those of ``b``."""
    def pick(x, y):
        c = cond.reshape(cond.shape + (1,) * (x.dim() - cond.dim()))
        return torch.where(c, x, y)

    return a.apply(pick, b)

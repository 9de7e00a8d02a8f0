"""What the Gaussian memory does on real episodes: the learned gate eta per body, memory size, and the
memory's position error against the privileged ground truth (the paper's section "Emergent Memory
Behavior": eta ~0.74 on manipulated objects vs ~0.06 on background, eta over time per object, memory
size with inserts and prunes).

Conventions: T steps, N memory slots, K task bodies (the order of ``("privileged","object_pose")``).
Body ids follow the labels every memory Gaussian carries (``("memory","label","body_id")``, see
``gm_rl.metrics``): -1 robot (or an unlabelled slot), 0 background (table, ground), k = 1..K the
k-th task body. ``("uma","eta")`` [N] at step t is the gate of the slots of the memory *read* at step
t (``("memory", ...)``, before the write), so it is paired with that memory's labels.

Definitions used by the recipes (``recipes/memory_behaviour.py``, ``recipes/memory_quality.py``):

- *moved* body at step t: at some step up to t its position was more than ``MOVED_THRESHOLD``
  (2 cm, the threshold of ``gm_rl.losses.moved_bodies``) from where it was at the episode's first
  step (carried by the robot, pushed, or placed by the task itself, e.g. HiddenBin's lids closing);
  a body carried away and put back stays moved.
- *manipulated* body of an episode: a body the task moves, i.e. moved at some step of the episode,
  or the current sub-task's target (``("privileged","target_pose")`` equal to its pose) at some
  step. With a policy that completes nothing the second part still names the task's first target
  (HiddenBin: the cube), which the policy was asked to move.
- *occluded* body at step t: fewer than ``min_pixels`` (default 1) pixels of the body in the
  privileged segmentation of every recorded view, i.e. no camera sees any of it, so no live Gaussian
  of that step can come from it and only the memory can know where it is (HiddenBin: the cube under a
  closed lid). Segmentation is the simulator's ground truth of which body each pixel shows, so this
  is the body's visibility in the recorded views, occluders included (lids, the gripper, other bodies).
- categories of a (step, body) pair, disjoint: ``occluded``; else ``moved``; else ``static``. The
  background (body 0) is reported on its own (its Gaussians should never move).

The functions before ``# ---- modules`` are pure tensor functions; the rest runs the policy's
memory modules (loading weights, replaying recorded observations through the write stream, and a
recorder for ``gm_rl.evaluation.evaluate``).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from gm_rl.metrics import body_frame

ROBOT = -1
BACKGROUND = 0
MOVED_THRESHOLD = 0.02  # metres
STATIC, MOVED, OCCLUDED = 0, 1, 2
CATEGORY_NAMES = ("static", "moved", "occluded")
GROUPS = ("manipulated", "background", "static_objects", "robot")


# ---------------------------------------------------------------------------- pure: eta
def _as_mask(manipulated_ids, like: torch.Tensor, num_bodies: int | None = None) -> torch.Tensor:
    """``manipulated_ids`` (iterable of 1-based body ids, or bool [K] / [..., K]) -> bool [..., K+1]
    indexed by body id (index 0, the background, is never manipulated)."""
    if isinstance(manipulated_ids, torch.Tensor) and manipulated_ids.dtype == torch.bool:
        mask = manipulated_ids.to(like.device)
        return torch.cat([torch.zeros_like(mask[..., :1]), mask], -1)
    ids = [int(i) for i in manipulated_ids]
    if any(i < 1 for i in ids):
        raise ValueError(f"manipulated body ids are 1-based task bodies (>= 1), got {ids}")
    k = max([num_bodies or 0, *ids, 0])
    mask = torch.zeros(k + 1, dtype=torch.bool, device=like.device)
    mask[ids] = True
    return mask


def slot_groups(labels: torch.Tensor, manipulated_ids, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Group code per slot: labels [..., N] int body ids -> int64 [..., N] with 0 manipulated,
    1 background, 2 static (other) objects, 3 robot, -1 free slot (``valid`` [..., N] False).

    ``manipulated_ids``: 1-based body ids, or bool [K] (or [..., K], broadcast over N) per body.
    """
    labels = labels.long()
    mask = _as_mask(manipulated_ids, labels)
    k = mask.shape[-1] - 1
    idx = labels.clamp(0, k)
    on = mask.expand(*labels.shape[:-1], k + 1).gather(-1, idx) if mask.dim() > 1 else mask[idx]
    group = torch.full_like(labels, 2)
    group = torch.where(on & (labels >= 1), torch.zeros_like(group), group)
    group = torch.where(labels == BACKGROUND, torch.ones_like(group), group)
    group = torch.where(labels < 0, torch.full_like(group, 3), group)
    if valid is not None:
        group = torch.where(valid.bool(), group, torch.full_like(group, -1))
    return group


def eta_by_group(eta: torch.Tensor, labels: torch.Tensor, manipulated_ids, valid: torch.Tensor | None = None,
                 evidence: torch.Tensor | None = None, min_evidence: float = 0.0) -> dict:
    """The eta values of live slots, split by what their ground-truth body is.

    eta [..., N] float; labels [..., N] int body ids (-1 robot, 0 background, 1..K bodies);
    manipulated_ids: 1-based body ids or bool [K] / [..., K]; valid [..., N] bool (default: all);
    evidence [..., N] (w_k = sum_j A_match_jk) with ``min_evidence``: keep only slots with
    w_k > min_evidence (the ones an observation matched this step).
    Returns ``{"manipulated", "background", "static_objects", "robot"}`` -> 1-D float tensors.
    """
    if eta.shape != labels.shape:
        raise ValueError(f"eta {tuple(eta.shape)} and labels {tuple(labels.shape)} must have the same shape [..., N]")
    keep = torch.ones_like(labels, dtype=torch.bool) if valid is None else valid.bool()
    if evidence is not None:
        keep = keep & (evidence > min_evidence)
    group = slot_groups(labels, manipulated_ids, keep)
    return {name: eta[group == code].detach().float().cpu() for code, name in enumerate(GROUPS)}


def summarize(values: torch.Tensor) -> dict:
    """mean, median, std, 10th/90th percentiles and count of a 1-D tensor (NaN stats when empty)."""
    v = values.detach().double().flatten()
    if v.numel() == 0:
        nan = float("nan")
        return dict(mean=nan, median=nan, std=nan, p10=nan, p90=nan, n=0)
    q = torch.quantile(v, torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)) if v.numel() < 16_000_000 else None
    return dict(mean=float(v.mean()), median=float(q[1]), std=float(v.std()) if v.numel() > 1 else 0.0,
                p10=float(q[0]), p90=float(q[2]), n=int(v.numel()))


def eta_ratio(groups: dict) -> float:
    """mean eta of manipulated slots / mean eta of background slots (NaN when either is empty or 0)."""
    m, b = (summarize(groups[k])["mean"] for k in ("manipulated", "background"))
    return m / b if b and not math.isnan(b) and not math.isnan(m) else float("nan")


def per_object_eta(eta: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor, num_bodies: int):
    """Mean eta per body and step: eta, labels, valid [T, N] -> (mean [T, K+2], count [T, K+2]).

    Columns: 0 robot (-1), 1 background (0), 1 + k body k (k = 1..K). ``mean`` is NaN where the
    memory holds no Gaussian of that body at that step (count 0). Labels outside [-1, K] count as robot.
    """
    col = labels.long().clamp(-1, num_bodies) + 1
    col = torch.where(labels.long() > num_bodies, torch.zeros_like(col), col)
    w = valid.to(eta.dtype)
    cols = num_bodies + 2
    sums = torch.zeros(*eta.shape[:-1], cols, dtype=torch.float64).scatter_add_(-1, col, (eta * w).double())
    count = torch.zeros(*eta.shape[:-1], cols, dtype=torch.float64).scatter_add_(-1, col, w.double())
    mean = torch.where(count > 0, sums / count.clamp(min=1), torch.full_like(sums, float("nan")))
    return mean.float(), count.long()


def per_object_columns(body_names) -> list:
    """Column names of ``per_object_eta``: ``["robot", "background", *body_names]``."""
    return ["robot", "background", *body_names]


# ---------------------------------------------------------------------------- pure: bodies
def moved_so_far(object_pose: torch.Tensor, threshold: float = MOVED_THRESHOLD) -> torch.Tensor:
    """Whether each body has been more than ``threshold`` metres from its first-step position at
    some step up to t (put back or not): object_pose [T, K, 7] (p, q wxyz) -> bool [T, K]."""
    away = (object_pose[..., :3] - object_pose[:1, :, :3]).norm(dim=-1) > threshold
    return away.long().cummax(0).values.bool()


def target_bodies(object_pose: torch.Tensor, target_pose: torch.Tensor, tol: float = 1e-4) -> torch.Tensor:
    """Bodies that are the current sub-task's target at some step: object_pose [T, K, 7] and the
    task's ``("privileged","target_pose")`` [T, 7] -> bool [K] (pose equal within ``tol``)."""
    same = ((object_pose - target_pose.unsqueeze(-2)).abs() < tol).all(-1)  # [T, K]
    return same.any(0)


def manipulated_bodies(object_pose: torch.Tensor, target_pose: torch.Tensor | None = None,
                       threshold: float = MOVED_THRESHOLD) -> torch.Tensor:
    """The bodies the task moves in an episode (module docstring): object_pose [T, K, 7],
    target_pose [T, 7] or None -> bool [K]."""
    moved = moved_so_far(object_pose, threshold).any(0)
    return moved if target_pose is None else moved | target_bodies(object_pose, target_pose)


def body_pixel_counts(segmentation: torch.Tensor, num_bodies: int) -> torch.Tensor:
    """Pixels of each body over all views: privileged segmentation [..., V, H, W] (0 background,
    -1 robot, k body k) -> int64 [..., K]."""
    flat = segmentation.reshape(*segmentation.shape[:-3], -1).long()
    idx = flat.clamp(0, num_bodies)
    counts = torch.zeros(*flat.shape[:-1], num_bodies + 1, dtype=torch.long, device=flat.device)
    counts.scatter_add_(-1, idx, (flat >= 0).long())
    return counts[..., 1:]


def body_categories(pixels: torch.Tensor, moved: torch.Tensor, min_pixels: int = 1) -> torch.Tensor:
    """Category per (step, body): pixels [T, K] (``body_pixel_counts``), moved bool [T, K]
    (``moved_so_far``) -> int64 [T, K] with ``OCCLUDED`` (pixels < min_pixels), else ``MOVED``,
    else ``STATIC``."""
    cat = torch.where(moved, torch.full_like(pixels, MOVED), torch.full_like(pixels, STATIC))
    return torch.where(pixels < min_pixels, torch.full_like(cat, OCCLUDED), cat)


# ---------------------------------------------------------------------------- pure: position error
def position_errors(mean: torch.Tensor, valid: torch.Tensor, body_id: torch.Tensor, body_coords: torch.Tensor,
                    object_pose: torch.Tensor):
    """Memory position error per body, background included.

    mean [B, N, 3] metres; valid [B, N]; body_id [B, N] (labels); body_coords [B, N, 3] (each
    Gaussian's position in its body's frame at insertion; world coordinates for the background);
    object_pose [B, K, 7]. Returns (error_cm [B, K+1], count [B, K+1]): index 0 the background,
    k body k; error is the mean distance (cm) between the body's memory Gaussians and where its
    current pose puts them (0 where count is 0). Robot Gaussians have no target and are left out.
    """
    k = object_pose.shape[-2]
    target = body_frame(body_coords, body_id, object_pose, inverse=False)
    dist = (mean - target).norm(dim=-1) * 100.0
    use = valid.bool() & (body_id >= 0) & (body_id <= k)
    idx = body_id.long().clamp(0, k)
    w = use.to(dist.dtype)
    count = torch.zeros(*dist.shape[:-1], k + 1, dtype=dist.dtype, device=dist.device).scatter_add_(-1, idx, w)
    total = torch.zeros_like(count).scatter_add_(-1, idx, dist * w)
    return total / count.clamp(min=1), count.long()


def error_table(error: torch.Tensor, count: torch.Tensor, category: torch.Tensor) -> dict:
    """Aggregate ``position_errors`` over steps by category.

    error, count [T, K+1] (index 0 background); category [T, K] (``body_categories``).
    Returns {name: dict(mean_cm, per_gaussian_cm, n, gaussians)} for ``static``, ``moved``,
    ``occluded`` and ``background``: ``mean_cm`` averages
    the per-body errors of the (step, body) pairs in which the memory holds at least one Gaussian of
    the body (``n`` such pairs), ``per_gaussian_cm`` weighs them by their Gaussian counts
    (``gaussians`` in all). NaN where n = 0.
    """
    err, cnt = error[..., 1:], count[..., 1:]
    out = {name: _aggregate(err, cnt, category == code) for code, name in enumerate(CATEGORY_NAMES)}
    out["background"] = _aggregate(error[..., :1], count[..., :1], torch.ones_like(count[..., :1], dtype=torch.bool))
    return out


def occluded_split(error: torch.Tensor, count: torch.Tensor, category: torch.Tensor, moved: torch.Tensor) -> dict:
    """The ``occluded`` pairs of ``error_table`` split by whether the body had moved:
    {"occluded_moved", "occluded_static"} -> the same dicts."""
    occ = category == OCCLUDED
    err, cnt = error[..., 1:], count[..., 1:]
    return {"occluded_moved": _aggregate(err, cnt, occ & moved), "occluded_static": _aggregate(err, cnt, occ & ~moved)}


def _aggregate(err: torch.Tensor, cnt: torch.Tensor, sel: torch.Tensor) -> dict:
    has = sel & (cnt > 0)
    n = int(has.sum())
    g = cnt[has].double()
    e = err[has].double()
    nan = float("nan")
    return dict(mean_cm=float(e.mean()) if n else nan, per_gaussian_cm=float((e * g).sum() / g.sum()) if n else nan,
                n=n, gaussians=int(g.sum()))


def per_body_errors(error: torch.Tensor, count: torch.Tensor, category: torch.Tensor) -> torch.Tensor:
    """Per body and category, (sum of per-step errors, number of steps): error, count [T, K+1],
    category [T, K] -> float64 [K, 3 categories, 2]; sum these over episodes, divide for means."""
    err, cnt = error[..., 1:].double(), count[..., 1:]
    out = torch.zeros(err.shape[-1], len(CATEGORY_NAMES), 2, dtype=torch.float64)
    for c in range(len(CATEGORY_NAMES)):
        has = (category == c) & (cnt > 0)
        out[:, c, 0] = (err * has).sum(0)
        out[:, c, 1] = has.sum(0).double()
    return out


# ---------------------------------------------------------------------------- pure: one body's Gaussians
def body_label(body_id: int, names: list) -> str:
    """A body label as a name: the body's (``names[k - 1]``), "robot", "background", "none" (-2) or
    "ghost" (-3, a ghost bank entry among a pointer's candidates)."""
    return {-3: "ghost", -2: "none", -1: "robot", 0: "background"}.get(body_id) or names[body_id - 1]


def body_slot_trace(read: TensorDictBase, committed: TensorDictBase, match: torch.Tensor, eta: torch.Tensor,
                    body: int, body_pos: torch.Tensor, tcp_pos: torch.Tensor, pruned_slots: torch.Tensor,
                    token_body: torch.Tensor) -> dict:
    """What one write did to the memory Gaussians of one body, and where they are after it.

    read, committed: the memory [B] before and after the write, with labels (``("label","body_id")``
    [B, N]); match [B, N_o, N] (A_match of the write); eta [B, N] (the gate of ``read``'s slots); body:
    the label to follow (k for the k-th task body); body_pos [B, 3] metres, its true centre; tcp_pos
    [B, 3] metres; pruned_slots [B, N] bool, the slots this write pruned (``write_prunes``);
    token_body [B, N_o] (``gm_rl.metrics.token_bodies``).

    Returns a dict of [B] tensors: ``held`` (Gaussians of the body after the write), ``inserted``,
    ``lost_pruned`` (freed by the existence rule), ``lost_evicted`` (gone otherwise: overwritten by an
    insert into a full memory); ``to_body_cm`` / ``to_tcp_cm``, the distance from their centroid after
    the write to the body's centre / the TCP (NaN when none is held); ``eta``, ``evidence`` (w_k) and
    ``existence``, means over the body's slots in ``read`` (NaN when none); ``top_token_body``, the
    body of the observation token that carries most of their matched mass (-2 when none), and
    ``top_token_share``, its share of that mass.
    """
    from gm_rl.memory.ops import retired_slots

    def mine(memory):
        return memory.get("valid") & (memory.get(("label", "body_id")) == body)

    before, after = mine(read), mine(committed)
    lost = retired_slots(read, committed) & before
    new = retired_slots(committed, read) & after  # what the write put in: gone when seen backwards
    nan = torch.full(before.shape[:1], float("nan"), device=eta.device)

    def slot_mean(x, sel):
        n = sel.sum(-1)
        return torch.where(n > 0, (x * sel).sum(-1) / n.clamp(min=1), nan)

    held = after.sum(-1)
    centroid = (committed.get("mean") * after.unsqueeze(-1)).sum(-2) / held.clamp(min=1).unsqueeze(-1)
    mass = (match * before.unsqueeze(-2)).sum(-1)  # [B, N_o]: each token's matched mass on the body's slots
    top = mass.argmax(-1, keepdim=True)
    total = mass.sum(-1)
    return dict(
        held=held, inserted=new.sum(-1), lost_pruned=(lost & pruned_slots).sum(-1), lost_evicted=(lost & ~pruned_slots).sum(-1),
        to_body_cm=torch.where(held > 0, (centroid - body_pos).norm(dim=-1) * 100, nan),
        to_tcp_cm=torch.where(held > 0, (centroid - tcp_pos).norm(dim=-1) * 100, nan),
        eta=slot_mean(eta, before), evidence=slot_mean(match.sum(-2), before), existence=slot_mean(read.get("existence"), before),
        top_token_body=torch.where(total > 0, token_body.gather(1, top).squeeze(1), torch.full_like(total, -2, dtype=torch.long)),
        top_token_share=torch.where(total > 0, mass.gather(1, top).squeeze(1) / total.clamp(min=1e-12), nan),
    )


# ---------------------------------------------------------------------------- modules
def body_names(env) -> list:
    """Names of the task bodies of a ``gm_rl.envs.make_env`` env, in ``("privileged","object_pose")``
    order (``["body_1", ...]`` when the env does not expose them)."""
    base = env
    for _ in range(8):
        if hasattr(base, "_objects"):
            return [str(o.name) for o in base._objects]
        base = getattr(base, "base_env", None)
        if base is None:
            break
    k = int(env.observation_spec["privileged", "object_pose"].shape[-2])
    return [f"body_{i + 1}" for i in range(k)]


def load_policy_weights(policy, state_dict: dict) -> dict:
    """Load a policy's ``state_dict`` even if modules were added to (or removed from) the policy, or
    parameters to a module, since it was saved: the entries ``module.<i>.*`` of the saved
    ``TensorDictSequential`` are matched module by module, in order, to the modules of ``policy``,
    first with exactly the same parameter names and shapes, else (``partial``) sharing at least 90%
    of the smaller one's names with equal shapes, whose common entries are loaded.

    Returns dict(loaded=[module class names], partial={class name: [entries left at
    initialisation]}, fresh=[modules left at initialisation], unused=[saved indices matched to nothing]).
    """
    saved: dict = {}
    for key, value in state_dict.items():
        head, _, rest = key.partition(".")
        index, _, name = rest.partition(".")
        if head != "module" or not index.isdigit():
            continue
        saved.setdefault(int(index), {})[name] = value
    order = sorted(saved)
    used, loaded, partial, fresh = set(), [], {}, []
    pos = 0
    for module in policy.module:
        own = {k: tuple(v.shape) for k, v in module.state_dict().items()}
        if not own:
            continue
        match, common = None, None
        for exact in (True, False):
            for j in range(pos, len(order)):
                cand = {k: tuple(v.shape) for k, v in saved[order[j]].items()}
                if exact and cand == own:
                    match, common = j, set(own)
                    break
                shared = {k for k in set(cand) & set(own) if cand[k] == own[k]}
                clash = any(cand[k] != own[k] for k in set(cand) & set(own))
                if not exact and not clash and len(shared) >= 0.9 * min(len(cand), len(own)):
                    match, common = j, shared
                    break
            if match is not None:
                break
        if match is None:
            fresh.append(type(module).__name__)
            continue
        module.load_state_dict({k: v for k, v in saved[order[match]].items() if k in common}, strict=False)
        used.add(order[match])
        loaded.append(type(module).__name__)
        if common != set(own):
            partial[type(module).__name__] = sorted(set(own) - common)
        pos = match + 1
    return dict(loaded=loaded, partial=partial, fresh=fresh, unused=[i for i in order if i not in used])


def with_labeler(policy):
    """``policy`` (a ``make_policy`` TensorDictSequential) with a ``GaussianLabeler`` after its
    encoder, so inserted memory Gaussians carry ground-truth body labels (metrics only: it reads
    ``("privileged", ...)``). The modules are shared, not copied; ``.config`` is kept."""
    from tensordict.nn import TensorDictSequential

    from gm_rl.modules.gaussian_encoder import GaussianEncoder
    from gm_rl.modules.gaussian_labeler import GaussianLabeler

    modules = list(policy.module)
    if any(isinstance(m, GaussianLabeler) for m in modules):
        return policy
    at = next(i for i, m in enumerate(modules) if isinstance(m, GaussianEncoder)) + 1
    out = TensorDictSequential(*modules[:at], GaussianLabeler(), *modules[at:])
    out.config = policy.config
    return out


class MemoryStream:
    """The memory write stream of a policy with no action: frozen encoder -> labels -> text -> read
    queries -> UMA + writer, and the commit rule of ``MemoryCommit`` with the recorded (ground-truth)
    completion events, as training does (``gm_rl.bc``: teacher forcing of tau and of the events).

    ``step(td [B], memory [B], t)`` takes one recorded step (obs, task, privileged keys), the memory
    to read and the step index, and returns ``(td, committed memory)``; ``td`` then holds
    ``("uma","eta")`` [B,N] (for the slots of the memory read), ``("uma","match")``, ``("uma",
    "inserted"|"pruned")`` [B] and ``("next","memory")`` (the write, committed or not).
    """

    def __init__(self, policy, seed: int | None = 0):
        from gm_rl.modules.gaussian_encoder import GaussianEncoder
        from gm_rl.modules.gaussian_labeler import GaussianLabeler
        from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
        from gm_rl.modules.text_encoder import TextEncoder
        from gm_rl.policy import find_module

        self.cfg = policy.config
        self.encoder = find_module(policy, GaussianEncoder)
        if seed is not None:  # the frozen encoder's pixel sampling: reproducible replays
            self.encoder.generator = torch.Generator().manual_seed(seed)
        self.modules = [self.encoder, GaussianLabeler(), find_module(policy, TextEncoder),
                        find_module(policy, ReadQueries), find_module(policy, GaussianMemory)]

    def empty(self, batch: int = 1) -> TensorDictBase:
        from gm_rl.memory.state import empty_memory

        return empty_memory(self.cfg.memory.spec(), batch)

    @torch.no_grad()
    def step(self, td: TensorDictBase, memory: TensorDictBase, t: int):
        from gm_rl.memory.ops import where_batch
        from gm_rl.modules.gaussian_memory import SUBTASK
        from gm_rl.modules.memory_commit import write_due

        b = td.batch_size[0]
        td = td.clone(False)
        td.set("memory", memory)
        td.set("step_count", torch.full((b, 1), t, dtype=torch.int64))
        td.set(SUBTASK, td.get(("task", "subtask")))
        for module in self.modules:
            td = module(td)
        p = self.cfg.policy
        write = write_due(td.get("step_count").reshape(-1), td.get(("task", "subtask_done")).reshape(-1).bool(), p.write_every)
        write = write & bool(p.memory)
        written = td.get(("next", "memory"))
        committed = where_batch(write, written, memory.select(*written.keys(True, True)))
        td.set(("uma", "written"), write)
        return td, committed


def write_prunes(memory_module, td: TensorDictBase, memory: TensorDictBase) -> torch.Tensor:
    """The slots of ``memory`` [B] that the write of ``memory_module`` (the ``GaussianMemory`` that just
    ran on ``td``) frees by its existence rule, recomputed from the functions the writer calls:
    [B, N] bool. Learned write: ``ops.update_existence`` of the match evidence (visibility-aware where
    configured; none without soft existence), then with ``carve_learned`` the carving, below theta_e;
    geometric write: the carved slots (``GaussianMemory.contradicted``) whose existence falls below theta_e."""
    from gm_rl.memory import ops
    from gm_rl.modules.memory_writer import carve, object_sizes_of_slots, visible_slots

    mem = memory_module.cfg.memory
    valid, existence = memory.get("valid"), memory.get("existence")
    views = {k: td.get(("obs", k)) for k in ("depth", "intrinsics", "cam2world")}
    if mem.write_rule != "geometric" and mem.soft_existence:
        evidence = ops.match_evidence(td.get(("uma", "match"))) * object_sizes_of_slots(memory)
        visible = None
        if mem.visibility_aware:
            visible = visible_slots(memory.get("mean"), valid, *views.values(), margin=mem.visibility_margin)
        existence = ops.update_existence(existence, evidence, memory_module.writer.gamma, visibility_mask=visible, valid=valid)
    if mem.write_rule == "geometric" or mem.carve_learned:
        existence = carve(existence, memory_module.contradicted(td, memory), mem.carve_decay)
    elif not mem.soft_existence:
        return torch.zeros_like(valid)
    return valid & (existence.detach() < mem.existence_threshold)


STEP_KEYS = ("eta", "body", "valid", "evidence", "inserted", "pruned", "size", "written", "error", "count",
             "pixels", "object_pose", "subtask", "subtask_done")


def step_record(td: TensorDictBase, committed: TensorDictBase, num_bodies: int) -> dict:
    """The per-step quantities of one batch of steps [B] (after the memory modules ran): see
    ``replay_episode``. ``committed`` is the memory after this step's commit."""
    memory = td.get("memory")
    pose = td.get(("privileged", "object_pose"))
    err, count = position_errors(committed.get("mean"), committed.get("valid"), committed.get(("label", "body_id")),
                                 committed.get(("label", "body_coords")), pose)
    done = td.get(("next", "task", "subtask_done"), None)
    if done is None:
        done = td.get(("task", "subtask_done"))
    written = td.get(("uma", "written"))
    return dict(
        eta=td.get(("uma", "eta")).float(),
        body=memory.get(("label", "body_id")).to(torch.int16),
        valid=memory.get("valid").bool(),
        evidence=td.get(("uma", "match")).sum(-2).float(),
        inserted=td.get(("uma", "inserted")).reshape(-1).long(),
        pruned=td.get(("uma", "pruned")).reshape(-1).long(),
        size=committed.get("valid").sum(-1).long(),
        written=written.reshape(-1).bool(),
        error=err.float(),
        count=count,
        pixels=body_pixel_counts(td.get(("privileged", "segmentation")), num_bodies),
        object_pose=pose.float(),
        subtask=td.get(("task", "subtask")).reshape(-1).long(),
        subtask_done=done.reshape(-1).bool(),
    )


def stack_records(rows: list) -> dict:
    """A list of ``step_record`` dicts of batch 1 -> dict of tensors [T, ...]."""
    return {k: torch.cat([r[k] for r in rows]) for k in rows[0]}


def replay_episode(stream: MemoryStream, episode: TensorDictBase, *, render_steps=(), keep_frames: bool = False,
                   observer=None) -> dict:
    """Replay one recorded episode [T] (a ``DemoDataset.episode``) through ``stream`` from an empty
    memory. Returns a dict of per-step tensors [T, ...]:

    - ``eta`` [T,N], ``body`` [T,N] int16, ``valid`` [T,N], ``evidence`` [T,N] (w_k): the gate, labels,
      live mask and match evidence of the slots of the memory read at step t;
    - ``inserted``, ``pruned`` [T] (this step's write), ``size`` [T] (live slots after the commit),
      ``written`` [T] bool;
    - ``error`` [T,K+1] cm, ``count`` [T,K+1] (``position_errors`` of the committed memory against
      the poses at step t, index 0 the background); ``pixels`` [T,K] (``body_pixel_counts``);
      ``object_pose`` [T,K,7]; ``subtask`` [T]; ``subtask_done`` [T] (completion at step t);
    - ``target_pose`` [T,7] when the episode records it;
    - ``memories``: {t: memory [] (the memory read at step t)} for t in ``render_steps``;
    - with ``keep_frames``, ``frames``: the memory read at every step (``RENDER_KEYS`` and ``body``)
      and the first view's ``rgb``, ``intrinsics``, ``cam2world`` as [T, ...] tensors, the format of
      ``EpisodeRecorder`` (``gm_rl.plots.behaviour_figures`` renders them).
    - with ``observer`` (a callable ``observer(t, td, memory, committed)``, called after each step's
      write with the step's tensordict [1], the memory read and the memory committed), whatever it
      returns, stacked: ``observed`` [T, ...] (dict of tensors when it returns dicts).
    """
    k = episode.get(("privileged", "object_pose")).shape[-2]
    memory = stream.empty(1)
    rows, memories, frames, observed = [], {}, [], []
    keep = set(int(t) for t in render_steps)
    for t in range(episode.shape[0]):
        td, committed = stream.step(episode[t:t + 1], memory, t)
        if t in keep:
            memories[t] = memory[0].clone()
        if keep_frames:
            frames.append(dict({key: memory.get(key).clone() for key in RENDER_KEYS}, body=memory.get(("label", "body_id")).clone()))
        rows.append(step_record(td, committed, k))
        if observer is not None:
            observed.append(observer(t, td, memory, committed))
        memory = committed
    out = stack_records(rows)
    if keep_frames:
        out["frames"] = stack_records(frames)
        out["frames"].update(rgb=episode.get(("obs", "rgb"))[:, 0].clone(), intrinsics=episode.get(("obs", "intrinsics"))[:, 0].clone(),
                             cam2world=episode.get(("obs", "cam2world"))[:, 0].clone())
    if ("privileged", "target_pose") in episode.keys(True, True):
        out["target_pose"] = episode.get(("privileged", "target_pose")).float()
    if observer is not None:
        out["observed"] = stack_records(observed) if isinstance(observed[0], dict) else torch.cat(observed)
    out["memories"] = memories
    return out


RENDER_KEYS = ("mean", "log_scale", "quat", "opacity", "color", "valid")


class EpisodeRecorder:
    """``gm_rl.evaluation.evaluate(..., recorder=EpisodeRecorder(k))``: keeps, for every step of the
    evaluation episodes, the quantities of ``replay_episode`` (computed from the collected
    transitions before the memory is dropped), and for the episodes in ``render_episodes`` also the
    memory read at each step (``RENDER_KEYS``, with its labels) and the first view's rgb and camera.

    ``episodes``: the complete episodes so far, each a dict of tensors [T, ...] like
    ``replay_episode``'s (plus ``target_pose`` when the task records it, and ``frames`` for the
    rendered ones: dict of [T, ...] tensors). Steps past the last episode evaluate counts stay in
    ``current`` and are ignored.
    """

    def __init__(self, num_bodies: int, render_episodes=(0,)):
        self.k = num_bodies
        self.render = set(render_episodes)
        self.episodes: list = []
        self._rows, self._frames = [], []

    @torch.no_grad()
    def __call__(self, batch: TensorDictBase) -> None:
        batch = batch.reshape(-1)
        committed = batch.get(("next", "memory"))
        td = batch.select("memory", "uma", "task", "privileged", ("next", "task", "subtask_done"), strict=False)
        if ("uma", "written") not in td.keys(True, True):
            td.set(("uma", "written"), torch.ones(batch.shape[0], dtype=torch.bool))
        rows = step_record(td, committed, self.k)
        if ("uma", "memory_size") in batch.keys(True, True):
            rows["size"] = batch.get(("uma", "memory_size")).reshape(-1).long()
        if ("privileged", "target_pose") in batch.keys(True, True):
            rows["target_pose"] = batch.get(("privileged", "target_pose")).float()
        rows = {k: v.clone() for k, v in rows.items()}  # the collector overwrites its buffers next batch
        done = batch.get(("next", "done")).reshape(-1).bool()
        reach = range(len(self.episodes), len(self.episodes) + int(done.sum()) + 1)  # episodes this batch touches
        frames = None
        if any(e in self.render for e in reach):
            mem = batch.get("memory")
            frames = dict({key: mem.get(key).clone() for key in RENDER_KEYS},
                          body=mem.get(("label", "body_id")).clone(),
                          rgb=batch.get(("obs", "rgb"))[:, 0].clone(),
                          intrinsics=batch.get(("obs", "intrinsics"))[:, 0].clone(),
                          cam2world=batch.get(("obs", "cam2world"))[:, 0].clone())
        for i in range(batch.shape[0]):
            self._rows.append({k: v[i:i + 1] for k, v in rows.items()})
            if frames is not None and len(self.episodes) in self.render:
                self._frames.append({k: v[i:i + 1] for k, v in frames.items()})
            if bool(done[i]):
                episode = stack_records(self._rows)
                if self._frames:
                    episode["frames"] = stack_records(self._frames)
                self.episodes.append(episode)
                self._rows, self._frames = [], []

    @property
    def current(self) -> int:
        """Steps recorded of the episode in progress."""
        return len(self._rows)


def episode_eta_groups(episodes: list, *, min_evidence: float | None = None) -> dict:
    """``eta_by_group`` pooled over every step of ``episodes`` (dicts of ``replay_episode`` /
    ``EpisodeRecorder``), each with its own manipulated set (``manipulated_bodies``)."""
    pooled = {g: [] for g in GROUPS}
    for ep in episodes:
        manip = manipulated_bodies(ep["object_pose"], ep.get("target_pose"))
        groups = eta_by_group(ep["eta"], ep["body"], manip, ep["valid"],
                              ep["evidence"] if min_evidence is not None else None, min_evidence or 0.0)
        for g in GROUPS:
            pooled[g].append(groups[g])
    return {g: torch.cat(v) if v else torch.zeros(0) for g, v in pooled.items()}


def episode_error_tables(episodes: list, *, min_pixels: int = 1, moved_threshold: float = MOVED_THRESHOLD):
    """Position-error tables over ``episodes``: (table dict of ``error_table`` + ``occluded_split``
    over all their steps, per-body sums [K, 3, 2] of ``per_body_errors``)."""
    errs, counts, cats, moved_all, per_body = [], [], [], [], None
    for ep in episodes:
        moved = moved_so_far(ep["object_pose"], moved_threshold)
        cat = body_categories(ep["pixels"], moved, min_pixels)
        errs.append(ep["error"])
        counts.append(ep["count"])
        cats.append(cat)
        moved_all.append(moved)
        pb = per_body_errors(ep["error"], ep["count"], cat)
        per_body = pb if per_body is None else per_body + pb
    err, cnt, cat, moved = (torch.cat(x) for x in (errs, counts, cats, moved_all))
    table = error_table(err, cnt, cat)
    table.update(occluded_split(err, cnt, cat, moved))
    return table, per_body


def json_ready(x):
    """JSON-ready copy of nested results: NaN/inf -> None, tensors -> lists, keys -> str."""
    if isinstance(x, dict):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if hasattr(x, "tolist"):
        return json_ready(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x

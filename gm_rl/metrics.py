"""Memory metrics from privileged labels (never read by a policy).

Each inserted Gaussian carries ``label/body_id`` (0 background, -1 robot, k = 1-based index into
``("privileged","object_pose")``) and ``label/body_coords`` (its position in that body's frame at
insertion). Where the body is now, ``pose_k(now) * body_coords``, is where a perfect memory would
hold the Gaussian; the distance is the memory position error.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from gm_rl.memory.ops import quat_to_rotmat


def body_frame(points: torch.Tensor, body_id: torch.Tensor, object_pose: torch.Tensor, inverse: bool):
    """Map points [B,N,3] between world and the frame of body ``body_id`` [B,N].

    ``object_pose`` [B,K,7] (p, q wxyz). Points of background (0) / robot (-1) / unknown bodies
    stay in world coordinates. ``inverse=True``: world -> body; False: body -> world.
    """
    k = object_pose.shape[1]
    is_object = (body_id >= 1) & (body_id <= k)
    if k == 0:
        return points
    idx = (body_id - 1).clamp(0, k - 1)
    pose = object_pose.gather(1, idx.unsqueeze(-1).expand(-1, -1, 7))
    rot, pos = quat_to_rotmat(pose[..., 3:]), pose[..., :3]
    if inverse:
        local = (rot.transpose(-1, -2) @ (points - pos).unsqueeze(-1)).squeeze(-1)
    else:
        local = (rot @ points.unsqueeze(-1)).squeeze(-1) + pos
    return torch.where(is_object.unsqueeze(-1), local, points)


def label_live_gaussians(live: TensorDictBase, privileged_segmentation: torch.Tensor, object_pose: torch.Tensor):
    """Ground-truth labels of live Gaussians: body_id [B,M] int64 and body_coords [B,M,3].

    live: ``("live", ...)`` with ``pixel`` [B,M] (flat index into V*H*W) and ``mean`` [B,M,3];
    privileged_segmentation: [B,V,H,W]; object_pose: [B,K,7].
    """
    body = privileged_segmentation.reshape(privileged_segmentation.shape[0], -1).gather(1, live.get("pixel"))
    coords = body_frame(live.get("mean").detach(), body, object_pose, inverse=True)
    return body, coords


def memory_position_error(memory: TensorDictBase, object_pose: torch.Tensor):
    """Per-body memory position error.

    Returns (error_cm [B,K], count [B,K]): mean distance between each labelled memory Gaussian of
    object k and where the object's current pose puts it, and how many Gaussians object k has
    (error is 0 where count is 0).
    """
    body = memory.get(("label", "body_id"))
    target = body_frame(memory.get(("label", "body_coords")), body, object_pose, inverse=False)
    dist = (memory.get("mean") - target).norm(dim=-1) * 100.0
    k = object_pose.shape[1]
    use = memory.get("valid") & (body >= 1)
    onehot = torch.nn.functional.one_hot((body - 1).clamp(0, max(k - 1, 0)), max(k, 1)).float() * use.unsqueeze(-1)
    count = onehot.sum(1)[..., :k]
    error = (onehot * dist.unsqueeze(-1)).sum(1)[..., :k] / count.clamp(min=1)
    return error, count


def body_visible(privileged_segmentation: torch.Tensor, num_objects: int) -> torch.Tensor:
    """Whether object k (1-based) has any pixel in any view: [B,V,H,W] -> [B,K] bool."""
    flat = privileged_segmentation.reshape(privileged_segmentation.shape[0], -1)
    ids = torch.arange(1, num_objects + 1, device=flat.device)
    return (flat.unsqueeze(-1) == ids).any(1)


def eta_by_body(eta: torch.Tensor, memory: TensorDictBase, moved: torch.Tensor):
    """Mean eta of memory Gaussians on moved objects vs on the background (body 0).

    eta [B,N]; moved [B,K] bool (object k moved during the episode). Returns (manipulated, background)
    scalars (NaN when a class has no Gaussian).
    """
    body = memory.get(("label", "body_id"))
    valid = memory.get("valid")
    k = moved.shape[1]
    on_moved = (body >= 1) & moved.gather(1, (body - 1).clamp(0, max(k - 1, 0))) if k else torch.zeros_like(valid)
    manipulated = eta[valid & on_moved]
    background = eta[valid & (body == 0)]
    nan = torch.tensor(float("nan"))
    return (manipulated.mean() if manipulated.numel() else nan), (background.mean() if background.numel() else nan)


def rollout_memory_metrics(rollout: TensorDictBase, moved_threshold: float = 0.02) -> dict:
    """Metrics of a rollout [B, T] taken with a labelling policy (memory, uma and privileged keys).

    Returns per-step series (mean over B): ``size``, ``inserted``, ``pruned``; and episode means:
    memory position error (cm) for visible / occluded and static / moved objects, and eta of
    manipulated vs background Gaussians.
    """
    mem = rollout.get(("next", "memory"))
    pose = rollout.get(("next", "privileged", "object_pose"))
    seg = rollout.get(("next", "privileged", "segmentation"))
    b, t = rollout.batch_size[:2]
    k = pose.shape[-2]
    moved_ever = (pose[..., :3] - pose[:, :1, :, :3]).norm(dim=-1).amax(1) > moved_threshold  # [B,K]
    buckets = {name: [] for name in ("visible", "occluded", "static", "moved")}
    for step in range(t):
        err, count = memory_position_error(mem[:, step], pose[:, step])
        seen = body_visible(seg[:, step], k)
        has = count > 0
        moved_now = (pose[:, step, :, :3] - pose[:, 0, :, :3]).norm(dim=-1) > moved_threshold
        for name, sel in (("visible", seen), ("occluded", ~seen), ("static", ~moved_now), ("moved", moved_now)):
            buckets[name].append(err[has & sel])
    eta_m, eta_b = eta_by_body(rollout.get(("uma", "eta"))[:, -1], mem[:, -1], moved_ever)
    out = {
        "size": mem.get("valid").sum(-1).float().mean(0).tolist(),
        "inserted": rollout.get(("uma", "inserted")).float().mean(0).tolist(),
        "pruned": rollout.get(("uma", "pruned")).float().mean(0).tolist(),
        "eta_manipulated": float(eta_m),
        "eta_background": float(eta_b),
    }
    for name, values in buckets.items():
        v = torch.cat(values) if values else torch.zeros(0)
        out[f"error_cm_{name}"] = float(v.mean()) if v.numel() else float("nan")
    return out


def token_bodies(group: torch.Tensor, body: torch.Tensor, n: int, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Which body each observation token stands for: group [B, M] (each live Gaussian's token, -1
    none), body [B, M] (its label: -1 robot, 0 background, k body k) and optional valid [B, M] ->
    [B, n] int64, the commonest label among the token's Gaussians (ties: the lowest; -2 where the
    token holds none)."""
    labels = int(body.max().clamp(min=0)) + 2 if body.numel() else 2  # robot, background, bodies 1..K
    use = (group >= 0) & (body >= -1) & (True if valid is None else valid.bool())
    flat = group.long().clamp(min=0) * labels + (body.long() + 1).clamp(0, labels - 1)
    counts = torch.zeros(group.shape[0], n * labels, device=group.device)
    counts = counts.scatter_add_(1, flat * use, use.float()).view(-1, n, labels)
    return torch.where(counts.sum(-1) > 0, counts.argmax(-1) - 1, torch.full(counts.shape[:2], -2, dtype=torch.long, device=group.device))

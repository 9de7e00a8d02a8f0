"""Memory losses of the paper's objective L = L_action + l_c L_complete + l_t L_temporal + l_u L_update.

The action (diffusion) and completion (BCE) terms live with their heads
(``gm_rl.modules.action_head``). The two memory terms read the privileged labels that follow each
memory Gaussian (``("memory","label", ...)``, DESIGN section 4), so only training computes them:

- ``update_loss``: "supervises memory positions against ground truth with task-relevance
  weighting": the distance between each labelled Gaussian and where its body's current pose puts
  it, weighted ``relevance`` for bodies that move in the episode (the task-relevant ones), 1 for
  static bodies and the background; robot Gaussians (body -1) carry no target.
- ``temporal_loss``: "coherent memory for static objects via stop-gradient consistency": a
  static body's Gaussians should stay where the previous memory had them, ||mu_t - sg(mu_{t-1})||^2.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from gm_rl.metrics import body_frame


def weighted_mean(err: torch.Tensor, weight: torch.Tensor, parts: bool = False):
    """sum(weight * err) / sum(weight) (the denominator clamped at 1), or with ``parts`` the pair
    (numerator, denominator): data-parallel training divides each rank's numerator by the
    denominator summed over ranks, so the gradient equals one process's on the whole batch."""
    weight = weight.to(err.dtype)
    num, den = (weight * err).sum(), weight.sum()
    return (num, den) if parts else num / den.clamp(min=1.0)


def update_loss(memory: TensorDictBase, object_pose: torch.Tensor, moved: torch.Tensor, relevance: float = 5.0,
                parts: bool = False):
    """memory [B] of [B,N,...] with labels; object_pose [B,K,7]; moved bool [B,K] (body k+1 moves in
    the episode). Returns the weighted mean distance in metres (a scalar; 0 with no labelled slot),
    or its (numerator, denominator) with ``parts``."""
    body = memory.get(("label", "body_id"))
    target = body_frame(memory.get(("label", "body_coords")), body, object_pose, inverse=False)
    dist = (memory.get("mean") - target).norm(dim=-1)
    k = object_pose.shape[1]
    is_moved = moved.gather(1, (body - 1).clamp(0, max(k - 1, 0))) & (body >= 1) if k else torch.zeros_like(body, dtype=torch.bool)
    weight = torch.where(is_moved, torch.full_like(dist, relevance), torch.ones_like(dist))
    weight = weight * (memory.get("valid") & (body >= 0)).to(dist.dtype)
    return weighted_mean(dist, weight, parts)


def temporal_loss(new: TensorDictBase, old: TensorDictBase, static_body: torch.Tensor, parts: bool = False):
    """Stop-gradient consistency of static bodies' Gaussians between two memories [B] of [B,N,...].

    static_body: bool [B, K+1], index 0 = background, k = object k (1-based); a slot counts when it
    was valid in ``old``, still holds the same Gaussian (same ``t_created``) and its body is static.
    """
    body = new.get(("label", "body_id"))
    same = old.get("valid") & new.get("valid") & (new.get("t_created") == old.get("t_created"))
    static = static_body.gather(1, body.clamp(min=0)) & (body >= 0)
    err = (new.get("mean") - old.get("mean").detach()).pow(2).sum(-1)
    return weighted_mean(err, same & static, parts)


def moved_bodies(object_pose: torch.Tensor, threshold: float = 0.02) -> torch.Tensor:
    """Which bodies move in an episode: object_pose [T,K,7] -> bool [K] (max displacement > threshold m)."""
    disp = (object_pose[..., :3] - object_pose[:1, :, :3]).norm(dim=-1)
    return disp.amax(0) > threshold


def static_bodies(pose_now: torch.Tensor, pose_before: torch.Tensor, tol: float = 1e-3) -> torch.Tensor:
    """bool [B, K+1]: background (index 0, always static) and the objects that did not move this step."""
    still = (pose_now[..., :3] - pose_before[..., :3]).norm(dim=-1) < tol
    return torch.cat([torch.ones_like(still[..., :1]), still], -1)

"""Memory losses of the paper's objective L = L_action + l_c L_complete + l_t L_temporal + l_u L_update.

The action (diffusion) and completion (BCE) terms live with their heads
(``gm_rl.modules.action_head``). The two memory terms read the privileged labels that follow each
memory Gaussian (``("memory","label", ...)``, DESIGN section 4), so only training computes them:

- ``update_loss``: "supervises memory positions against ground truth with task-relevance
  weighting": the distance between each labelled Gaussian and where its body's current pose puts
  it, weighted ``relevance`` for bodies that move in the episode (the task-relevant ones), 1 for
  static bodies and the background; robot Gaussians (body -1) carry no target.
- ``proposal_loss`` (beyond the paper, ``lambda_propose``): L_update on the write's proposal, where
  each memory Gaussian would be at eta = 1, for the bodies the observation sees. It trains the
  matching whatever eta is (see its docstring).
- ``existence_loss`` (beyond the paper, ``lambda_exist``): a memory Gaussian should exist when it
  is still where its body is (keep what is right, prune what is stale).
- ``temporal_loss``: "coherent memory for static objects via stop-gradient consistency": a
  static body's Gaussians should stay where the previous memory had them, ||mu_t - sg(mu_{t-1})||^2.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from gm_rl.metrics import body_frame, token_bodies
from gm_rl.memory.ops import token_share


def weighted_mean(err: torch.Tensor, weight: torch.Tensor, parts: bool = False):
    """sum(weight * err) / sum(weight) (the denominator clamped at 1), or with ``parts`` the pair
    (numerator, denominator): data-parallel training divides each rank's numerator by the
    denominator summed over ranks, so the gradient equals one process's on the whole batch."""
    weight = weight.to(err.dtype)
    num, den = (weight * err).sum(), weight.sum()
    return (num, den) if parts else num / den.clamp(min=1.0)


def update_loss(memory: TensorDictBase, object_pose: torch.Tensor, moved: torch.Tensor, relevance: float = 5.0,
                parts: bool = False, mask: torch.Tensor | None = None):
    """memory [B] of [B,N,...] with labels; object_pose [B,K,7]; moved bool [B,K] (body k+1 moves in
    the episode); mask: optional bool [B,N], the slots that count (default: every labelled one).
    Returns the weighted mean distance in metres (a scalar; 0 with no labelled slot), or its
    (numerator, denominator) with ``parts``."""
    body = memory.get(("label", "body_id"))
    target = body_frame(memory.get(("label", "body_coords")), body, object_pose, inverse=False)
    dist = (memory.get("mean") - target).norm(dim=-1)
    k = object_pose.shape[1]
    is_moved = moved.gather(1, (body - 1).clamp(0, max(k - 1, 0))) & (body >= 1) if k else torch.zeros_like(body, dtype=torch.bool)
    weight = torch.where(is_moved, torch.full_like(dist, relevance), torch.ones_like(dist))
    keep = memory.get("valid") & (body >= 0)
    weight = weight * (keep if mask is None else keep & mask).to(dist.dtype)
    return weighted_mean(dist, weight, parts)


def seen_bodies(body_id: torch.Tensor, group: torch.Tensor, num_bodies: int) -> torch.Tensor:
    """Which bodies the observation sees: live labels body_id [B,M] (-1 robot, 0 background, k object k)
    and tokens group [B,M] (-1: dropped) -> bool [B, num_bodies + 1], index 0 the background."""
    seen = torch.zeros(body_id.shape[0], num_bodies + 2, dtype=torch.bool, device=body_id.device)
    index = torch.where(group >= 0, body_id + 1, torch.zeros_like(body_id)).clamp(0, num_bodies + 1)
    seen.scatter_(1, index, torch.ones_like(index, dtype=torch.bool))
    return seen[:, 1:]  # column 0 collected the robot and the dropped Gaussians


def proposal_loss(memory: TensorDictBase, displacement: torch.Tensor, object_pose: torch.Tensor, moved: torch.Tensor,
                  seen: torch.Tensor, relevance: float = 5.0, parts: bool = False):
    """L_update on the write's proposal (beyond the paper): each memory Gaussian moved by its full step,
    mean + d (eta = 1), against where its body is now, for the bodies the observation sees.

    Why: eta multiplies the step, so L_update's gradient reaches the matching (A_match, through d)
    only as much as eta is open, and in every fitted run eta closed within a few iterations, before
    the matching had learnt which token is which body (``docs/MEMORY_BEHAVIOUR.md`` section 3).
    With the proposal trained on its own, the gate is left the choice the paper describes: trust the
    observation where it is right and differs from the memory (a moved body), preserve elsewhere.
    Bodies out of sight have no right proposal (nothing observed to move them to) and carry no weight.

    memory [B] of [B,N,...] with labels (the memory *before* the write); displacement [B,N,3] metres;
    object_pose [B,K,7]; moved bool [B,K]; seen bool [B,K+1] (``seen_bodies``) -> scalar (or parts).
    """
    body = memory.get(("label", "body_id"))
    proposal = memory.clone(False)
    proposal.set("mean", memory.get("mean") + displacement)
    k = object_pose.shape[1]
    in_view = seen.gather(1, body.clamp(0, k)) & (body >= 0)
    return update_loss(proposal, object_pose, moved, relevance, parts=parts, mask=in_view)


def existence_loss(memory: TensorDictBase, object_pose: torch.Tensor, step: torch.Tensor | None = None,
                   radius: float = 0.05, parts: bool = False):
    """BCE of each labelled memory Gaussian's existence e_k against whether it is still where its body
    is: 1 when its body's current pose puts it within ``radius`` of its mean, else 0 (a stale copy of
    a body that moved). Beyond the paper: L_update only scores the Gaussians the memory holds, so
    losing a body (pruned, or overwritten at the cap) costs it nothing; this term also rewards
    keeping what is right, e.g. a cube hidden under a lid. Robot Gaussians (body -1) carry no label.

    memory [B] of [B,N,...] with labels; object_pose [B,K,7]; step: optional int64 [B] (or [B,1]), the
    current step: Gaussians inserted at it are left out (they sit on their body by construction, and
    their existence is the insertion decision, which ``insertion_loss`` supervises) -> scalar (or
    (numerator, denominator)).
    """
    body = memory.get(("label", "body_id"))
    target = body_frame(memory.get(("label", "body_coords")), body, object_pose, inverse=False)
    right = ((memory.get("mean") - target).norm(dim=-1) < radius).to(memory.get("existence").dtype)
    err = torch.nn.functional.binary_cross_entropy(memory.get("existence").clamp(1e-5, 1 - 1e-5), right, reduction="none")
    weight = memory.get("valid") & (body >= 0)
    if step is not None:
        weight = weight & (memory.get("t_created") != step.reshape(-1, 1))
    return weighted_mean(err, weight, parts)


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


def insertion_labels(group: torch.Tensor, body_id: torch.Tensor, live_mean: torch.Tensor, obs_mask: torch.Tensor,
                     memory: TensorDictBase, radius: float = 0.05, min_covered: float = 0.5, robot: bool = False,
                     by_gaussians: bool = False, balanced: bool = False):
    """Which observation tokens the write should insert: those whose surface the memory does not hold
    where it is seen now.

    group [B,M] live Gaussians' token (-1: dropped); body_id [B,M] their body (-1 robot, 0 background,
    k object k); live_mean [B,M,3] metres world; obs_mask [B,N_o]; memory [B] with labels ->
    (label [B,N_o] float, weight [B,N_o] bool). A live Gaussian is *covered* when a valid memory
    Gaussian of its body lies within ``radius``; a token is new (1) when less than ``min_covered`` of
    its Gaussians are. Per Gaussian rather than per centroid, so that an extended body seen in part
    (the table under the arm) is not new each step while its memory copy is where it is, and a body
    that moved away from its copy is new where it now is (the stale copy is for existence to prune).
    Tokens whose majority is the robot carry no label (the arm moves every step: its memory copy is
    always stale); ``robot=True`` (``PolicyConfig.insert_robot_label``) labels them 0 instead: the arm's
    state is in the proprio, and left unlabelled the head kept inserting it, a third of the memory
    (session 15: a fitted writer inserted about 250 Gaussians a step and filled 1,024 slots in 3 steps).
    With ``by_gaussians`` the weight is each labelled token's number of live Gaussians (float), so the
    loss counts what a wrong decision writes into the memory (``PolicyConfig.insert_weight="gaussian"``):
    with one weight per token, the table (one token, about 60% of the live Gaussians) was re-inserted
    at every step and filled the memory (session 40, ``recipes/memory_trace.py``). ``balanced``
    (``insert_weight="balanced"``) also weights by live Gaussians and then scales each step's label-1
    tokens up so that they weigh as much in all as its label-0 ones: weighted by Gaussians alone, the
    few small new tokens (the cube set down) weighed too little to be inserted (session 40).
    """
    n = obs_mask.shape[1]
    token_body = token_bodies(group, body_id, n)  # [B,N_o]
    mem_body, valid = memory.get(("label", "body_id")), memory.get("valid")
    near = torch.cdist(live_mean.to(memory.get("mean").dtype), memory.get("mean")) < radius  # [B,M,N]
    same = (body_id.unsqueeze(-1) == mem_body.unsqueeze(1)) & valid.unsqueeze(1)
    held, size = token_share(group, (near & same).any(-1), n)  # [B,N_o] covered Gaussians, all of them
    label = (held < min_covered * size).to(live_mean.dtype)
    if robot:
        label = label.masked_fill(token_body == -1, 0.0)
    weight = obs_mask.bool() & ((token_body >= 0) | robot) & (size > 0)
    if not (by_gaussians or balanced):
        return label, weight
    weight = weight * size
    if balanced:  # each step's tokens to insert weigh as much in all as those not to
        pos, neg = (weight * label).sum(-1, keepdim=True), (weight * (1 - label)).sum(-1, keepdim=True)
        scale = torch.where((pos > 0) & (neg > 0), neg / pos.clamp(min=1e-6), torch.ones_like(pos))
        weight = weight * torch.where(label.bool(), scale, torch.ones_like(scale))
    return label, weight


def insertion_loss(p_new: torch.Tensor, label: torch.Tensor, weight: torch.Tensor, parts: bool = False):
    """BCE of the insertion probabilities p_new [B,N_o] against ``insertion_labels``."""
    err = torch.nn.functional.binary_cross_entropy(p_new.clamp(1e-5, 1 - 1e-5), label.to(p_new.dtype), reduction="none")
    return weighted_mean(err, weight, parts)


def moved_bodies(object_pose: torch.Tensor, threshold: float = 0.02) -> torch.Tensor:
    """Which bodies move in an episode: object_pose [T,K,7] -> bool [K] (max displacement > threshold m)."""
    disp = (object_pose[..., :3] - object_pose[:1, :, :3]).norm(dim=-1)
    return disp.amax(0) > threshold


def static_bodies(pose_now: torch.Tensor, pose_before: torch.Tensor, tol: float = 1e-3) -> torch.Tensor:
    """bool [B, K+1]: background (index 0, always static) and the objects that did not move this step."""
    still = (pose_now[..., :3] - pose_before[..., :3]).norm(dim=-1) < tol
    return torch.cat([torch.ones_like(still[..., :1]), still], -1)

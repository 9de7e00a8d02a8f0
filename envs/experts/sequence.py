"""Scripted expert of ``GM-Sequence-v1``: pick-and-place, push and stack from privileged state.

Reads only ``("privileged", ...)``: ``tcp_pose`` [B,7], ``subtask_kind`` [B,1] (0 pick-place,
1 push, 2 stack, -1 complete), ``target_pose`` [B,7], ``goal_pos`` [B,3] (live: for a stack it is
4 cm above the base cube's current centre) and ``is_grasped`` [B,1].

``push`` below is a new general, stateless primitive (candidate for ``primitives.py``): the TCP,
gripper closed and pointing down, goes above a point behind the object on the line from the goal
through the object, descends to push height, and advances along that line, re-aiming every step.
"""
from __future__ import annotations

import math

import torch

from gm_rl.envs.experts.base import ScriptedExpert, register_expert
from gm_rl.envs.experts.primitives import CLOSED, OPEN, action, grasp_yaw, move_to, orient_down, pick_place, yaw_of

PUSH, STACK = 1, 2
SAFE_Z = 0.11  # TCP height that clears a two-cube stack (top at 0.08 m)
ROT_DEADBAND = 0.3  # action units (0.03 rad)


def push(
    tcp_pose: torch.Tensor,
    obj_pose: torch.Tensor,
    goal_pos: torch.Tensor,
    *,
    half_size: float = 0.02,
    push_height: float = 0.018,
    standoff: float = 0.05,
    hover: float = 0.12,
    step: float = 0.01,
    lateral_tolerance: float = 0.02,
) -> torch.Tensor:
    """One step of a stateless planar push of a box-like object towards ``goal_pos`` (xy).

    Args:
        tcp_pose: [B, 7] TCP (p, q wxyz). obj_pose: [B, 7] object centre pose. goal_pos: [B, 3].
        half_size: object half extent along the push; standoff: TCP distance behind the object's
            centre before pushing; push_height: TCP height while pushing; step: advance per step (m).

    Phases, chosen from the geometry: push (TCP low, behind the object and on the goal line:
    advance along the line, correcting the lateral offset); rise (below hover height and not above
    the pre-push point: go straight up); approach (above the pre-push point, then descend onto it).
    """
    tcp, obj = tcp_pose[..., :3], obj_pose[..., :3]
    e = (goal_pos - obj)[..., :2]
    dist = e.norm(dim=-1, keepdim=True)
    d = e / dist.clamp(min=1e-6)
    nrm = torch.stack([-d[..., 1], d[..., 0]], -1)
    rel = (tcp - obj)[..., :2]
    along = (rel * d).sum(-1)
    lateral = (rel * nrm).sum(-1)
    low = tcp[..., 2] < push_height + 0.02
    col = lambda m: m.unsqueeze(-1)  # noqa: E731

    in_line = low & (lateral.abs() < lateral_tolerance) & (along < -half_size) & (along > -(standoff + 0.04))
    z = lambda xy, h: torch.cat([xy, torch.full_like(xy[..., :1], h)], -1)  # noqa: E731
    # push: advance along the line through the object, pulling the lateral offset back to zero
    advance = d * dist.clamp(max=step) - nrm * lateral.unsqueeze(-1)
    push_target = z(tcp[..., :2] + advance, push_height)
    # approach: above the pre-push point, then down onto it
    pre = obj[..., :2] - d * standoff
    below_hover = tcp[..., 2] < hover - 0.015
    over_pre = (tcp[..., :2] - pre).norm(dim=-1) < torch.where(below_hover, 0.015, 0.008)
    approach_target = torch.where(col(over_pre), z(pre, push_height), z(pre, hover))
    # rise: below hover height and not above the pre-push point: go straight up first, so the
    # closed fingers never sweep through cubes (or a stack just built) on the way
    rise_target = torch.cat([tcp[..., :2], torch.full_like(tcp[..., :1], hover)], -1)
    rise = ~in_line & below_hover & ~over_pre
    target = torch.where(col(in_line), push_target, torch.where(col(rise), rise_target, approach_target))

    # fingers side by side across the push line; of the two equivalent headings the one nearest
    # the neutral yaw 0 (keeps the wrist away from its joint limits)
    neutral = torch.tensor([1.0, 0.0, 0.0, 0.0], device=tcp.device).expand_as(tcp_pose[..., 3:])
    yaw = grasp_yaw(neutral, torch.atan2(d[..., 1], d[..., 0]), symmetry=math.pi)
    rot = orient_down(tcp_pose[..., 3:], yaw)
    # open while rising (a cube just released between the fingers must not be caught), else closed
    # and no turning while rising (a wrist near its limit makes the IK fail and the arm freeze)
    rot = torch.where(col(rise), torch.zeros_like(rot), rot)
    return action(move_to(tcp, target), rot, torch.where(rise, OPEN, CLOSED))


@register_expert("GM-Sequence-v1")
class SequenceExpert(ScriptedExpert):
    """Per step: the current sub-task's skill on its target cube and goal (all from privileged keys)."""

    in_keys = [
        ("privileged", "tcp_pose"),
        ("privileged", "subtask_kind"),
        ("privileged", "target_pose"),
        ("privileged", "goal_pos"),
        ("privileged", "is_grasped"),
    ]

    def act(self, td):
        tcp = td.get(("privileged", "tcp_pose")).float()
        kind = td.get(("privileged", "subtask_kind")).reshape(-1)
        obj = td.get(("privileged", "target_pose")).float()
        goal = td.get(("privileged", "goal_pos")).float().clone()
        grasped = td.get(("privileged", "is_grasped")).reshape(-1).bool()
        stack = (kind == STACK).unsqueeze(-1)
        goal = torch.where(stack, goal + torch.tensor([0.0, 0.0, 0.004]), goal)  # release just above the base
        pp = pick_place(tcp, obj, goal, grasped)
        # yaw: the cube's 90-degree-symmetric heading nearest to the robot's neutral yaw 0 (not to
        # the current one, which drifts the wrist towards its joint limit over many sub-tasks),
        # and no yaw change while carrying (the held cube turns with the hand: chasing its yaw
        # spins the wrist into its limit, where the IK fails and the arm freezes)
        q = tcp[..., 3:]
        neutral = grasp_yaw(torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand_as(q), yaw_of(obj[..., 3:]))
        yaw = torch.where(grasped, yaw_of(q), neutral)
        pp = torch.cat([pp[..., :3], orient_down(q, yaw), pp[..., 6:]], -1)
        # clearance: not holding the cube, low and not above it yet -> straight up first, open and
        # without turning (the fingers may still surround a cube just released, e.g. on a stack)
        away = (tcp[..., :2] - obj[..., :2]).norm(dim=-1) > 0.03
        climb = (~grasped & away & (tcp[..., 2] < SAFE_Z)).unsqueeze(-1)
        up = action(move_to(tcp[..., :3], tcp[..., :3] + torch.tensor([0.0, 0.0, 0.05])), torch.zeros_like(tcp[..., :3]), 1.0)
        pp = torch.where(climb, up, pp)
        ps = push(tcp, obj, goal)
        out = torch.where((kind == PUSH).unsqueeze(-1), ps, pp)
        # deadband on small rotations: on the CPU sim the IK (pinocchio, 100 iterations) was seen to
        # fail on every step of a translation + tiny rotation target, freezing the arm in place
        rot = out[..., 3:6]
        out = torch.cat([out[..., :3], torch.where(rot.norm(dim=-1, keepdim=True) < ROT_DEADBAND, 0.0, rot), out[..., 6:]], -1)
        idle = action(torch.zeros_like(tcp[..., :3]), torch.zeros_like(tcp[..., :3]), 1.0)
        return torch.where((kind < 0).unsqueeze(-1), idle, out)

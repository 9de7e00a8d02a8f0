"""Waypoint primitives for scripted experts in ``pd_ee_delta_pose`` (pure batched tensor functions).

Action layout: ``[dx, dy, dz, rx, ry, rz, g]`` in [-1, 1]; position +-0.1 m and rotation +-0.1 rad
per step relative to the current TCP (rotation about root-aligned axes, sign corrected by
``gm_rl.envs.controller``); ``g`` = +1 open, -1 closed. All inputs are world-frame tensors with
leading batch dims [B]; quaternions are wxyz.

The pick-and-place controller is *stateless*: its phase is read off the privileged state (TCP
pose, object pose, grasp flag), so it resumes correctly after any perturbation and needs no
per-episode memory. Adapted from the waypoint expert measured in DESIGN section 6.
"""
from __future__ import annotations

import math

import torch

from gm_rl.memory.ops import quat_to_rotmat

POS_SCALE = 0.1  # metres per unit action
ROT_SCALE = 0.1  # radians per unit action
OPEN, CLOSED = 1.0, -1.0
HOVER = 0.10  # metres above the grasp / place point while travelling
CARRY_GAIN, CARRY_CLIMB = 1.0, 0.06  # pick_place(funnel=True): the carry's funnel (see funnel_target)


def matrix_log(rot: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] -> axis-angle vectors [..., 3] (angle in [0, pi])."""
    cos = ((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    angle = torch.acos(cos)
    skew = torch.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]], -1)
    sin = torch.sin(angle)
    small = sin.abs() < 1e-4
    axis = skew / (2 * torch.where(small, torch.ones_like(sin), sin)).unsqueeze(-1)
    # near pi the skew part vanishes: take the axis from the symmetric part instead
    sym_axis = torch.sqrt(((rot.diagonal(dim1=-2, dim2=-1) + 1) / 2).clamp(min=0))
    sym_axis = sym_axis * torch.where(skew >= 0, 1.0, -1.0)
    axis = torch.where((small & (angle > 3.0)).unsqueeze(-1), sym_axis, axis)
    return torch.where(small.unsqueeze(-1) & (angle < 1.0).unsqueeze(-1), 0.5 * skew, axis * angle.unsqueeze(-1))


def yaw_of(q: torch.Tensor) -> torch.Tensor:
    """Heading (rotation about world z) of the x axis of frames ``q`` [..., 4] wxyz -> [...] rad."""
    rot = quat_to_rotmat(q)
    return torch.atan2(rot[..., 1, 0], rot[..., 0, 0])


def rot_z(yaw: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*yaw.shape, 3, 3)


DOWN = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # TCP pointing down (Rx(pi)), yaw 0


def grasp_yaw(tcp_quat: torch.Tensor, object_yaw: torch.Tensor, symmetry: float = math.pi / 2) -> torch.Tensor:
    """The gripper yaw closest to the current one that aligns with an object symmetric under ``symmetry``."""
    current = yaw_of(tcp_quat)
    delta = torch.remainder(object_yaw - current + symmetry / 2, symmetry) - symmetry / 2
    return current + delta


def move_to(tcp_pos: torch.Tensor, target: torch.Tensor, gain: float = 1.0) -> torch.Tensor:
    """Position action [..., 3] that heads for ``target`` (saturating at 0.1 m per step)."""
    return ((target - tcp_pos) * gain / POS_SCALE).clamp(-1.0, 1.0)


def orient_down(tcp_quat: torch.Tensor, yaw: torch.Tensor, gain: float = 1.0) -> torch.Tensor:
    """Rotation action [..., 3] that turns the TCP to point down with heading ``yaw``."""
    current = quat_to_rotmat(tcp_quat)
    desired = rot_z(yaw) @ DOWN.to(tcp_quat)
    error = matrix_log(desired @ current.transpose(-1, -2))  # world-frame rotation still to do
    return (error * gain / ROT_SCALE).clamp(-1.0, 1.0)


def funnel_target(pos: torch.Tensor, point: torch.Tensor, *, top: float = HOVER, gain: float = 2.0,
                  dead_zone: float = 0.005, climb: float = 0.03) -> torch.Tensor:
    """Where ``pos`` [..., 3] should head to reach ``point`` [..., 3] from above, as a *continuous*
    function of the state (the descent funnel).

    The allowed height above ``point`` grows with the xy offset, ``h = clamp(gain * (|dxy| -
    dead_zone), 0, top)``, so the approach descends while it closes in and lands on the point when
    aligned. Below the funnel's surface, xy motion fades out over ``climb`` metres of deficit, so a
    low gripper rises before it sweeps sideways. Why: a waypoint expert switches from "hover" to
    "descend" on a millimetre threshold; a policy that estimates the offset to ~1 cm averages the
    two labels into "stay" and stalls. A continuous label has no such edge to average across.
    """
    off = (point - pos)[..., :2].norm(dim=-1, keepdim=True)
    height = (gain * (off - dead_zone)).clamp(0.0, top)
    target = point.clone()
    target[..., 2:] = point[..., 2:] + height
    deficit = target[..., 2:] - pos[..., 2:]
    xy_scale = (1.0 - deficit / climb).clamp(0.0, 1.0)
    target[..., :2] = pos[..., :2] + (point[..., :2] - pos[..., :2]) * xy_scale
    return target


def action(dpos: torch.Tensor, drot: torch.Tensor, gripper: torch.Tensor | float) -> torch.Tensor:
    """Assemble ``[dpos, drot, g]`` -> [..., 7]."""
    g = torch.as_tensor(gripper, dtype=dpos.dtype, device=dpos.device).expand(dpos.shape[:-1]).unsqueeze(-1)
    return torch.cat([dpos, drot, g], -1)


def pick_place(
    tcp_pose: torch.Tensor,
    obj_pose: torch.Tensor,
    goal_pos: torch.Tensor,
    grasped: torch.Tensor,
    *,
    grasp_height: float = 0.0,
    place_tolerance: float = 0.012,
    align_tolerance: float = 0.008,
    funnel: bool = False,
) -> torch.Tensor:
    """One step of a stateless pick-and-place of a box-like object.

    Args:
        tcp_pose: [B, 7] TCP (p, q wxyz). obj_pose: [B, 7] object centre pose.
        goal_pos: [B, 3] where the object's centre should end up.
        grasped: [B] bool, the simulator's grasp flag for this object.
        grasp_height: grasp point above the object's centre (m).

    Phases, chosen from the state: carry (grasped: lift, travel above the goal, lower, release);
    retreat (released at the goal: rise with the gripper open); approach (hover above the
    object, aligned in yaw); descend; close. ``funnel=True`` replaces the hover/descend waypoints
    of the approach and the carry by :func:`funnel_target` (the position label is then continuous
    in the state; only the gripper and the grasp flag still switch).
    """
    tcp, obj = tcp_pose[..., :3], obj_pose[..., :3]
    up = torch.tensor([0.0, 0.0, 1.0], device=tcp.device)
    grasp_point = obj + grasp_height * up
    yaw = grasp_yaw(tcp_pose[..., 3:], yaw_of(obj_pose[..., 3:]))
    rot = orient_down(tcp_pose[..., 3:], yaw)
    grasped = grasped.bool().reshape(tcp.shape[:-1])
    col = lambda m: m.unsqueeze(-1)  # noqa: E731  [B] mask -> [B, 1]

    # carry: rise to hover height, travel above the goal, lower, release
    at_goal = (obj - goal_pos).norm(dim=-1) < place_tolerance
    if funnel:
        # a shallower funnel for the held object than for the approach: with the approach's (gain 2,
        # 3 cm climb) a 1 cm error in the goal offset flipped "rise" and "descend towards the goal"
        # above the bin, the policy averaged them and stalled (docs/RESULTS.md, session 6)
        carry_target = tcp + funnel_target(obj, goal_pos, gain=CARRY_GAIN, climb=CARRY_CLIMB) - obj
    else:
        hover_goal = goal_pos + HOVER * up
        far_from_goal = (goal_pos - obj)[..., :2].norm(dim=-1) > 0.015
        too_low = (hover_goal - obj)[..., 2] > 0.02
        rise = tcp + (hover_goal - obj) * up
        carry_target = torch.where(
            col(far_from_goal), torch.where(col(too_low), rise, tcp + hover_goal - obj), tcp + goal_pos - obj
        )
    carry = action(move_to(tcp, carry_target), rot, torch.where(at_goal, OPEN, CLOSED))

    # retreat: released at the goal, rise with the gripper open
    retreat = action(move_to(tcp, tcp + HOVER * up), torch.zeros_like(rot), OPEN)

    # approach: hover above the grasp point aligned in yaw, descend, close
    offset_xy = (grasp_point - tcp)[..., :2].norm(dim=-1)
    height = (tcp - grasp_point)[..., 2]
    aligned = offset_xy < torch.where(height < HOVER / 2, 2 * align_tolerance, align_tolerance)
    if funnel:
        approach_target = funnel_target(tcp, grasp_point)
    else:
        hover_obj = grasp_point + HOVER * up
        lift_first = (height < HOVER / 2) & (offset_xy > 0.03)
        approach_target = torch.where(
            col(aligned), grasp_point, torch.where(col(lift_first), tcp + (hover_obj - tcp) * up, hover_obj)
        )
    approach = action(move_to(tcp, approach_target), rot, torch.where(aligned & (height < 0.01), CLOSED, OPEN))

    out = torch.where(col(grasped), carry, approach)
    return torch.where(col(at_goal & ~grasped), retreat, out)

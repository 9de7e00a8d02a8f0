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
CARRY_ROT_DEADBAND = 1.0  # while holding a cube (0.1 rad)


def push(
    tcp_pose: torch.Tensor,
    obj_pose: torch.Tensor,
    goal_pos: torch.Tensor,
    gripper_open: torch.Tensor | None = None,
    *,
    half_size: float = 0.02,
    push_height: float = 0.018,
    standoff: float = 0.05,
    hover: float = 0.12,
    low_hover: float = 0.07,
    step: float = 0.025,
    slow_down: float = 0.04,
    lateral_tolerance: float = 0.03,
) -> torch.Tensor:
    """One step of a stateless planar push of a box-like object towards ``goal_pos`` (xy).

    Args:
        tcp_pose: [B, 7] TCP (p, q wxyz). obj_pose: [B, 7] object centre pose. goal_pos: [B, 3].
        gripper_open: [B] bool, whether the fingers are open now (they stay as they are while
            rising: open fingers may surround a cube just released, closed fingers next to the
            pushed cube would flick it away if they opened). None: treated as closed.
        half_size: object half extent along the push; standoff: TCP distance behind the object's
            centre before pushing; push_height: TCP height while pushing; step: commanded advance
            per step (m; the arm covers about 40% of it), reduced within ``slow_down`` of the goal.

    Phases, chosen from the geometry: push (TCP low, behind the object and near the goal line:
    advance along the line through the object, pulling the lateral offset back to zero, slower
    while the offset is large and near the goal); rise (low and not above the pre-push point: go
    straight up, only to ``low_hover`` when the pre-push point is near: lone cubes are 4 cm tall);
    approach (above the pre-push point, then descend onto it).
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
    # push: advance along the line through the object, pulling the lateral offset back to zero;
    # slower with a large offset (the cube turns off the line) and near the goal (no overshoot)
    speed = step * (1 - 0.6 * (lateral.abs() / lateral_tolerance).clamp(max=1)).unsqueeze(-1)
    speed = torch.minimum(speed, step * 0.3 + (step * 0.7) * (dist / slow_down).clamp(max=1))
    advance = d * torch.minimum(dist, speed) - nrm * lateral.unsqueeze(-1)
    push_target = z(tcp[..., :2] + advance, push_height)
    # approach: above the pre-push point, then down onto it
    pre = obj[..., :2] - d * standoff
    to_pre = (tcp[..., :2] - pre).norm(dim=-1)
    near = to_pre < 0.1
    height = torch.where(near, low_hover, hover)
    below_hover = tcp[..., 2] < height - 0.015
    over_pre = to_pre < torch.where(tcp[..., 2] < low_hover - 0.015, 0.015, 0.008)
    approach_target = torch.where(col(over_pre), z(pre, push_height), torch.cat([pre, col(height)], -1))
    # rise: below hover height and not above the pre-push point: go straight up first, so the
    # fingers never sweep through cubes (or a stack just built) on the way
    rise_target = torch.cat([tcp[..., :2], col(height)], -1)
    rise = ~in_line & below_hover & ~over_pre
    target = torch.where(col(in_line), push_target, torch.where(col(rise), rise_target, approach_target))

    # fingers side by side across the push line; of the two equivalent headings the one nearest
    # the neutral yaw 0 (keeps the wrist away from its joint limits)
    neutral = torch.tensor([1.0, 0.0, 0.0, 0.0], device=tcp.device).expand_as(tcp_pose[..., 3:])
    yaw = grasp_yaw(neutral, torch.atan2(d[..., 1], d[..., 0]), symmetry=math.pi)
    rot = orient_down(tcp_pose[..., 3:], yaw)
    # no turning while rising (a wrist near its limit makes the IK fail and the arm freeze)
    rot = torch.where(col(rise), torch.zeros_like(rot), rot)
    keep_open = rise & (gripper_open if gripper_open is not None else torch.zeros_like(rise))
    return action(move_to(tcp, target), rot, torch.where(keep_open, OPEN, CLOSED))


@register_expert("GM-Sequence-v1")
class SequenceExpert(ScriptedExpert):
    """Per step: the current sub-task's skill on its target cube and goal (all from privileged keys)."""

    in_keys = [
        ("privileged", "tcp_pose"),
        ("privileged", "subtask_kind"),
        ("privileged", "target_pose"),
        ("privileged", "goal_pos"),
        ("privileged", "is_grasped"),
        ("privileged", "gripper_width"),
        ("privileged", "elapsed_steps"),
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
        over = (tcp[..., :2] - obj[..., :2]).norm(dim=-1) < 0.03
        # near the goal and low: let go, then rise instead of grasping it again. A cube grasped
        # askew sits turned between the fingers; its corner touches down before the centre is
        # within the 1.2 cm the primitive waits for, and the arm then pushed down forever
        # (seen: 400 steps) without releasing
        xy_err = (obj[..., :2] - goal[..., :2]).norm(dim=-1)
        xy_tol = torch.where(kind == STACK, 0.01, 0.015)
        near_goal = (xy_err < xy_tol) & (obj[..., 2] - goal[..., 2] < torch.where(kind == STACK, 0.012, 0.02))
        let_go = grasped & near_goal
        pp = torch.where(let_go.unsqueeze(-1), action(torch.zeros_like(tcp[..., :3]), torch.zeros_like(tcp[..., :3]), OPEN), pp)
        placed = ~grasped & near_goal & ((obj[..., 2] - goal[..., 2]).abs() < 0.01) & over & (tcp[..., 2] < SAFE_Z)
        retreat = action(move_to(tcp[..., :3], tcp[..., :3] + torch.tensor([0.0, 0.0, 0.05])), torch.zeros_like(tcp[..., :3]), OPEN)
        pp = torch.where(placed.unsqueeze(-1), retreat, pp)
        # clearance: not holding the cube, low and not above it yet -> straight up first, open and
        # without turning (the fingers may still surround a cube just released, e.g. on a stack)
        away = (tcp[..., :2] - obj[..., :2]).norm(dim=-1) > 0.03
        climb = (~grasped & away & (tcp[..., 2] < SAFE_Z)).unsqueeze(-1)
        up = action(move_to(tcp[..., :3], tcp[..., :3] + torch.tensor([0.0, 0.0, 0.05])), torch.zeros_like(tcp[..., :3]), 1.0)
        pp = torch.where(climb, up, pp)
        gripper_open = td.get(("privileged", "gripper_width")).reshape(-1) > 0.02
        ps = push(tcp, obj, goal, gripper_open)
        out = torch.where((kind == PUSH).unsqueeze(-1), ps, pp)
        # deadband on small rotations: on the CPU sim the IK (pinocchio, 100 iterations) was seen to
        # fail on every step of a translation + tiny rotation target, freezing the arm in place
        # (also seen while carrying: a held cube tilts the hand a little, and the tilt correction
        # froze the arm for hundreds of steps), so: a wider deadband while carrying, and every
        # fourth step a translation-only action, which lets a stalled arm move on
        rot = out[..., 3:6]
        band = torch.where(grasped, CARRY_ROT_DEADBAND, ROT_DEADBAND).unsqueeze(-1)
        steps = td.get(("privileged", "elapsed_steps")).reshape(-1)
        no_rot = (rot.norm(dim=-1, keepdim=True) < band) | (steps % 4 == 3).unsqueeze(-1)
        out = torch.cat([out[..., :3], torch.where(no_rot, 0.0, rot), out[..., 6:]], -1)
        idle = action(torch.zeros_like(tcp[..., :3]), torch.zeros_like(tcp[..., :3]), 1.0)
        return torch.where((kind < 0).unsqueeze(-1), idle, out)

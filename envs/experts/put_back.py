"""Scripted expert of ``GM-PutBack-v1``: a stateless pick-and-place of the current sub-task's cube.

Every sub-task of the task (move away to a marker, intervening distractor move, put back) is one
pick-and-place; the task writes the current target under ``("privileged", ...)``:
``target_pose`` [B,7], ``goal_pos`` [B,3] (for a put-back the recorded original centre, which only
the privileged state carries) and ``is_grasped`` [B,1].

The approach, grasp and retreat phases are ``primitives.pick_place``. The carry phase is
``carry_place`` below, a variant of pick_place's carry with two fixes that a 2.5 cm put-back
tolerance needs (candidates for ``primitives``):

- pick_place re-aims the gripper yaw at the *grasped* object's yaw every step; the object turns with
  the gripper, so the command never converges and the hand keeps spinning (about 0.02 rad/step)
  while carrying. ``carry_place`` holds the current yaw and only keeps the TCP pointing down.
- pick_place rises vertically whenever the object is more than 1.5 cm (xy) from the goal and low;
  the controller's tracking drift during the descent (about 1 cm near the robot base) flips it
  between "rise" and "descend" forever. ``carry_place`` rises only when more than 3 cm off, corrects
  xy at constant height between 1 and 3 cm, and descends (at most 3 cm per step) within 1 cm.

Revision 2 (``funnel=True``, the default): the approach and the carry follow the continuous descent
funnels of ``primitives.pick_place(funnel=True)`` (``carry_funnel`` below keeps ``carry_place``'s
held yaw), as ``GM-HiddenBin-v1``'s expert has since its session 6. Why: the policy's action prior
mixes exactly those funnels (``gm_rl.modules.action_prior.primitive_actions``), and trained on the
waypoint labels it stalled where they switch: traced closed loop (docs/RESULTS.md, session 25) it hovered
over the cube it had to grasp, and over the marker while ``carry_place`` asked for an xy correction
at constant height, and timed out in the first sub-task in 18 of 30 episodes. ``funnel=False`` keeps
revision 1's waypoints.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from gm_rl.envs.experts.base import ScriptedExpert, register_expert
from gm_rl.envs.experts.primitives import (CARRY_CLIMB, CARRY_GAIN, CLOSED, HOVER, OPEN, action, funnel_target, move_to,
                                           orient_down, pick_place, yaw_of)


def carry_place(
    tcp_pose: torch.Tensor,
    obj_pose: torch.Tensor,
    goal_pos: torch.Tensor,
    *,
    place_tolerance: float = 0.012,
    rise_xy: float = 0.03,
    descend_xy: float = 0.01,
    max_descent: float = 0.3,
) -> torch.Tensor:
    """One carry step for a grasped object ([B,7] poses, goal [B,3]): lift, travel above the goal,
    lower, release at ``place_tolerance``."""
    tcp, obj = tcp_pose[..., :3], obj_pose[..., :3]
    up = torch.tensor([0.0, 0.0, 1.0], device=tcp.device)
    col = lambda m: m.unsqueeze(-1)  # noqa: E731
    hover_goal = goal_pos + HOVER * up
    off = goal_pos - obj
    d_xy = off[..., :2].norm(dim=-1)
    too_low = (hover_goal - obj)[..., 2] > 0.02
    rise = tcp + (hover_goal - obj) * up
    travel = tcp + hover_goal - obj
    flat = off * torch.tensor([1.0, 1.0, 0.0], device=tcp.device)
    correct = tcp + flat
    target = torch.where(
        col(d_xy > rise_xy),
        torch.where(col(too_low), rise, travel),
        torch.where(col(d_xy > descend_xy), correct, tcp + off),
    )
    dpos = move_to(tcp, target)
    dpos = torch.cat([dpos[..., :2], dpos[..., 2:].clamp(min=-max_descent)], -1)
    rot = orient_down(tcp_pose[..., 3:], yaw_of(tcp_pose[..., 3:]))
    at_goal = (obj - goal_pos).norm(dim=-1) < place_tolerance
    return action(dpos, rot, torch.where(at_goal, OPEN, CLOSED))


def carry_funnel(tcp_pose: torch.Tensor, obj_pose: torch.Tensor, goal_pos: torch.Tensor, *,
                 place_tolerance: float = 0.012) -> torch.Tensor:
    """One carry step for a grasped object ([B,7] poses, goal [B,3]) along ``pick_place(funnel=True)``'s
    carry funnel (the TCP moves as the object should head onto the goal from above), the yaw held as
    in ``carry_place``; release within ``place_tolerance`` metres (3D) of the goal."""
    tcp, obj = tcp_pose[..., :3], obj_pose[..., :3]
    target = tcp + funnel_target(obj, goal_pos, gain=CARRY_GAIN, climb=CARRY_CLIMB) - obj
    rot = orient_down(tcp_pose[..., 3:], yaw_of(tcp_pose[..., 3:]))
    at_goal = (obj - goal_pos).norm(dim=-1) < place_tolerance
    return action(move_to(tcp, target), rot, torch.where(at_goal, OPEN, CLOSED))


@register_expert("GM-PutBack-v1")
class PutBackExpert(ScriptedExpert):
    """Pick the target cube and place it at the goal (marker or original position)."""

    in_keys = [
        ("privileged", "tcp_pose"),
        ("privileged", "target_pose"),
        ("privileged", "goal_pos"),
        ("privileged", "is_grasped"),
    ]

    revision = 2  # 2: descent funnels (funnel=True); 1: waypoints

    def __init__(self, goal_offset: torch.Tensor | None = None, funnel: bool = True):
        super().__init__()
        self.funnel = funnel
        self.revision = 2 if funnel else 1
        # for tests: a fixed offset [3] added to put-back goals (a deliberately wrong placement);
        # it reads ("privileged","subtask_kind") (2 = put back)
        self.goal_offset = goal_offset

    def act(self, td: TensorDictBase) -> torch.Tensor:
        tcp = td.get(("privileged", "tcp_pose"))
        obj = td.get(("privileged", "target_pose"))
        goal = td.get(("privileged", "goal_pos"))
        grasped = td.get(("privileged", "is_grasped")).reshape(-1).bool()
        if self.goal_offset is not None:
            put_back = td.get(("privileged", "subtask_kind")).reshape(-1, 1) == 2
            goal = goal + put_back * self.goal_offset.to(goal)
        base = pick_place(tcp, obj, goal, grasped, funnel=self.funnel)
        carry = carry_funnel(tcp, obj, goal) if self.funnel else carry_place(tcp, obj, goal)
        return torch.where(grasped.unsqueeze(-1), carry, base)

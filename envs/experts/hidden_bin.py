"""Scripted expert of ``GM-HiddenBin-v1`` (stateless waypoints on privileged state).

Reads ``("privileged", "subtask_kind" | "tcp_pose" | "target_pose" | "goal_pos" | "is_grasped" |
"target_placed")``:

- ``put_in_bin`` (kind 0): ``primitives.pick_place`` to a release point just above the named bin's
  walls (the cube drops in); once the cube is released inside the bin, rise clear of the lids.
- ``pick_place`` (kind 1): ``primitives.pick_place`` to the marker.
- ``touch_lid`` (kind 2): :func:`touch` the top of the lid the privileged state names.

``touch`` is a new general primitive (rise to a safe height, travel above the point, descend onto
it with the gripper closed); the lead may move it into ``primitives``.
"""
from __future__ import annotations

import torch

from gm_rl.envs.experts import primitives as P
from gm_rl.envs.experts.base import ScriptedExpert, register_expert

KIND_PUT_IN_BIN, KIND_PICK_PLACE, KIND_TOUCH_LID = 0, 1, 2
SAFE_HEIGHT = 0.08  # travel this far above a touch point
TOUCH_XY_TOLERANCE = 0.01  # touch: descend once this close in xy (the funnel: within 3x this)
RETREAT_Z = 0.20  # after dropping the cube in a bin, rise to this height
RELEASE_XY = 0.025  # (funnel expert) release a held cube within this xy distance of the bin's centre


def touch(tcp_pose: torch.Tensor, point: torch.Tensor, *, safe_height: float = SAFE_HEIGHT,
          xy_tolerance: float = TOUCH_XY_TOLERANCE, funnel: bool = False):
    """One step towards touching ``point`` [B, 3] from above (gripper open, TCP pointing down).

    The gripper stays open, as ``pick_place`` left it. Why not closed (revision 2): a touch begins
    right where ``pick_place`` released its cube, and fingers closing there caught the cube when the
    release was a little off. The arm then carried it to the lid and pressed it on the lid, the
    fingers 2.6 cm above, which is no touch (2 of the 3 failures of the expert on the encoder's
    centroids at 3 sub-tasks, docs/RESULTS.md, session 19).

    Phases from the state: far in xy and low -> rise; far in xy -> travel at ``point + safe_height``;
    above the point -> descend onto it. ``funnel=True``: :func:`primitives.funnel_target` instead,
    descending straight within ``3 * xy_tolerance`` (a lid's footprint is 13 cm wide).
    """
    tcp = tcp_pose[..., :3]
    rot = P.orient_down(tcp_pose[..., 3:], P.grasp_yaw(tcp_pose[..., 3:], torch.zeros_like(tcp[..., 0])))
    if funnel:
        target = P.funnel_target(tcp, point, top=safe_height, dead_zone=3 * xy_tolerance)
        return P.action(P.move_to(tcp, target), rot, P.OPEN)
    col = lambda m: m.unsqueeze(-1)  # noqa: E731
    offset_xy = (point - tcp)[..., :2].norm(dim=-1)
    above = point.clone()
    above[..., 2] = point[..., 2] + safe_height
    low = tcp[..., 2] < point[..., 2] + safe_height * 0.6
    far = offset_xy > xy_tolerance
    rise = tcp.clone()
    rise[..., 2] = above[..., 2]
    target = torch.where(col(far), torch.where(col(low & (offset_xy > 3 * xy_tolerance)), rise, above), point)
    return P.action(P.move_to(tcp, target), rot, P.OPEN)


@register_expert("GM-HiddenBin-v1")
class HiddenBinExpert(ScriptedExpert):
    """``funnel=True`` (the default since session 6): continuous descent funnels
    (:func:`primitives.funnel_target`) for the approach, the carry and the touch. ``funnel=False``
    is the waypoint expert that recorded the sessions 1-5 demonstrations; ``--relabel`` in
    ``recipes/bc_curriculum.py`` relabels those with the current expert."""

    in_keys = [
        ("privileged", "subtask_kind"),
        ("privileged", "tcp_pose"),
        ("privileged", "target_pose"),
        ("privileged", "goal_pos"),
        ("privileged", "is_grasped"),
        ("privileged", "target_placed"),
    ]

    revision = 3  # 3: the touch keeps the gripper open; 2: descent funnels and the release rule (1: waypoints)

    def __init__(self, funnel: bool = True):
        super().__init__()
        self.funnel = funnel
        self.revision = 3 if funnel else 1

    def act(self, td):
        kind = td.get(("privileged", "subtask_kind")).reshape(-1)
        tcp = td.get(("privileged", "tcp_pose"))
        obj = td.get(("privileged", "target_pose"))
        goal = td.get(("privileged", "goal_pos"))
        grasped = td.get(("privileged", "is_grasped")).reshape(-1).bool()
        placed = td.get(("privileged", "target_placed")).reshape(-1).bool()
        col = lambda m: m.unsqueeze(-1)  # noqa: E731

        pick = P.pick_place(tcp, obj, goal, grasped, funnel=self.funnel)
        off = (goal - obj[..., :3])[..., :2].norm(dim=-1)
        if self.funnel:
            # release anywhere over the bin's opening at or below the release point, not only within
            # 1.2 cm of it: a held cube lowered past the point (the policy's ~1 cm depth error) then
            # still drops in, where the ball-shaped condition left a policy holding it, stalled.
            over_bin = grasped & (off < RELEASE_XY) & (obj[..., 2] < goal[..., 2] + 0.012)
            pick = torch.where(col(over_bin), P.action(pick[..., :3], pick[..., 3:6], P.OPEN), pick)
        else:
            # pick_place rises back to hover height whenever the held object drifts > 1.5 cm off the
            # goal in xy while lowering (the arm drifts near its base); within 3 cm, lower and correct at once.
            lowering = grasped & (off < 0.03) & (obj[..., 2] < goal[..., 2] + P.HOVER + 0.01)
            at_goal = (goal - obj[..., :3]).norm(dim=-1) < 0.012
            place = P.action(P.move_to(tcp[..., :3], tcp[..., :3] + goal - obj[..., :3]), pick[..., 3:6],
                             torch.where(at_goal, P.OPEN, P.CLOSED))
            pick = torch.where(col(lowering), place, pick)
        up = tcp[..., :3].clone()
        up[..., 2] = torch.clamp(up[..., 2], min=RETREAT_Z)
        retreat = P.action(P.move_to(tcp[..., :3], up), torch.zeros_like(tcp[..., :3]), P.OPEN)
        bin_action = torch.where(col(placed & ~grasped), retreat, pick)
        touch_action = touch(tcp, goal, funnel=self.funnel)
        out = torch.where(col(kind == KIND_PUT_IN_BIN), bin_action, pick)
        return torch.where(col(kind == KIND_TOUCH_LID), touch_action, out)

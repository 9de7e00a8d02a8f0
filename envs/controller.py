"""The one place where policy actions are translated to ManiSkill controller actions.

``pd_ee_delta_pose`` action: ``[dx, dy, dz, rx, ry, rz, g]`` in [-1, 1]; position scaled to
+-0.1 m relative to the current TCP, rotation scaled to +-0.1 rad as an axis-angle about axes
aligned with the robot root frame, gripper +1 open / -1 closed.

mani_skill 3.0.1 applies the rotation delta with the wrong sign (upstream issue #1469; measured
here: +1 on rx for 5 steps turns the TCP by -0.195 rad about world x). We negate the rotation
dims of end-effector *delta pose* modes so that a positive command turns the TCP the positive
(right-handed) way about the root axis. Set ``ROTATION_SIGN_FIX = False`` once upstream is fixed.
"""
from __future__ import annotations

import torch

ROTATION_SIGN_FIX = True
ROTATION_DIMS = slice(3, 6)


def needs_rotation_fix(control_mode: str) -> bool:
    """Whether ``control_mode`` has the inverted rotation delta of mani_skill 3.0.1."""
    return ROTATION_SIGN_FIX and "ee_delta_pose" in control_mode


def to_controller_action(action: torch.Tensor, control_mode: str) -> torch.Tensor:
    """Map a policy action [..., A] to the action ManiSkill's controller expects (a new tensor)."""
    if not needs_rotation_fix(control_mode):
        return action
    out = action.clone()
    out[..., ROTATION_DIMS] = -out[..., ROTATION_DIMS]
    return out

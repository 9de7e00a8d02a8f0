"""``TargetHead``: an auxiliary readout of where the sub-task's object and goal are, from the TCP.

Beyond the paper, and why: the diffusion loss alone did not teach the tiny policy to ground the
instruction in the scene. After thousands of steps it fitted training actions closely and still
headed for the wrong cube on layouts it had not seen (DOCS: RESULTS.md, "grounding"); the denoising
target is a noisy, indirect signal for "which object is meant". Regressing the TCP-relative offsets
of the sub-task's object and goal from the backbone's context gives that binding a direct,
low-variance gradient. This is the auxiliary-task recipe of UNREAL (Jaderberg et al. 2017) and of
state-prediction auxiliaries in visuomotor policies (e.g. Levine et al. 2016's pose
prediction). The labels are privileged (``("privileged","target_pose"|"goal_pos")``) and used only
by the loss; at inference the head's output is a diagnostic, not an input of anything.

Keys: reads ``("policy","context")`` [B,d]; writes ``("policy","target_offset")`` [B,6]: (object -
TCP, goal - TCP) in units of the controller's 0.1 m step.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

UNIT = 0.1  # metres per unit: one pd_ee_delta_pose position step
CLIP = 5.0  # units: labels beyond 0.5 m are clipped (far targets only need a direction)


def target_offsets(target_pose: torch.Tensor, goal_pos: torch.Tensor, tcp_pos: torch.Tensor) -> torch.Tensor:
    """Regression labels: target_pose [...,7|3], goal_pos [...,3], tcp_pos [...,3] metres, world
    frame -> [..., 6] (object - TCP, goal - TCP) / 0.1 m, clipped to +-5."""
    out = torch.cat([target_pose[..., :3] - tcp_pos, goal_pos - tcp_pos], -1) / UNIT
    return out.clamp(-CLIP, CLIP)


class TargetHead(TensorDictModuleBase):
    in_keys = [("policy", "context")]
    out_keys = [("policy", "target_offset")]

    def __init__(self, dim: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 6))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(("policy", "target_offset"), self.net(tensordict.get(("policy", "context"))))

    @staticmethod
    def loss(pred: torch.Tensor, label: torch.Tensor, mask: torch.Tensor | None = None, parts: bool = False):
        """Smooth-L1 over the 6 offsets: pred, label [B,6]; mask [B] bool. ``parts``: (sum, count)."""
        err = nn.functional.smooth_l1_loss(pred, label.to(pred.dtype), reduction="none").mean(-1)
        mask = torch.ones_like(err, dtype=torch.bool) if mask is None else mask.reshape(err.shape)
        num, den = (err * mask).sum(), mask.sum()
        return (num, den) if parts else num / den.clamp(min=1)

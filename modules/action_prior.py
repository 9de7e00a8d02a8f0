"""``PointerActionPrior``: a deterministic action built from the pointer's offsets, which the diffusion
head refines (``PolicyConfig.action_prior = "pointer"``).

Beyond the paper, and why: with the pointer's offsets in its context the diffusion head still acted
timidly closed loop. Its position actions were 0.1-0.2 where the expert's are saturated at 1.0
(docs/RESULTS.md, session 4), although the offsets it was given were within about 1 cm of the truth.
The expert's position action is nearly ``clamp(waypoint - TCP) / 0.1 m``, and each waypoint is the
object or the goal plus a fixed lift. So the prior is written in that form, with every coefficient
predicted from the context:

    dp_prior = clamp(a * o_obj + b * o_goal + c, -1, 1)        (per axis; a, b, c = MLP(context, o))

``o_obj``, ``o_goal`` [B,3] are the pointer's TCP-relative offsets in the controller's 0.1 m steps.
Rotation and gripper are ``tanh`` of the same MLP. It is trained by its own regression on the
expert's next action (``prior_loss``, weight ``lambda_prior``). The diffusion head then models the
residual chunk ``a_{t:t+H} - prior`` (``DiffusionActionHead(prior_key=...)``), so it keeps the
paper's multimodal head, while the prior carries the saturated, geometric part it failed to learn.
This is the residual-policy idea of Johannink et al. 2019 and Silver et al. 2018, applied to a
learned base. The base's geometry (waypoint = object or goal + offset) is the structure of
keypoint-conditioned policies such as Act3D and PerAct. The prior reads no privileged key.

Keys: reads ``("policy","context")`` [B,d] and ``("policy","target_offset")`` [B,6]; writes
``("policy","action_prior")`` [B,7] in ``pd_ee_delta_pose`` units and ``("policy","prior_position")``
[B,3], its position before the clamp (for the loss).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from gm_rl.losses import weighted_mean
from gm_rl.modules.target_head import fourier


PRIOR = ("policy", "action_prior")
FINE = 14  # width of fine_features


def fine_features(offset: torch.Tensor) -> torch.Tensor:
    """Centimetre-scale features of the offsets [B,6] (0.1 m units) -> [B,14].

    The expert's phase switches at 0.8-3 cm (aligned above the object; the held object within
    reach of its goal), far finer than ``fourier``'s shortest period (25 cm). These saturate at a
    few cm: tanh(2 o) and tanh(8 o) of the object offset and of goal - object (where the held
    object still has to go), and the xy distances of both, in cm, squashed."""
    obj, rel = offset[:, :3], offset[:, 3:] - offset[:, :3]
    parts = [torch.tanh(x * s) for x in (obj, rel) for s in (2.0, 8.0)]
    dist = torch.stack([obj[:, :2].norm(dim=-1), rel[:, :2].norm(dim=-1)], -1)
    return torch.cat(parts + [torch.tanh(dist * 5.0)], -1)


class PointerActionPrior(TensorDictModuleBase):
    in_keys = [("policy", "context"), ("policy", "target_offset")]
    out_keys = [PRIOR, ("policy", "prior_position")]

    def __init__(self, dim: int, hidden: int = 128, action_dim: int = 7):
        super().__init__()
        if action_dim < 4:
            raise ValueError(f"PointerActionPrior needs a position action in the first 3 dims, got action_dim={action_dim}")
        self.action_dim = action_dim
        self.net = nn.Sequential(nn.Linear(dim + 6 * 9 + FINE, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 9 + action_dim - 3))
        # start as "head for the object" (a = 1, b = c = 0): the most common phase, and a prior that moves
        nn.init.zeros_(self.net[-1].weight)
        with torch.no_grad():
            self.net[-1].bias.zero_()
            self.net[-1].bias[:3] = 1.0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        context, offset = tensordict.get(("policy", "context")), tensordict.get(("policy", "target_offset"))
        offset = offset.to(context.dtype)
        out = self.net(torch.cat([context, fourier(offset), fine_features(offset)], -1))
        a, b, c, rest = out[:, :3], out[:, 3:6], out[:, 6:9], out[:, 9:]
        position = a * offset[:, :3] + b * offset[:, 3:] + c  # before the clamp: prior_loss needs it
        tensordict.set(("policy", "prior_position"), position)
        tensordict.set(PRIOR, torch.cat([position.clamp(-1.0, 1.0), torch.tanh(rest)], -1))
        return tensordict


def prior_loss(prior: torch.Tensor, position: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
               parts: bool = False):
    """Smooth-L1 of the prior [B,A] against the expert's next action target [B,A]; position [B,3] is
    the unclamped position. Where the clamp saturates on the wrong side it passes no gradient, so
    the excess beyond the box is penalised there too (only there: a far target saturates rightly).
    ``parts``: (sum, count)."""
    err = F.smooth_l1_loss(prior, target.to(prior.dtype), reduction="none").mean(-1)
    t = target[:, :3].to(position.dtype)
    wrong = (position.abs() > 1.0) & (torch.sign(position) != torch.sign(t))
    err = err + ((position.abs() - 1.0) * wrong).sum(-1) * 0.1
    return weighted_mean(err, torch.ones_like(err) if mask is None else mask.reshape(err.shape), parts)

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
expert's next action (``prior_loss``, weight ``lambda_prior``). With ``gripper="classify"`` the
gripper output is instead a logit trained by BCE on open (+1) vs closed (-1) and the prior acts its
sign (beyond the paper; why below, at ``gripper_action``). The diffusion head then models the
residual chunk ``a_{t:t+H} - prior`` (``DiffusionActionHead(prior_key=...)``), so it keeps the
paper's multimodal head, while the prior carries the saturated, geometric part it failed to learn.
This is the residual-policy idea of Johannink et al. 2019 and Silver et al. 2018, applied to a
learned base. The base's geometry (waypoint = object or goal + offset) is the structure of
keypoint-conditioned policies such as Act3D and PerAct. The prior reads no privileged key.

With ``form="primitives"`` the position is instead a learned mixture of the scripted experts' own
geometric primitives evaluated on the offsets (``primitive_actions``: approach the object through
the descent funnel, carry it to the goal, touch the goal from above, rise, stay):

    dp_prior = clamp(sum_k w_k P_k(o_obj, o_goal) + c, -1, 1)      (w = softmax, c: MLP(context, o))

so what is learned is which phase runs (and a small correction), not the geometry. This is the
primitive-selection structure of options and motion-primitive policies (e.g. Dalal et al. 2021's
RAPS, Nasiriany et al. 2022's MAPLE), with the primitives' arguments from the pointer.

With ``teacher_offsets`` the prior reads the labelled offsets ``"target_offset"`` [B,6] (the
privileged object and goal relative to the TCP, ``bc.cache_episode``) in training mode, and the
pointer's at inference (beyond the paper; why below, at ``__init__``).

Keys: reads ``("policy","context")`` [B,d] and ``("policy","target_offset")`` [B,6]; writes
``("policy","action_prior")`` [B,7] in ``pd_ee_delta_pose`` units and ``("policy","prior_position")``
[B,3], its position before the clamp (for the loss); with ``gripper="classify"`` also
``("policy","prior_gripper_logit")`` [B,1] (> 0: open).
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
GRIPPER_LOGIT = ("policy", "prior_gripper_logit")
FINE = 14  # width of fine_features
GRIPPER_MODES = ("regress", "classify")
FORMS = ("linear", "primitives")
PRIMITIVES = ("approach", "carry", "touch", "rise", "stay")


def primitive_actions(offset: torch.Tensor) -> torch.Tensor:
    """The experts' position primitives on TCP-relative offsets [B,6] (object, goal; 0.1 m units)
    -> [B,5,3] position actions in [-1,1], in the order of ``PRIMITIVES``.

    approach: ``primitives.pick_place``'s funnel onto the object; carry: its funnel of the held
    object onto the goal (the TCP moves as the object should); touch: ``hidden_bin.touch``'s funnel
    onto the goal, from ``SAFE_HEIGHT``; rise: straight up at full speed; stay: no motion."""
    from gm_rl.envs.experts import primitives as P
    from gm_rl.envs.experts.hidden_bin import SAFE_HEIGHT, TOUCH_XY_TOLERANCE

    obj, goal = offset[:, :3] * P.POS_SCALE, offset[:, 3:] * P.POS_SCALE  # metres, the TCP at the origin
    zero = torch.zeros_like(obj)
    approach = P.funnel_target(zero, obj)
    carry = P.funnel_target(obj, goal, gain=P.CARRY_GAIN, climb=P.CARRY_CLIMB) - obj
    touch = P.funnel_target(zero, goal, top=SAFE_HEIGHT, dead_zone=3 * TOUCH_XY_TOLERANCE)  # hidden_bin.touch's
    moves = torch.stack([approach, carry, touch], 1) / P.POS_SCALE
    rise = torch.zeros_like(obj)
    rise[:, 2] = 1.0
    return torch.cat([moves, rise.unsqueeze(1), zero.unsqueeze(1)], 1).clamp(-1.0, 1.0)


def gripper_action(logit: torch.Tensor) -> torch.Tensor:
    """The gripper command of a logit [B,1]: +1 (open) where logit >= 0, else -1 (closed).

    Why a class and not a regression: the expert's gripper label is +1 or -1 and switches within a
    step (grasp, release). A regression of it averages both sides near the switch; closed loop
    (docs/RESULTS.md, session 17) the regressed prior commanded +0.3 / +0.9 while holding the cube,
    where the expert commands -1, and dropped it. Acting the class keeps the command saturated."""
    return torch.where(logit >= 0, torch.ones_like(logit), -torch.ones_like(logit))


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

    def __init__(self, dim: int, hidden: int = 128, action_dim: int = 7, gripper: str = "regress",
                 teacher_offsets: bool = False, form: str = "linear"):
        """``form``: "linear" (a, b, c per axis) or "primitives" (``primitive_actions`` mixed).
        ``teacher_offsets``: train on the labelled offsets, act on the pointer's.

        Why: fitted on the pointer's own offsets, which are about 1 cm off, a regression of the
        expert's action shrinks its response to them wherever the true offsets vary less than the
        pointer's error (errors-in-variables attenuation), as beside the cube. Fitted on the true
        offsets it can learn the expert's function of them; acting that on the pointer's estimate is
        the expert on a perceived object, which solved 20 of 20 episodes at 2 sub-tasks (session 12).
        Measured (docs/RESULTS.md, session 18): with the linear form it did not help (30% against 60%
        at 2 sub-tasks; beside the cube its a_y stayed about 0.2, so there the form was the cause, not
        the noise); with the primitives 97% against 93%, within the noise of 30 episodes."""
        super().__init__()
        self.teacher_offsets = teacher_offsets
        if action_dim < 4:
            raise ValueError(f"PointerActionPrior needs a position action in the first 3 dims, got action_dim={action_dim}")
        if gripper not in GRIPPER_MODES:
            raise ValueError(f"PointerActionPrior gripper must be one of {list(GRIPPER_MODES)}, got {gripper!r}")
        if form not in FORMS:
            raise ValueError(f"PointerActionPrior form must be one of {list(FORMS)}, got {form!r}")
        self.action_dim, self.gripper, self.form = action_dim, gripper, form
        if gripper == "classify":
            self.out_keys = self.out_keys + [GRIPPER_LOGIT]
        self.net = nn.Sequential(nn.Linear(dim + 6 * 9 + FINE, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 9 + action_dim - 3))
        # start as "head for the object" (a = 1, b = c = 0): the most common phase, and a prior that moves
        nn.init.zeros_(self.net[-1].weight)
        with torch.no_grad():
            self.net[-1].bias.zero_()
            self.net[-1].bias[:3] = 1.0
        if form == "primitives":
            # the mixture's logits and correction, a head of its own beside the linear form's outputs
            # (which it leaves unused), so a checkpoint of the linear form loads all else
            self.mix = nn.Linear(hidden, len(PRIMITIVES) + 3)
            nn.init.zeros_(self.mix.weight)
            nn.init.zeros_(self.mix.bias)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.act(tensordict, tensordict.get(("policy", "context")))

    def act(self, tensordict: TensorDictBase, context: torch.Tensor) -> TensorDictBase:
        """The prior's action from ``context`` [B,d] and the pointer's offsets."""
        key = "target_offset" if self.training and self.teacher_offsets else ("policy", "target_offset")
        offset = tensordict.get(key, None)
        if offset is None:
            raise KeyError(f"PointerActionPrior(teacher_offsets=True) trains on the labelled offsets {key!r} [B,6] "
                           "(bc.cache_episode writes them); the batch has none")
        offset = offset.to(context.dtype)
        hidden = self.net[:-1](torch.cat([context, fourier(offset), fine_features(offset)], -1))
        out = self.net[-1](hidden)
        a, b, c, rest = out[:, :3], out[:, 3:6], out[:, 6:9], out[:, 9:]
        if self.form == "primitives":
            mix = self.mix(hidden)
            weights = mix[:, :len(PRIMITIVES)].softmax(-1)
            position = (weights.unsqueeze(-1) * primitive_actions(offset)).sum(1) + mix[:, len(PRIMITIVES):]
        else:
            position = a * offset[:, :3] + b * offset[:, 3:] + c  # before the clamp: prior_loss needs it
        tensordict.set(("policy", "prior_position"), position)
        if self.gripper == "classify":  # the last action dim is the gripper (envs/controller.py)
            logit = rest[:, -1:]
            tensordict.set(GRIPPER_LOGIT, logit)
            rest = torch.cat([torch.tanh(rest[:, :-1]), gripper_action(logit)], -1)
        else:
            rest = torch.tanh(rest)
        tensordict.set(PRIOR, torch.cat([position.clamp(-1.0, 1.0), rest], -1))
        return tensordict


class StateActionPrior(PointerActionPrior):
    """The same prior conditioned on the robot's state and the task instead of the backbone's context
    (``PolicyConfig.prior_context = "state"``; beyond the paper).

    Why: the scripted expert's action is a function of few quantities: the object and goal offsets,
    the TCP pose, the gripper's opening, and which sub-task runs. Acting with the expert's function
    on the encoder's centroid of the named cube (about 1 cm off, the true goal) succeeds in 20 of 20
    episodes at 2 sub-tasks (docs/RESULTS.md, session 12), so those inputs suffice. The backbone's
    context also carries every image token, and a prior fitted on it from ~20k demonstration steps
    can key on features that shift closed loop. This prior sees only the pointer's offsets, the
    proprio token Z_S and the instruction with the sub-task index; the memory still reaches it
    through the pointer (its tokens are read after UMA). This is the keypoint-to-action split of
    object-centric policies (e.g. Manuelli et al. 2019's kPAM, Florence et al. 2019's dense
    descriptors for control): perception names the points, a small controller acts on them.
    Measured (session 12): it did not beat the backbone prior (27% vs 50% with the memory off, one run each).

    Keys: reads ``("policy","z_s")`` [B,1,d], ``("task","text_embedding")`` [B,D_text], tau [B,1] and
    ``("policy","target_offset")`` [B,6]; writes what ``PointerActionPrior`` writes.
    """

    def __init__(self, dim: int, text_dim: int, time_bands: int, t_max: int, subtask_key=("policy", "subtask"),
                 hidden: int = 128, action_dim: int = 7, gripper: str = "regress", teacher_offsets: bool = False,
                 form: str = "linear"):
        super().__init__(dim, hidden, action_dim, gripper, teacher_offsets, form)
        self.in_keys = [("policy", "z_s"), ("task", "text_embedding"), subtask_key, ("policy", "target_offset")]
        self.subtask_key, self.time_bands, self.t_max = subtask_key, time_bands, t_max
        self.state = nn.Sequential(nn.Linear(dim + text_dim + 2 * time_bands, dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from gm_rl.encodings import pe_time

        z_s = tensordict.get(("policy", "z_s")).flatten(-2)
        tau = tensordict.get(self.subtask_key).reshape(-1)
        text = tensordict.get(("task", "text_embedding")).to(z_s.dtype)
        context = self.state(torch.cat([z_s, text, pe_time(tau, 2 * self.time_bands, self.t_max).to(z_s.dtype)], -1))
        return self.act(tensordict, context)


def prior_loss(prior: torch.Tensor, position: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
               parts: bool = False, gripper_logit: torch.Tensor | None = None):
    """Smooth-L1 of the prior [B,A] against the expert's next action target [B,A]; position [B,3] is
    the unclamped position. Where the clamp saturates on the wrong side it passes no gradient, so
    the excess beyond the box is penalised there too (only there: a far target saturates rightly).
    ``gripper_logit`` [B,1] (``gripper="classify"``): the last dim's term is the BCE of the logit on
    target > 0 (open) instead. ``parts``: (sum, count)."""
    target = target.to(prior.dtype)
    err = F.smooth_l1_loss(prior, target, reduction="none")
    if gripper_logit is not None:
        opened = (target[:, -1:] > 0).to(gripper_logit.dtype)
        bce = F.binary_cross_entropy_with_logits(gripper_logit, opened, reduction="none").to(err.dtype)
        err = torch.cat([err[:, :-1], bce], -1)
    err = err.mean(-1)
    t = target[:, :3].to(position.dtype)
    wrong = (position.abs() > 1.0) & (torch.sign(position) != torch.sign(t))
    err = err + ((position.abs() - 1.0) * wrong).sum(-1) * 0.1
    return weighted_mean(err, torch.ones_like(err) if mask is None else mask.reshape(err.shape), parts)

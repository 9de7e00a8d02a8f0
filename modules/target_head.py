"""The grounding auxiliary L_target: where the sub-task's object and goal are, seen from the TCP.

Two heads (``PolicyConfig.target_head``): ``TargetPointer`` (the default) points at one of the
observation's object tokens; ``TargetHead`` regresses from the backbone's context.

Beyond the paper, and why: the diffusion loss alone did not teach the tiny policy to ground the
instruction in the scene. After thousands of steps it fitted training actions closely, yet ignored
where the named cube was (docs/RESULTS.md, session 4: ``recipes/grounding_probe.py``); the
denoising target is a noisy, indirect signal for "which object is meant". Regressing the TCP-relative offsets
of the sub-task's object and goal from the backbone's context gives that binding a direct,
low-variance gradient. This is the auxiliary-task recipe of UNREAL (Jaderberg et al. 2017) and of
state-prediction auxiliaries in visuomotor policies (e.g. Levine et al. 2016's pose
prediction). The labels are privileged (``("privileged","target_pose"|"goal_pos")``) and used only
by the loss. ``TargetHead``'s output is a diagnostic at inference; ``TargetPointer``'s also feeds the
backbone. Neither reads a privileged key.

``TargetHead`` keys: reads ``("policy","context")`` [B,d]; writes ``("policy","target_offset")``
[B,6]: (object - TCP, goal - TCP) in units of the controller's 0.1 m step.
"""
from __future__ import annotations

import math
import re

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from gm_rl.losses import weighted_mean
from gm_rl.modules.gaussian_tokens import pool_objects

UNIT = 0.1  # metres per unit: one pd_ee_delta_pose position step
GOAL_COLOUR_SCALE = 20.0  # goal_colour: logits per unit gate per squared rgb distance (palette colours are >= ~0.05 apart)
CLIP = 5.0  # units: labels beyond 0.5 m are clipped (far targets only need a direction)
MEMORY_CUE_RADIUS = 0.04  # metres: memory_colour_cue's xy footprint (a bin's inner half width is 5.5 cm)
MEMORY_CUE_SHARPNESS = 5.0  # per squared rgb distance: loose, so a fresh head's near-black colour still ranks colours
MEMORY_CUE_HEADROOM = 0.02  # metres: memory Gaussians up to this far above a token's centroid count as under it
MEMORY_CUE_SCALE = 10.0  # goal logits per unit gate per unit cue
BELIEF = ("policy", "pointer_belief")  # [B,2,N_o]: each pointer's log-probabilities over last step's tokens (filter)
BELIEF_CENTROID = ("policy", "pointer_belief_centroid")  # [B,N_o,3] metres, world: where those tokens were
BELIEF_SUBTASK = ("policy", "pointer_belief_subtask")  # [B,1] int64: the tau of that step (-1: none yet)
BELIEF_FLOOR = math.log(1e-3)  # the least log-probability a token inherits: what the filter can add is bounded


def carried_belief(centroid: torch.Tensor, prev_centroid: torch.Tensor, prev_log_prob: torch.Tensor,
                   same_subtask: torch.Tensor, radius: float, floor: float = BELIEF_FLOOR) -> torch.Tensor:
    """What each token inherits of the pointers' belief at the previous step (``TargetPointer(filter=...)``).

    centroid [B,N,3] metres: this step's object tokens; prev_centroid [B,M,3] metres and prev_log_prob
    [B,P,M]: the previous step's tokens and each of P pointers' log-probabilities over them;
    same_subtask [B] bool: whether that step was in the current sub-task. -> [B,P,N]: the largest
    previous log-probability of a token within ``radius`` of each token, at least ``floor``; 0 (no
    history) in a sample whose sub-task changed. Tokens are matched by position because their order
    and number change from frame to frame."""
    near = torch.cdist(centroid, prev_centroid) < radius  # [B,N,M]
    inherited = prev_log_prob.unsqueeze(2).masked_fill(~near.unsqueeze(1), floor).amax(-1).clamp(min=floor)
    return inherited * same_subtask.to(inherited.dtype).reshape(-1, 1, 1)


def colour_match(colour: torch.Tensor, want: torch.Tensor) -> torch.Tensor:
    """Logits of a predicted colour and gate (``goal_colour``, ``object_colour``): colour [B,N_o,3]
    the tokens' mean rgb, want [B,4] (rgb, gate) -> [B,N_o], minus the gate times each token's
    squared rgb distance to the wanted colour, times ``GOAL_COLOUR_SCALE``."""
    return -want[:, 3:] * (colour - want[:, None, :3]).pow(2).sum(-1) * GOAL_COLOUR_SCALE


def fourier(offset: torch.Tensor, bands: int = 4) -> torch.Tensor:
    """Offsets [B,n] in 0.1 m units -> [B, n*(2*bands+1)]: the value / CLIP and its sin, cos at octaves."""
    scales = 2.0 ** torch.arange(bands, device=offset.device, dtype=offset.dtype) * (torch.pi / (2 * CLIP))
    angles = offset.unsqueeze(-1) * scales
    return torch.cat([offset.unsqueeze(-1) / CLIP, angles.sin(), angles.cos()], -1).flatten(-2)


def target_offsets(target_pose: torch.Tensor, goal_pos: torch.Tensor, tcp_pos: torch.Tensor) -> torch.Tensor:
    """Regression labels: target_pose [...,7|3], goal_pos [...,3], tcp_pos [...,3] metres, world
    frame -> [..., 6] (object - TCP, goal - TCP) / 0.1 m, clipped to +-5."""
    out = torch.cat([target_pose[..., :3] - tcp_pos, goal_pos - tcp_pos], -1) / UNIT
    return out.clamp(-CLIP, CLIP)


def target_body(object_pose: torch.Tensor, target_pose: torch.Tensor) -> torch.Tensor:
    """The body id (k+1 for object k; 0 is the background) of the sub-task's object, the object at
    the target pose: object_pose [...,K,7|3], target_pose [...,7|3] -> [...] int64."""
    return (object_pose[..., :3] - target_pose[..., None, :3]).norm(dim=-1).argmin(-1) + 1


def target_slot(group: torch.Tensor, body_id: torch.Tensor, object_pose: torch.Tensor, target_pose: torch.Tensor,
                num_slots: int) -> torch.Tensor:
    """The object token of the sub-task's object (the pointer's classification label).

    group [T,M] live Gaussians' object slot (-1: dropped); body_id [T,M] their ground-truth body
    (0: background, k+1: object k); object_pose [T,K,7] and target_pose [T,7] privileged (the target
    *is* one of the objects) -> [T] int64: the slot holding most of the target's Gaussians, -1 if none.
    """
    body = target_body(object_pose, target_pose)  # [T]
    mine = (body_id == body[:, None]) & (group >= 0)
    counts = torch.nn.functional.one_hot(group.clamp(min=0), num_slots).mul(mine.unsqueeze(-1)).sum(1)  # [T,S]
    return torch.where(counts.amax(-1) > 0, counts.argmax(-1), torch.full_like(body, -1))


def goal_slot(centroid: torch.Tensor, mask: torch.Tensor, goal_pos: torch.Tensor, exclude: torch.Tensor,
              radius: float = 0.1) -> torch.Tensor:
    """The object token of the sub-task's goal (the goal pointer's classification label,
    ``PolicyConfig.pointer_goal_label``): the valid token whose centroid is nearest the goal, other
    than ``exclude``'s.

    centroid [T,N,3] metres, world; mask [T,N]; goal_pos [T,3] (privileged); exclude [T] a token that
    is not the goal (-1: none; ``cache_episode`` passes the object's token while it is grasped: carried
    over its goal, it is nearest to it) -> [T] int64, -1 where no token lies within ``radius`` metres.
    The goal is a point (above a bin, on a marker, on a lid), not a body, so its token is found by
    distance. On GM-HiddenBin-v1 demonstrations the nearest token is 1-6 cm from the goal, the next
    8-16 cm (session 13). The object's own token counts when it is not held: a touch's goal lies on
    the lid it touches, and a cube set down on its marker covers the marker's goal point. Session 13
    excluded it always, which labelled a token beside the touch point: the held-out touch goal error
    rose from 1.5 to 6.9 cm (session 14)."""
    dist = (centroid - goal_pos.unsqueeze(-2)).norm(dim=-1).masked_fill(~mask.bool(), float("inf"))
    own = torch.nn.functional.one_hot(exclude.clamp(min=0), centroid.shape[-2]).bool() & (exclude >= 0).unsqueeze(-1)
    best = dist.masked_fill(own, float("inf")).min(-1)
    return torch.where(best.values <= radius, best.indices, torch.full_like(best.indices, -1))


def looks_apart(colour: torch.Tensor, centroid: torch.Tensor, mask: torch.Tensor, slot: torch.Tensor,
                margin: float = 0.2) -> torch.Tensor:
    """Whether the looks alone can tell the labelled token from every other valid one: colour
    [B,N,3] rgb in [0, 1] (pooled per token), centroid [B,N,3] metres, mask [B,N], slot [B] (-1: no
    label) -> [B] bool, True where its (rgb, 10 x height) lies more than ``margin`` from every other
    token's. Why: the looks-only goal's cross-entropy (``PolicyConfig.pointer_goal_dropout_aux``) is
    noise where the goal is one of several alike tokens (two grey bins named by side, identical lids
    over a remembered cube); there it taught the colour match to override the token term
    (session 14: the touch goal over 5 cm off on every held-out step). On held-out GM-HiddenBin-v1 steps the
    default margin keeps every pick_place goal (a marker), 1% of put_in_bin's (a bin) and 21% of
    touch's (session 14)."""
    looks = torch.cat([colour, centroid[..., 2:] * 10], -1)  # [B,N,4]
    has = slot >= 0
    own = looks.gather(1, slot.clamp(min=0).view(-1, 1, 1).expand(-1, 1, looks.shape[-1]))  # [B,1,4]
    dist = (looks - own).norm(dim=-1)
    other = mask.bool() & ~torch.nn.functional.one_hot(slot.clamp(min=0), looks.shape[1]).bool()
    nearest = dist.masked_fill(~other, float("inf")).amin(-1)
    return has & (nearest > margin)


def memory_colour_cue(mem_mean: torch.Tensor, mem_colour: torch.Tensor, mem_weight: torch.Tensor, centroid: torch.Tensor,
                      want: torch.Tensor, radius: float = MEMORY_CUE_RADIUS, sharpness: float = MEMORY_CUE_SHARPNESS,
                      headroom: float = MEMORY_CUE_HEADROOM) -> torch.Tensor:
    """Whether the memory holds a Gaussian of a wanted colour under each object token, in [0, 1].

    mem_mean [B,N,3] metres world, mem_colour [B,N,3] rgb, mem_weight [B,N] (existence x valid),
    centroid [B,N_o,3] metres world (the live object tokens), want [B,3] rgb -> [B,N_o]: a soft OR
    over the memory Gaussians i, 1 - prod_i (1 - p_ij), of p_ij = weight_i * exp(-d_xy(i, j)^2 / 2
    radius^2) * [z_i < z_j + headroom] * exp(-sharpness |c_i - want|^2). "The lid of the bin that holds
    the red cube": the red cube's Gaussians stay in the memory under the lid that hides it, so that
    lid's cue is higher than the other, identical lid's; a marker named by colour gets it from its
    own Gaussians. A soft OR because it only grows with every Gaussian added, whatever the wanted
    colour (an average over the footprint let the lids' shared grey outweigh the cube, and a max
    passes the gradient to one Gaussian: both stalled a fresh head on the test's toy scenes)."""
    d_xy = (centroid[:, :, None, :2] - mem_mean[:, None, :, :2]).pow(2).sum(-1)  # [B,N_o,N]
    below = (mem_mean[:, None, :, 2] < centroid[:, :, None, 2] + headroom).to(mem_mean.dtype)
    match = (-sharpness * (mem_colour - want[:, None]).pow(2).sum(-1)).exp() * mem_weight  # [B,N]
    p = (-d_xy / (2 * radius ** 2)).exp() * below * match[:, None]  # [B,N_o,N]
    return 1 - torch.log1p(-p.clamp(max=1 - 1e-4)).sum(-1).exp()


def named_colour(instructions, colours: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The colour of the cube each instruction names: the label of ``TargetPointer``'s memory cue colour.

    instructions: T strings; colours: {colour name: (r, g, b)} the task paints its cubes in (a task
    class's ``cube_colours``) -> rgb [T,3] and has [T] bool (False where no "<name> cube" of
    ``colours`` is named, rgb 0 there). The first "<word> cube" whose word is a colour name counts:
    "touch the lid of the bin that holds the red cube" -> red. Why a label from the words: a hidden
    cube's Gaussians survive only in the memory, so the colour to look for there must come from the
    instruction, and the goal's cross-entropy teaches it only in sequence mode, slowly (session 16:
    learnt from zero, it stayed off the palette)."""
    rgb = torch.zeros(len(instructions), 3)
    has = torch.zeros(len(instructions), dtype=torch.bool)
    for t, text in enumerate(instructions):
        for word in re.findall(r"(\w+) cube\b", str(text)):
            if word in colours:
                rgb[t], has[t] = torch.tensor(colours[word][:3], dtype=torch.float32), True
                break
    return rgb, has


GHOST_KEYS = ("mean", "color", "count", "t_created", "t_retired", "valid")  # the ghost bank's keys the goal pointer reads
GHOST_FEATURES = 11  # width of ghost_features


def ghost_candidates(memory: TensorDictBase, radius: float = 0.03):
    """The ghost bank's entries a goal pointer may choose (``TargetPointer(ghosts=True)``): memory
    [B] with a bank of G entries (``gm_rl.memory.ghosts``) -> mean [B,G,3] metres world, color [B,G,3],
    count and t_created [B,G], mask [B,G] bool: valid entries whose colour no live Gaussian older than
    their retirement keeps within ``radius`` (``vanished_ghosts(since_retired=True)``: the cube's
    original place once it moved, still while the cube returns; its marker's retired pieces do not
    count, since the marker keeps its colour where it is)."""
    from gm_rl.memory.ghosts import vanished_ghosts

    bank = memory.get("ghost")
    mask = bank.get("valid").bool() & vanished_ghosts(memory, radius, since_retired=True)
    return bank.get("mean"), bank.get("color"), bank.get("count"), bank.get("t_created"), mask


def ghost_features(colour: torch.Tensor, mean: torch.Tensor, count: torch.Tensor, t_created: torch.Tensor,
                   t_max: int) -> torch.Tensor:
    """What the goal keys of ghosts see: colour [B,G,3], mean [B,G,3] metres, count, t_created [B,G]
    -> [B,G,11]: rgb, ``hue_features``, 10 x height, log count / 5, creation step / t_max, and a 1
    (the term that tells a ghost from a live token: "back where it was" names a place, not a body).
    The creation step lets the key prefer the copy first seen: a cube in transit retires later copies
    of its colour along the way (``recipes/ghost_probe.py``'s bank rule takes the earliest)."""
    dtype = colour.dtype
    return torch.cat([colour, hue_features(colour), mean[..., 2:] * 10, (count.to(dtype).unsqueeze(-1) + 1).log() / 5,
                      t_created.to(dtype).unsqueeze(-1) / max(int(t_max), 1), torch.ones_like(colour[..., :1])], -1)


def hue_features(colour: torch.Tensor) -> torch.Tensor:
    """Colour [..., 3] rgb in [0, 1] -> [..., 4]: chroma * (cos, sin) of the hue, chroma, value.

    The renderer's shading compresses the palette: yellow and orange cubes come out as about
    (0.72, 0.68, 0.26) and (0.76, 0.56, 0.20), close in rgb, but 16 degrees apart in hue (55 vs 39),
    which shading (a brightness scale) leaves unchanged. Chroma weights the hue, which is undefined
    for grey (the bins, the table, a white cube)."""
    value, _ = colour.max(-1)
    chroma = value - colour.min(-1).values
    r, g, b = colour.unbind(-1)
    # the hexagonal hue of HSV, as an angle: atan2(sqrt(3) (g - b), 2r - g - b)
    angle = torch.atan2(3 ** 0.5 * (g - b), 2 * r - g - b)
    return torch.stack([chroma * angle.cos(), chroma * angle.sin(), chroma, value], -1)


def _zero_mlp(width: int, dim: int, hidden: int | None = None) -> nn.Sequential:
    """A 2-layer MLP [..., width] -> [..., dim] (``hidden`` wide, default ``dim``) whose output layer
    starts at zero: a term added to a pointer's keys through it leaves a loaded pointer's choices
    unchanged until it is trained."""
    hidden = hidden or dim
    mlp = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, dim))
    nn.init.zeros_(mlp[-1].weight)
    nn.init.zeros_(mlp[-1].bias)
    return mlp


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
        return weighted_mean(err, torch.ones_like(err) if mask is None else mask.reshape(err.shape), parts)


def pointer_loss(pred: torch.Tensor, label: torch.Tensor, attention: torch.Tensor, slot: torch.Tensor | None,
                 mask: torch.Tensor, parts: bool = False, goal: torch.Tensor | None = None,
                 goal_looks: torch.Tensor | None = None, looks_goal: torch.Tensor | None = None,
                 looks_weight: float = 1.0, object_looks: torch.Tensor | None = None, object_looks_weight: float = 1.0):
    """``TargetHead.loss`` plus the cross-entropy of the object pointer's choice: attention [B,2,N_o],
    slot [B] (the target's token, -1: no label this step) -> (sum, count) with ``parts``. ``goal`` [B]
    (``goal_slot``): the goal pointer's token, its cross-entropy added the same way. ``goal_looks``
    [B,N_o] (``("policy","goal_attention_looks")``): the looks-only goal attention, whose cross-entropy
    against ``looks_goal`` [B] (default ``goal``; -1: none, e.g. where ``looks_apart`` is False) is
    added times ``looks_weight``. ``object_looks`` [B,N_o] (``("policy","object_attention_looks")``): the
    object pointer's colour-only attention, whose cross-entropy against ``slot`` is added times
    ``object_looks_weight``."""
    num, den = TargetHead.loss(pred, label, mask, parts=True)
    choices = [(attention[:, 0], slot, 1.0), (attention[:, 1], goal, 1.0)]
    if object_looks is not None:
        choices.append((object_looks, slot, object_looks_weight))
    if goal_looks is not None:
        if goal is None:
            raise ValueError("pointer_loss(goal_looks=...) needs the goal labels (goal=, 'goal_slot')")
        choices.append((goal_looks, goal if looks_goal is None else looks_goal, looks_weight))
    for probs, labels, weight in choices:
        if labels is not None:
            labels = labels.reshape(-1)
            has = (labels >= 0) & mask.reshape(-1)
            chosen = probs.gather(1, labels.clamp(min=0).unsqueeze(1)).squeeze(1)
            num = num + weight * (-(chosen + 1e-6).log() * has).sum()
    return (num, den) if parts else num / den.clamp(min=1)


class TargetPointer(TensorDictModuleBase):
    """A pointer over the observation's object tokens: which one is the sub-task's object, which its goal.

    Beyond the paper, and why: the ``TargetHead`` above must learn to *select* the named object inside
    attention before its regression can improve, and with the diffusion loss alongside it did not
    (``recipes/grounding_probe.py``: moving the named cube 10 cm moved its prediction by < 0.1 cm).
    A pointer (Vinyals et al. 2015) makes the selection the thing the loss acts on: two queries built
    from the instruction and the sub-task index score the object tokens after UMA, and the predicted
    offsets are the softmax-weighted TCP-relative offsets of the tokens' centroids (plus a learned
    correction, e.g. a release point above a bin's centroid). A wrong choice costs L_target directly.
    The two offsets and their Fourier features also enter the backbone as one token, Z_P. In training
    the object pointer is also told which token it should choose (``target_slot``, from the
    privileged body labels; ``pointer_loss``), which turns the selection into a classification.

    ``relation=True`` (``PolicyConfig.pointer_relation``): the object keys also see each token's xy
    distance to the goal the pointer chose (``_goal_distance``). Looks alone cannot tell two
    identical cubes apart, and GM-HiddenBin-v1's pick_place names the one nearer to the marker; a
    distance to the goal is relational, so it does not bring back the memorised absolute layout.
    ``hue=True`` (``PolicyConfig.pointer_hue``): the object keys also see each token's hue
    (``hue_features``), which tells apart palette colours that shading brings close in rgb. Measured
    (session 12): after 600 fine-tuning steps it had not fixed a yellow-vs-orange confusion.
    ``hard=True`` (``PolicyConfig.pointer_hard``): in eval mode each pointer takes its highest-scoring
    token alone (training keeps the softmax, which the offsets' loss needs). Measured (session 12):
    33% -> 53% at 2 sub-tasks with the memory on, unchanged (50%) with it off.
    ``goal_looks=True`` (``PolicyConfig.pointer_goal_looks``) adds the same appearance features to
    the goal keys, which otherwise see only the UMA token: pick_place names its marker by colour.
    ``goal_token_dropout=p`` (``PolicyConfig.pointer_goal_token_dropout``, with ``goal_looks``): in
    training, each sample's goal keys lose their UMA-token term with probability p. Why: the UMA token
    carries the token's position, and with it the goal pointer memorised the 240 training layouts: it
    chose the named marker on 98% of training steps and 47% of held-out ones (session 13), although
    the marker differs from the others by colour. Dropping the token term makes the looks carry
    every goal they can tell apart; goals that need the token (a bin named by side, the lid over a
    remembered cube) keep it on the other samples. This is modality dropout (e.g. Neverova et al.
    2016's ModDrop), applied to one of two key sources. Measured (session 13): alone it left the
    held-out choice at 47%; with ``goal_colour`` it reached 94%. But the offsets of a dropped sample
    also feed the backbone and the action prior, and those runs lost ``put_in_bin`` closed loop.
    ``goal_dropout_aux=True`` (``PolicyConfig.pointer_goal_dropout_aux``, with ``goal_token_dropout=p``)
    drops nothing that acts: in training the looks-only goal attention is written to
    ``("policy","goal_attention_looks")`` [B,N_o] for a cross-entropy weighted p (``pointer_loss``, on the
    steps ``looks_apart`` keeps), and the offsets, the backbone and the action prior see the full choice
    on every sample. Measured (session 14, only the new heads trained): held-out pick_place goal over
    5 cm on 9% of steps (57% before), put_in_bin kept closed loop.

    ``goal_colour=True`` (``PolicyConfig.pointer_goal_colour``): the goal logits also fall with each
    token's squared rgb distance to a colour predicted from the instruction and tau, times a gate
    predicted with it (both zero-initialised). Why: the named marker's token is the nearest in colour
    to that colour name's mean on 97% of held-out pick_place steps, but neither goal_looks nor the
    label nor token dropout taught the dot-product keys that rule (47% held-out, session 13). A
    predicted attribute matched by distance has no layout in it to memorise. Measured (session 13):
    on the standardised instruction (``set_text_statistics``) and trained with the goal label and
    token dropout, 94% of held-out pick_place steps on the named marker (46% on the raw embedding).

    ``goal_memory=True`` (``PolicyConfig.pointer_goal_memory``, with ``goal_colour``): the goal logits also
    rise with ``memory_colour_cue``: whether the memory holds Gaussians of a colour predicted from the
    instruction and tau under each token, times a gate predicted with it. Why: "touch the lid of
    the bin that holds the red cube" names two identical lids; what tells them apart is the red
    cube's Gaussians that the memory keeps under one of them. The UMA token could carry that, but the
    single-step phase trains with an empty memory (``SequenceBC.single_step``), so its keys never
    learnt to; this cue reads the memory by position and colour, with 4 outputs to fit in sequence
    mode. With an empty memory (single steps, ``policy.memory=False``) the cue is 0 everywhere.
    Measured (session 15): trained alone in sequence mode, it switched itself off (its colour left the
    rgb range). The policy's memory had not kept the hidden cube: nothing was there to match.
    ``goal_memory_sharpness`` (``PolicyConfig.pointer_goal_memory_sharpness``) is the cue's colour
    sharpness. The cue's colour is written to ``("policy","goal_memory_colour")`` [B,3], so that it can be
    taught the named cube's palette colour (``named_colour``, ``PolicyConfig.lambda_goal_memory_colour``)
    on single steps, where the memory is empty and the goal's cross-entropy gives it no gradient.
    ``goal_memory_colour_label=True`` (set where that label trains it) keeps the goal's loss off the colour:
    it then trains the gate alone, which has an MLP of its own (``goal_memory_gate``). Measured (session
    17, sequence mode, the colour not kept off): the loss drew purple to (0.39, 0.29, 0.38), the lids'
    grey, and cyan off the rgb range. With both switches the gate reached 2.9-3.8 on touch instructions
    and about 0 on the others in 20 iterations, and the held-out touch goal was right on 97% of steps
    with the geometric memory (76% with an empty one).
    Reads ``("memory","mean"|"color"|"existence"|"valid")`` [B,N,3|3|-|-] too.

    ``object_colour=True`` (``PolicyConfig.pointer_object_colour``, with ``goal_colour``): the object
    logits also fall with each token's squared rgb distance to a colour predicted from the
    standardised instruction and tau, times a gate predicted with it (both zero-initialised), as
    ``goal_colour`` does for the goal. In training that colour match alone is also scored against the
    object's token (``("policy","object_attention_looks")`` [B,N_o], a cross-entropy weighted
    ``PolicyConfig.lambda_object_colour``), so it learns to choose by colour even where the full
    keys are already right. Why: traced at 3 sub-tasks (docs/RESULTS.md, session 21), in all 5
    failed validation episodes the object pointer chose a cube of another colour for most of
    ``pick_place`` (once the marker's: "put the green cube on the yellow marker" -> the yellow
    cube); fitted alone on that checkpoint, 83% at 3 sub-tasks against 72% (100 episodes). Its keys
    read the raw instruction embedding, in which two colour words in one sentence are hard to tell
    apart; the standardised embedding made the goal's colour learnable (session 13).

    ``filter=beta`` (``PolicyConfig.pointer_filter``, inference only): each pointer's logits gain beta
    times the log-probability it gave, at the previous step of the same sub-task, to the token nearest
    each token (within ``filter_radius`` metres; ``carried_belief``), so a choice rests on the evidence
    of several frames rather than one. Why: traced at 3 sub-tasks (docs/RESULTS.md, session 21), the
    hard object pointer flipped between two cubes of the named colour, 11-27 cm apart, every 2-6
    steps of the second ``pick_place``'s approach; each flip turned the descent funnel into a rise,
    and the gripper never closed before the episode ran out. A sub-task's object is one object
    throughout. This is the forward pass of a hidden Markov model over which token is meant, with
    the tokens associated by position from frame to frame (as multi-object trackers do, e.g.
    Bewley et al. 2016's SORT) and the old evidence discounted by beta; ``BELIEF_FLOOR`` bounds what
    history can add (beta * 6.9 logits), so strong new evidence still wins. A fixed bonus for the
    previous choice alone (tried first, session 21) also locked in a wrong first choice. Measured
    (session 21): beta 0.8 solved 11 of 12 validation episodes against 9, but on 100 evaluation
    episodes it scored 74% against 72%, no gain: most failures there were a wrong colour, which
    ``object_colour`` addresses. Its state rides in the env's tensordict as the memory does (``memory_primer`` registers
    ``("policy","pointer_belief"|"pointer_belief_centroid"|"pointer_belief_subtask")`` [B,2,N_o] /
    [B,N_o,3] metres, world / [B,1], the last -1 at reset); without those keys the filter is off.

    ``ghosts=True`` (``PolicyConfig.pointer_ghosts``, needs ``MemoryConfig.ghost_capacity`` = G > 0): the
    goal may also point at the memory's ghost bank (``gm_rl.memory.ghosts``), the entries whose colour no
    live Gaussian older than their retirement keeps near them (``ghost_candidates``; trained from
    ``gm_rl.ghost_replay``'s labels). Why: "put the red cube back where it was" names a
    place nothing in the scene marks, so no observation token stands for it; the geometric write retired
    the cube's first copy there, and replayed through expert demonstrations the earliest vanished ghost
    of the named colour lay within 2.5 cm (xy) of the original centre in 12 of 12 put-backs (docs/RESULTS.md,
    session 20). A ghost's key is an MLP of ``ghost_features`` (colour, hue, height, size, creation step),
    scored by the goal query and matched to ``goal_colour``'s colour as tokens are; the object pointer never
    chooses one. The candidates are then C = N_o + G: ``target_attention`` and the filter's belief are
    [B,2,C], the offsets use the ghosts' means. Reads ``("memory","ghost",k)`` for ``GHOST_KEYS`` and
    ``("memory","mean"|"color"|"t_created"|"valid")``.

    Reads ``("uma","q_obs")`` [B,N_o,d], ``("objects","centroid"|"mask"|"count")`` [B,N_o,3] metres
    world / [B,N_o] / [B,N_o], ``("live","color"|"group")`` [B,M,3] / [B,M], ``("obs","proprio")`` (TCP position in ``[..., -7:-4]``), ``("task","text_embedding")``
    [B,D_text] and tau [B,1]; writes ``("policy","target_offset")`` [B,6] (object - TCP, goal - TCP, in
    0.1 m units), ``("policy","target_attention")`` [B,2,N_o] ([B,2,C] with ghosts) and ``("policy","z_target")`` [B,1,d].
    """

    out_keys = [("policy", "target_offset"), ("policy", "target_attention"), ("policy", "z_target")]

    def __init__(self, dim: int, text_dim: int, time_bands: int, t_max: int, subtask_key=("policy", "subtask"),
                 relation: bool = False, goal_looks: bool = False, hard: bool = False, hue: bool = False,
                 goal_token_dropout: float = 0.0, goal_colour: bool = False, goal_dropout_aux: bool = False,
                 goal_memory: bool = False, goal_memory_sharpness: float = MEMORY_CUE_SHARPNESS,
                 goal_memory_colour_label: bool = False, filter: float = 0.0, filter_radius: float = 0.04,
                 object_colour: bool = False, ghosts: bool = False, ghost_radius: float = 0.03):
        super().__init__()
        if ghosts and not ghost_radius > 0:
            raise ValueError(f"TargetPointer: ghost_radius must be > 0 metres, got {ghost_radius}")
        if object_colour and not goal_colour:
            raise ValueError("TargetPointer(object_colour=True) reads the instruction standardised by goal_colour's statistics: "
                             "set goal_colour=True too (PolicyConfig.pointer_goal_colour)")
        if not 0.0 <= filter < 1.0:
            raise ValueError(f"TargetPointer: filter (PolicyConfig.pointer_filter) must be in [0, 1), got {filter}")
        if filter and not filter_radius > 0:
            raise ValueError(f"TargetPointer: filter_radius (PolicyConfig.pointer_filter_radius) must be > 0 metres, got {filter_radius}")
        self.filter, self.filter_radius = float(filter), float(filter_radius)
        if goal_memory and not goal_colour:
            raise ValueError("TargetPointer(goal_memory=True) reads the instruction standardised by goal_colour's statistics: "
                             "set goal_colour=True too (PolicyConfig.pointer_goal_colour)")
        if goal_token_dropout and not goal_looks:
            raise ValueError("TargetPointer(goal_token_dropout > 0) drops the goal keys' token term, which leaves them "
                             "nothing without goal_looks=True (PolicyConfig.pointer_goal_looks)")
        if not 0.0 <= goal_token_dropout < 1.0:
            raise ValueError(f"TargetPointer: goal_token_dropout must be in [0, 1), got {goal_token_dropout}")
        if goal_dropout_aux and not goal_token_dropout:
            raise ValueError("TargetPointer(goal_dropout_aux=True) weighs its auxiliary loss by goal_token_dropout, "
                             "which is 0 (PolicyConfig.pointer_goal_token_dropout)")
        if goal_memory_sharpness <= 0:
            raise ValueError(f"TargetPointer: goal_memory_sharpness must be > 0, got {goal_memory_sharpness}")
        self.hard, self.goal_token_dropout, self.goal_dropout_aux = hard, goal_token_dropout, goal_dropout_aux
        self.goal_memory_sharpness, self.goal_memory_colour_label = goal_memory_sharpness, goal_memory_colour_label
        if goal_dropout_aux:  # (written in training only)
            self.out_keys = list(self.out_keys) + [("policy", "goal_attention_looks")]
        self.in_keys = [("uma", "q_obs"), ("objects", "centroid"), ("objects", "mask"), ("objects", "count"),
                        ("live", "color"), ("live", "group"), ("obs", "proprio"), ("task", "text_embedding"), subtask_key]
        if goal_memory:
            self.in_keys += [("memory", "mean"), ("memory", "color"), ("memory", "existence"), ("memory", "valid")]
            self.out_keys = list(self.out_keys) + [("policy", "goal_memory_colour")]
        # object_colour: the colour the sub-task's object should have (rgb) and how much it counts, from the text
        self.object_colour = _zero_mlp(text_dim + 2 * time_bands, 4, hidden=dim) if object_colour else None
        if object_colour:  # (written in training only)
            self.out_keys = list(self.out_keys) + [("policy", "object_attention_looks")]
        # ghosts: the ghost bank's vanished entries join the goal's candidates, with keys of their own
        self.ghost_radius = float(ghost_radius)
        self.ghost_key = nn.Sequential(nn.Linear(GHOST_FEATURES, dim), nn.ReLU(), nn.Linear(dim, dim)) if ghosts else None
        if ghosts:
            wanted = [("memory", "ghost", k) for k in GHOST_KEYS] + [("memory", k) for k in ("mean", "color", "t_created", "valid")]
            self.in_keys += [k for k in wanted if k not in self.in_keys]
        if self.filter:
            self.in_keys += [BELIEF, BELIEF_CENTROID, BELIEF_SUBTASK]
            self.out_keys = list(self.out_keys) + [("next", *BELIEF), ("next", *BELIEF_CENTROID), ("next", *BELIEF_SUBTASK)]
        # the object pointer's keys see appearance only (mean colour, height, size): instructions name
        # objects by colour, and with position in its keys it memorised the training layouts instead
        self.appearance = nn.Sequential(nn.Linear(5, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.subtask_key, self.time_bands, self.t_max = subtask_key, time_bands, t_max
        self.query = nn.Linear(text_dim + 2 * time_bands, 2 * dim)
        self.key = nn.Linear(dim, dim)
        self.correction = nn.Linear(text_dim + 2 * time_bands, 6)
        nn.init.zeros_(self.correction.weight)
        nn.init.zeros_(self.correction.bias)
        self.embed = nn.Sequential(nn.Linear(6 * 9, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.relation = _zero_mlp(9, dim) if relation else None
        self.goal_looks = _zero_mlp(5, dim) if goal_looks else None
        self.hue = _zero_mlp(4, dim) if hue else None
        # goal_colour: the colour the goal should have (rgb) and how much it counts (a gate), from the text
        self.goal_colour = _zero_mlp(text_dim + 2 * time_bands, 4, hidden=dim) if goal_colour else None
        # goal_memory: the colour to look for in the memory under each token and its gate. The gate starts
        # just above zero (a loaded pointer's choices move by < 0.1 logit) so that both outputs get a gradient
        # A colour taught by its label has a gate of its own: with one shared hidden layer, the goal's loss
        # on the gate still moved the colour (session 17: blue to (0.48, 0.63, 1.08) in 20 iterations)
        own_gate = goal_memory and goal_memory_colour_label
        self.goal_memory = _zero_mlp(text_dim + 2 * time_bands, 3 if own_gate else 4, hidden=dim) if goal_memory else None
        self.goal_memory_gate = _zero_mlp(text_dim + 2 * time_bands, 1, hidden=dim) if own_gate else None
        if goal_memory:
            with torch.no_grad():
                (self.goal_memory_gate if own_gate else self.goal_memory)[-1].bias[-1] = 0.01
        if goal_colour:  # the instruction embedding standardised over the training set (set_text_statistics)
            self.register_buffer("text_mean", torch.zeros(text_dim))
            self.register_buffer("text_std", torch.ones(text_dim))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from gm_rl.encodings import pe_time

        tokens, centroid = tensordict.get(("uma", "q_obs")), tensordict.get(("objects", "centroid"))
        mask = tensordict.get(("objects", "mask")).bool()
        tcp = tensordict.get(("obs", "proprio"))[..., -7:-4].to(centroid.dtype)
        tau = tensordict.get(self.subtask_key).reshape(-1)
        text = tensordict.get(("task", "text_embedding")).to(tokens.dtype)
        time = pe_time(tau, 2 * self.time_bands, self.t_max).to(tokens.dtype)
        cond = torch.cat([text, time], -1)
        b, n, d = tokens.shape
        colour = pool_objects(tensordict.get(("live", "color")), tensordict.get(("live", "group")), n)  # [B,N_o,3]
        count = tensordict.get(("objects", "count")).to(tokens.dtype).reshape(b, n, 1)
        appearance = torch.cat([colour, centroid[..., 2:] * 10, (count + 1).log() / 5], -1)
        looks = self.appearance(appearance)
        if self.hue is not None:
            looks = looks + self.hue(hue_features(colour))
        queries = self.query(cond).view(b, 2, d)
        token_keys = self.key(tokens)
        looks_logits = torch.zeros(b, n, dtype=tokens.dtype, device=tokens.device)  # [B,N_o]: the goal by its looks
        if self.goal_looks is not None:
            looks_logits = (queries[:, 1:] * self.goal_looks(appearance)).sum(-1) / d ** 0.5
        if self.goal_colour is not None:  # (goal_memory needs it: both read the standardised instruction)
            standard = torch.cat([(text - self.text_mean) / self.text_std, time], -1)
            goal_want = self.goal_colour(standard)  # [B,4]: rgb, gate (start at zero)
            looks_logits = looks_logits + colour_match(colour, goal_want)
        if self.goal_memory is not None:
            want = self.goal_memory(standard)  # [B,4]: rgb, gate ([B,3] rgb with a gate of its own)
            gate = self.goal_memory_gate(standard) if self.goal_memory_gate is not None else want[:, 3:]
            weight = tensordict.get(("memory", "existence")).to(tokens.dtype) * tensordict.get(("memory", "valid")).to(tokens.dtype)
            # a colour taught by its label is not moved by the goal's loss (which, in session 17, drew purple to the lids' grey)
            colour_wanted = want[:, :3].detach() if self.goal_memory_colour_label else want[:, :3]
            cue = memory_colour_cue(tensordict.get(("memory", "mean")).to(tokens.dtype), tensordict.get(("memory", "color")).to(tokens.dtype),
                                    weight, centroid.to(tokens.dtype), colour_wanted, sharpness=self.goal_memory_sharpness)
            tensordict.set(("policy", "goal_memory_colour"), want[:, :3])
            looks_logits = looks_logits + gate * cue * MEMORY_CUE_SCALE
        token_logits = (queries[:, 1:] * token_keys).sum(-1) / d ** 0.5
        if self.training and self.goal_dropout_aux:  # (the constructor made sure goal_token_dropout > 0)
            # the looks-only goal, for an auxiliary cross-entropy only: what acts stays the full choice
            tensordict.set(("policy", "goal_attention_looks"), looks_logits.masked_fill(~mask, -1e9).softmax(-1))
        elif self.training and self.goal_token_dropout > 0:  # per sample: the goal found by its looks alone
            keep = torch.rand(b, 1, device=tokens.device) >= self.goal_token_dropout
            token_logits = token_logits * keep.to(token_logits.dtype)
        goal_logits = (token_logits + looks_logits).masked_fill(~mask, -1e9)  # [B,N_o]
        candidates = centroid  # [B,C,3] metres world: what the goal may point at (C = N_o, + G with ghosts)
        if self.ghost_key is not None:
            ghost_logits, ghost_mean = self._ghost_logits(tensordict, queries, goal_want if self.goal_colour is not None else None)
            goal_logits = torch.cat([goal_logits, ghost_logits], -1)
            candidates = torch.cat([centroid, ghost_mean], 1)
        c = candidates.shape[1]
        filtering = self.filter and not self.training and tensordict.get(BELIEF, None) is not None
        bonus = self._carried(tensordict, candidates, tau) if filtering else centroid.new_zeros(b, 2, c)  # [B,2,C]
        goal_logits = goal_logits + bonus[:, 1]
        if self.relation is not None:
            looks = looks + self.relation(fourier(self._goal_distance(goal_logits.softmax(-1), candidates, centroid)))
        object_logits = (queries[:, :1] * looks).sum(-1) / d ** 0.5 + bonus[:, 0, :n]
        if self.object_colour is not None:  # (the constructor made sure goal_colour, and so `standard`, exists)
            want = self.object_colour(standard)  # [B,4]: rgb, gate (start at zero)
            colour_logits = colour_match(colour, want)  # [B,N_o]
            object_logits = object_logits + colour_logits
            if self.training:  # the colour match alone, for its own cross-entropy
                tensordict.set(("policy", "object_attention_looks"), colour_logits.masked_fill(~mask, -1e9).softmax(-1))
        object_logits = object_logits.masked_fill(~mask, -1e9)
        if c > n:  # the object is a body: ghosts are goals only
            object_logits = torch.cat([object_logits, object_logits.new_full((b, c - n), -1e9)], -1)
        logits = torch.stack([object_logits, goal_logits], 1)  # [B,2,C]
        attention = logits.softmax(-1)  # [B,2,C]
        if self.hard and not self.training:
            # a softmax mix puts a share of the offset on other tokens: 5% on a token 40 cm away is 2 cm
            attention = torch.nn.functional.one_hot(attention.argmax(-1), c).to(attention.dtype)
        if filtering:  # this step's belief, for the next
            belief = logits.log_softmax(-1).clamp(min=BELIEF_FLOOR)
            tensordict.set(("next", *BELIEF), belief.to(tensordict.get(BELIEF).dtype))
            tensordict.set(("next", *BELIEF_CENTROID), candidates.to(tensordict.get(BELIEF_CENTROID).dtype))
            tensordict.set(("next", *BELIEF_SUBTASK), tau.reshape(b, 1).to(torch.int64))
        rel = ((candidates - tcp.unsqueeze(1)) / UNIT).clamp(-CLIP, CLIP)  # [B,C,3]
        offset = (attention @ rel).reshape(b, 6) + self.correction(cond)
        features = fourier(offset)
        tensordict.set(("policy", "target_offset"), offset)
        tensordict.set(("policy", "target_attention"), attention)
        tensordict.set(("policy", "z_target"), self.embed(features).unsqueeze(1))
        return tensordict

    def set_text_statistics(self, embeddings: torch.Tensor, min_std: float = 1e-3) -> None:
        """Standardise ``goal_colour``'s instruction input with the mean and std of ``embeddings``
        [..., D_text] (e.g. every training step's). Why: the sentence embeddings of two instructions
        that differ in one colour word are 0.98 cosine-similar, so the colour lives in small
        differences that a head at a fine-tune's lr did not pick up; standardised, they are O(1)."""
        if self.goal_colour is None:
            return
        flat = embeddings.reshape(-1, self.text_mean.shape[0]).float()
        self.text_mean.copy_(flat.mean(0))
        self.text_std.copy_(flat.std(0).clamp(min=min_std))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a goal_colour checkpoint saved before its text statistics existed read the raw embedding
        if self.goal_colour is not None and prefix + "goal_colour.0.weight" in state_dict:
            state_dict.setdefault(prefix + "text_mean", torch.zeros_like(self.text_mean))
            state_dict.setdefault(prefix + "text_std", torch.ones_like(self.text_std))
        # a cue with a gate of its own loads the colour rows of a cue whose colour and gate were one MLP's
        if self.goal_memory_gate is not None and prefix + "goal_memory.2.weight" in state_dict:
            for name in ("goal_memory.2.weight", "goal_memory.2.bias"):
                if state_dict[prefix + name].shape[0] == 4:
                    state_dict[prefix + name] = state_dict[prefix + name][:3]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _carried(self, tensordict: TensorDictBase, centroid: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """[B,2,N_o] logits the filter adds: beta times ``carried_belief`` of the state's belief."""
        same = tensordict.get(BELIEF_SUBTASK).reshape(-1) == tau
        prev = tensordict.get(BELIEF_CENTROID).to(centroid.dtype)
        return self.filter * carried_belief(centroid, prev, tensordict.get(BELIEF).to(centroid.dtype), same, self.filter_radius)

    def _ghost_logits(self, tensordict: TensorDictBase, queries: torch.Tensor, want: torch.Tensor | None):
        """The goal logits of the ghost bank's entries [B,G] (-1e9 where ``ghost_candidates`` masks them)
        and their means [B,G,3] metres world. ``want`` [B,4]: ``goal_colour``'s rgb and gate, matched
        as for the tokens (a put-back names its cube's colour), or None."""
        mean, colour, count, t_created, keep = ghost_candidates(tensordict.get("memory"), self.ghost_radius)
        mean, colour = mean.to(queries.dtype), colour.to(queries.dtype)
        keys = self.ghost_key(ghost_features(colour, mean, count, t_created, self.t_max))  # [B,G,d]
        logits = (queries[:, 1:] * keys).sum(-1) / queries.shape[-1] ** 0.5
        if want is not None:
            logits = logits + colour_match(colour, want)
        return logits.masked_fill(~keep, -1e9), mean

    @staticmethod
    def _goal_distance(goal_attention: torch.Tensor, candidates: torch.Tensor, centroid: torch.Tensor) -> torch.Tensor:
        """Each token's xy distance to the goal the pointer chose: goal_attention [B,C] over candidates
        [B,C,3] metres (the tokens, then any ghosts), centroid [B,N_o,3] metres -> [B,N_o,1] in 0.1 m
        units. The goal estimate is detached: the object choice adapts to the goal, not the goal to the object."""
        goal = (goal_attention.detach().unsqueeze(-1) * candidates).sum(1, keepdim=True)  # [B,1,3]
        return ((centroid - goal)[..., :2].norm(dim=-1, keepdim=True) / UNIT).clamp(max=CLIP)

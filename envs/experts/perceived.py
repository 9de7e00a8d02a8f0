"""``PerceivedExpert``: a scripted expert that acts on where the encoder sees the object, not where it is.

Why: a policy with a pointer (``TargetPointer``) knows the sub-task's object only through the
Gaussian encoder's centroid of its token. If the scripted expert itself fails when given that
centroid instead of the simulator's pose, no policy built on the pointer can do better, and the
encoder is the thing to fix; if it succeeds, the gap lies in learning the expert's function. This
is the perception-ceiling check of modular pipelines (replace one ground-truth input by its
estimate, keep the rest ideal).

Estimates of the target object's position (``mode``):
- ``"true"``: the simulator's pose (the expert unchanged; errors are still recorded);
- ``"sampled"``: the centroid of the live Gaussians of the object's token, as the pointer sees it
  (``GaussianEncoder`` sampling, the token chosen by ``target_slot`` from the privileged labels, so
  the pointer's choice is perfect and only the geometry is tested);
- ``"dense"``: the mean unprojected point over every pixel of the object in every view.
Both estimates are of the visible surface, so they sit about 1 cm off the object's centre; ``bias``
[3] metres is subtracted before the expert acts. When the object is out of view the last estimate is
kept. The goal stays the simulator's.

Reads what the wrapped expert reads plus ``("obs", rgb|depth|segmentation|intrinsics|cam2world)``
and ``("privileged","segmentation"|"object_pose")``; writes ``"action"`` [B,7]. ``errors`` collects one row
per step and estimate: (estimate - true) [3] metres, TCP-to-object distance, grasped.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from gm_rl.envs.experts.base import ScriptedExpert
from gm_rl.modules.target_head import target_body, target_slot

MODES = ("true", "sampled", "dense")
OBS = [("obs", k) for k in ("rgb", "depth", "segmentation", "intrinsics", "cam2world")]


def dense_centroid(depth, intrinsics, cam2world, body_segmentation, body):
    """Mean world point of every valid pixel of ``body`` [B] in every view.

    depth [B,V,H,W] metres; intrinsics [B,V,3,3]; cam2world [B,V,4,4] (OpenCV); body_segmentation
    [B,V,H,W] body ids -> (centroid [B,3] metres, seen [B] bool; centroid 0 where unseen)."""
    from gm_rl.modules.gaussian_encoder import MAX_DEPTH, unproject

    b, v, h, w = depth.shape
    depth = torch.nan_to_num(depth.float())
    mine = (body_segmentation == body.view(b, 1, 1, 1)) & (depth > 0) & (depth < MAX_DEPTH)  # [B,V,H,W]
    rows, cols = torch.meshgrid(torch.arange(h, device=depth.device), torch.arange(w, device=depth.device), indexing="ij")
    uv = torch.stack([cols, rows], -1).float().add(0.5).reshape(1, 1, h * w, 2).expand(b, v, -1, -1)
    points = unproject(depth.reshape(b * v, h * w), intrinsics.float().reshape(b * v, 1, 3, 3).expand(-1, h * w, -1, -1),
                       cam2world.float().reshape(b * v, 1, 4, 4).expand(-1, h * w, -1, -1), uv.reshape(b * v, h * w, 2))
    weight = mine.reshape(b, v * h * w, 1).float()
    count = weight.sum(1)
    centroid = (points.reshape(b, v * h * w, 3) * weight).sum(1) / count.clamp(min=1)
    return centroid, count.squeeze(-1) > 0


class PerceivedExpert(ScriptedExpert):
    """``expert`` acting on a perceived position of its target object (see the module docstring).

    Args: expert: the task's ``ScriptedExpert``; encoder: a ``GaussianEncoder`` (its pixel sampling and
    grouping, as in the policy); mode: one of ``MODES``; bias: [3] metres subtracted from the estimate.
    """

    def __init__(self, expert: ScriptedExpert, encoder, mode: str = "sampled", bias=(0.0, 0.0, 0.0)):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"PerceivedExpert mode must be one of {MODES}, got {mode!r}")
        self.expert, self.encoder, self.mode = expert, encoder, mode
        self.in_keys = list(dict.fromkeys([*expert.in_keys, *OBS, ("privileged", "segmentation"), ("privileged", "object_pose")]))
        self.register_buffer("bias", torch.as_tensor(bias, dtype=torch.float32).reshape(3))
        self.errors: dict[str, list] = {"sampled": [], "dense": []}
        self.last = None

    def reset(self) -> None:
        """Forget the last estimate (call between episodes)."""
        self.last = None

    def sampled_centroid(self, td: TensorDictBase, target: torch.Tensor):
        """The centroid of the token of the object at ``target`` [B,7] among the encoder's live
        Gaussians -> ([B,3], seen [B])."""
        from gm_rl.modules.gaussian_labeler import GaussianLabeler

        x = td.select(*OBS, ("privileged", "segmentation"), ("privileged", "object_pose")).clone()
        GaussianLabeler()(self.encoder(x))
        slot = target_slot(x.get(("live", "group")), x.get(("live", "label", "body_id")),
                           x.get(("privileged", "object_pose")).float(), target, self.encoder.cfg.max_objects)
        centroid = x.get(("objects", "centroid"))[torch.arange(slot.shape[0]), slot.clamp(min=0)]
        return centroid, slot >= 0

    def act(self, td: TensorDictBase) -> torch.Tensor:
        true = td.get(("privileged", "target_pose")).float()
        body = target_body(td.get(("privileged", "object_pose")).float(), true)
        estimates = {"sampled": self.sampled_centroid(td, true),
                     "dense": dense_centroid(td.get(("obs", "depth")), td.get(("obs", "intrinsics")), td.get(("obs", "cam2world")),
                                             td.get(("privileged", "segmentation")), body)}
        distance = (true[:, :3] - td.get(("privileged", "tcp_pose"))[:, :3].float()).norm(dim=-1, keepdim=True)
        grasped = td.get(("privileged", "is_grasped")).reshape(-1, 1).float()
        for name, (estimate, seen) in estimates.items():
            rows = torch.cat([estimate - true[:, :3], distance, grasped], -1)[seen]
            self.errors[name] += rows.tolist()
        if self.mode == "true":
            return self.expert.act(td)
        estimate, seen = estimates[self.mode]
        estimate = estimate - self.bias
        previous = true[:, :3] if self.last is None else self.last  # never seen yet: nothing better
        self.last = torch.where(seen.unsqueeze(-1), estimate, previous)
        perceived = td.clone(False).set(("privileged", "target_pose"), torch.cat([self.last, true[:, 3:]], -1))
        return self.expert.act(perceived)

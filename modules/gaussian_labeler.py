"""``GaussianLabeler``: ground-truth body labels for live Gaussians, for losses and metrics only.

It reads ``("privileged", ...)``, so it is never part of a deployable policy: training and
evaluation insert it after the ``GaussianEncoder`` (``make_policy(..., labels=True)``) so that
inserted memory Gaussians carry ``("memory","label", ...)`` (DESIGN section 4).
"""
from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gm_rl.metrics import label_live_gaussians


class GaussianLabeler(TensorDictModuleBase):
    in_keys = [("live", "pixel"), ("live", "mean"), ("privileged", "segmentation"), ("privileged", "object_pose")]
    out_keys = [("live", "label", "body_id"), ("live", "label", "body_coords")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        body, coords = label_live_gaussians(
            tensordict.get("live"), tensordict.get(("privileged", "segmentation")), tensordict.get(("privileged", "object_pose"))
        )
        tensordict.set(("live", "label", "body_id"), body)
        tensordict.set(("live", "label", "body_coords"), coords)
        return tensordict

"""Pure tensor functions that turn ManiSkill sensor output into DESIGN section 4 observation keys.

ManiSkill (CPU render backend) returns per camera ``rgb`` uint8 [n,H,W,3], ``depth`` int16
millimetres [n,H,W,1], ``segmentation`` int16 per-scene ids [n,H,W,1], ``intrinsic_cv`` [n,3,3]
and ``extrinsic_cv`` (world -> OpenCV camera) [n,3,4].
"""
from __future__ import annotations

import torch

BACKGROUND = 0
"""Segmentation id of background / sky / scene furniture, in both frame-local and privileged maps."""
PRIVILEGED_ROBOT = -1
"""Privileged segmentation id of every robot link."""


def depth_to_metres(depth_mm: torch.Tensor) -> torch.Tensor:
    """``depth_mm``: [..., H, W, 1] int16 millimetres -> [..., H, W] float32 metres (0 = no hit)."""
    return depth_mm.squeeze(-1).to(torch.float32) / 1000.0


def cam2world_from_extrinsic(extrinsic_cv: torch.Tensor) -> torch.Tensor:
    """``extrinsic_cv``: [..., 3, 4] world->camera (OpenCV: x right, y down, z forward).

    Returns cam2world [..., 4, 4] in the same OpenCV camera convention, computed in closed form
    (R^T, -R^T t) rather than by a general inverse so it stays exactly orthonormal.
    """
    rot = extrinsic_cv[..., :3, :3]
    trans = extrinsic_cv[..., :3, 3:]
    out = torch.zeros(*extrinsic_cv.shape[:-2], 4, 4, dtype=extrinsic_cv.dtype, device=extrinsic_cv.device)
    rot_t = rot.transpose(-1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3:] = -rot_t @ trans
    out[..., 3, 3] = 1.0
    return out


def build_id_lut(max_id: int, robot_ids, background_ids, object_ids) -> torch.Tensor:
    """Lookup table: per-scene segmentation id -> privileged id.

    Privileged ids: 0 = background, -1 = any robot link, k in 1..K = the k-th entry of
    ``object_ids`` (the order of ``("privileged","object_pose")``). Ids seen in no list map to
    background (e.g. invisible goal sites).
    """
    lut = torch.full((max_id + 1,), BACKGROUND, dtype=torch.int64)
    for i in background_ids:
        lut[i] = BACKGROUND
    for i in robot_ids:
        lut[i] = PRIVILEGED_ROBOT
    for k, i in enumerate(object_ids):
        lut[i] = k + 1
    return lut


def privileged_segmentation(raw: torch.Tensor, lut: torch.Tensor) -> torch.Tensor:
    """``raw``: [..., H, W] per-scene ids (any int dtype) -> [..., H, W] int64 privileged ids."""
    raw = raw.to(torch.int64).clamp_(0, lut.numel() - 1)
    return lut[raw]


def frame_local_segmentation(privileged: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Relabel privileged ids into frame-local instance ids that carry no identity across frames.

    ``privileged``: [n, V, H, W] int64 (0 background, -1 robot, 1..K objects). Returns int64 of the
    same shape with 0 = background and the segments present in env i's frame (robot included, as
    one segment) numbered 1..S_i in a random order drawn from ``generator``. The numbering is
    shared by the V views of one frame, so a segment is the same object in every view.
    """
    # Ids are a small dense range, so a bincount + lookup table replaces torch.unique (a sort,
    # ~100x slower, and pathologically slow under CPU contention with the renderer's threads).
    shifted = privileged - PRIVILEGED_ROBOT  # robot -> 0, background -> 1, objects -> 2..K+1
    num_ids = int(shifted.max()) + 1 if shifted.numel() else 1
    out = torch.empty_like(privileged)
    for i in range(privileged.shape[0]):
        present = torch.bincount(shifted[i].flatten(), minlength=num_ids) > 0
        present[BACKGROUND - PRIVILEGED_ROBOT] = False
        lut = torch.zeros(num_ids, dtype=torch.int64)
        lut[present] = torch.randperm(int(present.sum()), generator=generator) + 1
        out[i] = lut[shifted[i]]
    return out

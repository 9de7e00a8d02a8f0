"""Pictures people would rather look at than read: view montages of env observations."""
from __future__ import annotations

import os
import tempfile

import numpy as np
import torch


def colorize_depth(depth: torch.Tensor) -> np.ndarray:
    """``depth``: [H, W] metres (0 = no hit) -> [H, W, 3] uint8, near = bright, no hit = black."""
    import matplotlib

    d = depth.detach().cpu().numpy().astype(np.float32)
    hit = d > 0
    out = np.zeros((*d.shape, 3), dtype=np.uint8)
    if hit.any():
        lo, hi = np.percentile(d[hit], [1, 99])
        norm = 1.0 - np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        out = (matplotlib.colormaps["magma"](norm)[..., :3] * 255).astype(np.uint8)
        out[~hit] = 0
    return out


def colorize_segmentation(seg: torch.Tensor) -> np.ndarray:
    """``seg``: [H, W] int ids (0 = background) -> [H, W, 3] uint8 with a fixed colour per id."""
    s = seg.detach().cpu().numpy().astype(np.int64)
    rng = np.random.default_rng(12345)
    palette = rng.integers(40, 256, size=(max(int(s.max()) + 1, 1) + 1, 3)).astype(np.uint8)
    palette[0] = 0
    return palette[np.clip(s, 0, None)]


def view_montage(td, index=()) -> np.ndarray:
    """Rows rgb / depth / frame-local segmentation, one column per view, of env tensordict ``td``.

    ``td`` holds ``("obs","rgb")`` [..., V, H, W, 3] etc.; ``index`` picks one element of its batch dims.
    Returns [3H, V*W, 3] uint8.
    """
    rgb = td.get(("obs", "rgb"))[index]
    depth = td.get(("obs", "depth"))[index]
    seg = td.get(("obs", "segmentation"))[index]
    rows = [
        np.concatenate([rgb[v].cpu().numpy() for v in range(rgb.shape[0])], axis=1),
        np.concatenate([colorize_depth(depth[v]) for v in range(depth.shape[0])], axis=1),
        np.concatenate([colorize_segmentation(seg[v]) for v in range(seg.shape[0])], axis=1),
    ]
    return np.concatenate(rows, axis=0)


def save_png(image: np.ndarray, path: str) -> str:
    """Write ``image`` [H, W, 3] uint8 to ``path`` atomically (temp file + rename); returns path."""
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=os.path.dirname(os.path.abspath(path)))
    os.close(fd)
    try:
        Image.fromarray(image).save(tmp, format="PNG")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path

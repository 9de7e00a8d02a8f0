"""Render the Gaussian memory from any camera: colour, or a heatmap of the learned gate eta.

The paper's qualitative figure shows, under the RGB observations, the memory rendered from the
accumulated observations (middle row) and the eta heatmap (bottom row: blue = preserve, red =
update aggressively). ``render_memory`` does both with the tile rasterizer (gsplat on CUDA).
"""
from __future__ import annotations

import torch

from gm_rl.render.rasterizer import rasterize_gaussians


def eta_colors(eta: torch.Tensor) -> torch.Tensor:
    """eta [..., N] in [0,1] -> RGB [..., N, 3] on a blue (0, preserve) to red (1, update) scale."""
    import matplotlib

    cmap = matplotlib.colormaps["coolwarm"]
    rgb = cmap(eta.detach().clamp(0, 1).cpu().numpy())[..., :3]
    return torch.as_tensor(rgb, dtype=torch.float32, device=eta.device)


def render_memory(memory, intrinsics, cam2world, height: int, width: int, *, eta=None, background=(1.0, 1.0, 1.0)):
    """Render one memory (no batch dim) from one camera.

    memory: TensorDict of ``mean`` [N,3], ``log_scale`` [N,3], ``quat`` [N,4], ``opacity`` [N,1],
    ``color`` [N,3], ``valid`` [N]; intrinsics [3,3]; cam2world [4,4] (OpenCV).
    With ``eta`` [N] the Gaussians are coloured by eta instead of their colour.
    Returns image [H,W,3] float in [0,1].
    """
    color = memory.get("color") if eta is None else eta_colors(eta)
    out = rasterize_gaussians(
        memory.get("mean"), memory.get("log_scale"), memory.get("quat"), memory.get("opacity"), color,
        intrinsics, cam2world, height, width, valid=memory.get("valid"),
        background=torch.tensor(background, dtype=color.dtype, device=color.device),
    )
    return out["color"].clamp(0, 1)

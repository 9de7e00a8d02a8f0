"""Rendering of Gaussian scene memory: a device-agnostic torch tile rasterizer (gsplat on CUDA)."""
from gm_rl.render.memory_view import eta_colors, render_memory
from gm_rl.render.rasterizer import (
    covariance_from_scale_quat,
    project_gaussians,
    rasterize_gaussians,
)

__all__ = ["covariance_from_scale_quat", "eta_colors", "project_gaussians", "rasterize_gaussians", "render_memory"]

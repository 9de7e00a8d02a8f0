"""Differentiable tile rasterizer for 3D Gaussians, in plain torch (runs on any device).

This follows the 3D Gaussian Splatting renderer of Kerbl et al., "3D Gaussian Splatting for
Real-Time Radiance Field Rendering" (SIGGRAPH 2023): each Gaussian is projected to a 2D
Gaussian with the local affine (EWA) approximation of Zwicker et al., "EWA Volume Splatting"
(IEEE Visualization 2001), binned into 16x16 pixel tiles by its 3-sigma bounding box, and the
Gaussians of each tile are depth-sorted and alpha-composited front to back. The code is our
own; gsplat is used instead when it is installed and the tensors are on CUDA, because it
compiles CUDA kernels and cannot run on CPU.

Conventions:
- camera frame is OpenCV (x right, y down, z forward); ``cam2world`` maps camera to world;
- pixel (row i, column j) has its centre at continuous coordinates (j + 0.5, i + 0.5), the same
  as gsplat, so an ideal camera with ``cx = W / 2`` is centred on the image;
- a Gaussian contributes only inside its 3-sigma ellipse (Mahalanobis distance <= 3). 3DGS
  and gsplat keep the tail inside whichever tiles the bounding box touched, which makes the
  image depend on the tile size; the cut makes tiling an exact culling (tail alpha there is
  at most ``0.011 * opacity``, the only known difference from the gsplat backend).
"""
from __future__ import annotations

import importlib.util
import math

import torch

__all__ = ["covariance_from_scale_quat", "project_gaussians", "rasterize_gaussians"]

ALPHA_MAX = 0.99  # 3DGS: keeps 1 - alpha > 0 so transmittance stays invertible
ALPHA_MIN = 1.0 / 255.0  # 3DGS: below one 8-bit level a splat is skipped
T_MIN = 1e-4  # 3DGS: a pixel stops accepting splats once its transmittance would drop below
DILATION = 0.3  # 3DGS low-pass filter (px^2): every splat covers at least about one pixel
SIGMA_CUT = 3.0
POWER_CUT = -0.5 * SIGMA_CUT ** 2  # exponent of the Gaussian at the 3-sigma ellipse
LOG_T_MIN = math.log(T_MIN)
CHUNK = 512  # splats composited at once per tile


def _quat_to_rotmat(quat: torch.Tensor) -> torch.Tensor:
    """quat [..., 4] wxyz (any norm) -> rotation [..., 3, 3]."""
    w, x, y, z = torch.nn.functional.normalize(quat, dim=-1).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, -1).reshape(*quat.shape[:-1], 3, 3)


def covariance_from_scale_quat(log_scale: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """World-frame covariance Sigma = R S S^T R^T.

    Args:
        log_scale: [..., 3] natural log of the per-axis standard deviations (metres).
        quat: [..., 4] rotation as a wxyz quaternion; normalised here, so any non-zero norm works.
    Returns:
        Sigma: [..., 3, 3] symmetric positive semi-definite.
    """
    m = _quat_to_rotmat(quat) * log_scale.exp().unsqueeze(-2)  # R S: scales the columns of R
    return m @ m.transpose(-1, -2)


def _image_size(intrinsics, height, width):
    # Without an explicit size assume a centred principal point (cx = W / 2).
    h = height if height is not None else 2.0 * float(intrinsics[1, 2])
    w = width if width is not None else 2.0 * float(intrinsics[0, 2])
    return h, w


def _ewa_jacobian(p_cam, z, fx, fy, cx, cy, height, width):
    """Jacobian [N, 2, 3] of the pinhole projection at each camera-frame mean."""
    # As in 3DGS/gsplat, evaluate J at a point clamped to a little beyond the frustum:
    # far off-screen Gaussians otherwise get huge, unstable 2D covariances.
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = z * (p_cam[:, 0] / z).clamp(-(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = z * (p_cam[:, 1] / z).clamp(-(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(z)
    row0 = torch.stack([fx / z, zero, -fx * tx / (z * z)], -1)
    row1 = torch.stack([zero, fy / z, -fy * ty / (z * z)], -1)
    return torch.stack([row0, row1], -2)


def project_gaussians(
    mean: torch.Tensor,
    cov: torch.Tensor,
    intrinsics: torch.Tensor,
    cam2world: torch.Tensor,
    near: float = 0.01,
    *,
    height: float | None = None,
    width: float | None = None,
) -> dict[str, torch.Tensor]:
    """Project 3D Gaussians to image-plane 2D Gaussians (EWA splatting, Zwicker et al. 2001).

    Args:
        mean: [N, 3] metres, world frame.
        cov: [N, 3, 3] world-frame covariance (m^2).
        intrinsics: [3, 3] pinhole K (fx, fy, cx, cy in pixels; skew ignored).
        cam2world: [4, 4] camera-to-world pose, OpenCV camera frame (x right, y down, z forward).
        near: near plane (metres along camera z); Gaussians with z <= near are not visible.
        height, width: image size in pixels for the visibility test and the Jacobian clamp;
            default 2 * cy and 2 * cx (a centred principal point).
    Returns:
        dict with
        ``means2d`` [N, 2] pixels (u right, v down; pixel (i, j) is centred at (j + .5, i + .5)),
        ``cov2d`` [N, 2, 2] px^2, J W Sigma W^T J^T + 0.3 I (3DGS low-pass dilation),
        ``conic`` [N, 3] the upper triangle (a, b, c) of cov2d^-1,
        ``depth`` [N] camera-frame z (metres),
        ``radius`` [N] pixels, 3 sigma along the major axis of cov2d,
        ``visible`` [N] bool: in front of the near plane and the 3-sigma box overlaps the image.
    Values of non-visible Gaussians are finite but meaningless.
    """
    height, width = _image_size(intrinsics, height, width)
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    rot_wc = cam2world[:3, :3].transpose(0, 1)
    p_cam = (mean - cam2world[:3, 3]) @ rot_wc.transpose(0, 1)
    depth = p_cam[:, 2]
    z = depth.clamp_min(near)  # keeps culled Gaussians finite (and their gradients NaN-free)
    means2d = torch.stack([fx * p_cam[:, 0] / z + cx, fy * p_cam[:, 1] / z + cy], -1)
    t = _ewa_jacobian(p_cam, z, fx, fy, cx, cy, height, width) @ rot_wc
    cov2d = t @ cov @ t.transpose(-1, -2)
    cov2d = cov2d + DILATION * torch.eye(2, dtype=cov2d.dtype, device=cov2d.device)
    a, b, c = cov2d[:, 0, 0], cov2d[:, 0, 1], cov2d[:, 1, 1]
    det = a * c - b * b
    conic = torch.stack([c, -b, a], -1) / det.clamp_min(1e-12).unsqueeze(-1)
    mid = 0.5 * (a + c)
    # 3DGS floors the discriminant at 0.1 so near-isotropic splats get a safe radius.
    radius = SIGMA_CUT * (mid + (mid * mid - det).clamp_min(0.1).sqrt()).sqrt()
    u, v = means2d.detach().unbind(-1)
    r = radius.detach()
    on_image = (u + r > 0) & (u - r < width) & (v + r > 0) & (v - r < height)
    visible = (depth > near) & (det > 0) & on_image
    return {"means2d": means2d, "cov2d": cov2d, "conic": conic, "depth": depth,
            "radius": radius, "visible": visible}


def _pixel_layout(height, width, tile_size, device, dtype):
    """Pixel centres grouped by tile: xy [H*W, 2], tile offsets [n_tiles + 1], inverse perm."""
    tiles_x = math.ceil(width / tile_size)
    ys, xs = torch.meshgrid(torch.arange(height, device=device),
                            torch.arange(width, device=device), indexing="ij")
    tile = ((ys // tile_size) * tiles_x + xs // tile_size).flatten()
    perm = torch.sort(tile, stable=True).indices
    n_tiles = tiles_x * math.ceil(height / tile_size)
    offsets = torch.zeros(n_tiles + 1, dtype=torch.long, device=device)
    offsets[1:] = torch.bincount(tile, minlength=n_tiles).cumsum(0)
    xy = torch.stack([xs.flatten(), ys.flatten()], -1)[perm].to(dtype) + 0.5
    return xy, offsets.tolist(), torch.argsort(perm)


def _bin_gaussians(means2d, radius, depth, height, width, tile_size):
    """Per tile, the indices of the Gaussians whose 3-sigma box touches it, nearest first.

    Returns (gauss_ids [M] long, offsets: list of n_tiles + 1 ints into gauss_ids).
    """
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    # Pairs built in depth order stay depth-sorted within a tile after a stable sort by tile.
    order = torch.argsort(depth, stable=True)
    u, v, r = means2d[order, 0], means2d[order, 1], radius[order]
    x0 = ((u - r) / tile_size).floor().clamp(0, tiles_x - 1).long()
    x1 = ((u + r) / tile_size).floor().clamp(0, tiles_x - 1).long()
    y0 = ((v - r) / tile_size).floor().clamp(0, tiles_y - 1).long()
    y1 = ((v + r) / tile_size).floor().clamp(0, tiles_y - 1).long()
    nx, counts = x1 - x0 + 1, (x1 - x0 + 1) * (y1 - y0 + 1)
    owner = torch.repeat_interleave(torch.arange(len(order), device=depth.device), counts)
    k = torch.arange(len(owner), device=depth.device) - (counts.cumsum(0) - counts)[owner]
    tile = (y0[owner] + k // nx[owner]) * tiles_x + x0[owner] + k % nx[owner]
    tile, sort = torch.sort(tile, stable=True)
    offsets = torch.zeros(tiles_x * tiles_y + 1, dtype=torch.long, device=depth.device)
    offsets[1:] = torch.bincount(tile, minlength=tiles_x * tiles_y).cumsum(0)
    return order[owner[sort]], offsets.tolist()


def _composite(pix, mu, conic, opacity, feats, log_t0):
    """Front-to-back compositing of K depth-sorted splats over P pixels.

    Args: pix [P, 2], mu [K, 2], conic [K, 3], opacity [K], feats [K, F],
        log_t0 [P] log transmittance left by the splats in front of these.
    Returns: sum_i w_i f_i [P, F], sum_i w_i [P] and the log transmittance behind them [P].
    """
    dx = pix[:, None, 0] - mu[None, :, 0]
    dy = pix[:, None, 1] - mu[None, :, 1]
    power = -0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) - conic[:, 1] * dx * dy
    keep = (power <= 0) & (power >= POWER_CUT)
    # Clamping before exp only touches splats cut anyway; it keeps denormals (slow on CPU) out.
    alpha = (opacity * power.clamp_min(POWER_CUT - 1).exp()).clamp(max=ALPHA_MAX)
    keep = keep & (alpha >= ALPHA_MIN)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    # Log space: a plain cumprod underflows and its backward divides by the running product.
    log_1m = torch.log1p(-alpha)
    log_t = log_t0[:, None] + log_1m.cumsum(-1)
    # 3DGS stops a pixel before the splat that would take T below T_MIN; T only falls, so
    # the accepted splats are exactly those whose transmittance *after* them is >= T_MIN.
    live = (log_t >= LOG_T_MIN).detach()
    weight = alpha * (log_t - log_1m).clamp_min(LOG_T_MIN - 1).exp() * live
    return weight @ feats, weight.sum(-1), log_t[:, -1]


def _render_tile(pix, mu, conic, opacity, feats):
    """One tile's depth-sorted splats, CHUNK at a time -> [P, F + 1] (features, alpha).

    Chunking bounds the [P, K] temporaries and lets a tile stop early once every pixel
    is opaque, which is most of the work saved in dense scenes.
    """
    acc, log_t = feats.new_zeros(len(pix), feats.shape[1] + 1), feats.new_zeros(len(pix))
    for k in range(0, len(mu), CHUNK):
        s = slice(k, k + CHUNK)
        f, a, log_t = _composite(pix, mu[s], conic[s], opacity[s], feats[s], log_t)
        acc = acc + torch.cat([f, a[:, None]], -1)
        if bool((log_t < LOG_T_MIN).all()):
            break
    return acc


def _empty_render(height, width, background, ref):
    alpha = ref.new_zeros(height, width)
    return {"color": background.expand(height, width, -1).clone(), "alpha": alpha,
            "depth": alpha.clone()}


def _rasterize_torch(mean, log_scale, quat, opacity, color, intrinsics, cam2world,
                     height, width, valid, background, tile_size, near):
    cov = covariance_from_scale_quat(log_scale, quat)
    proj = project_gaussians(mean, cov, intrinsics, cam2world, near, height=height, width=width)
    ids = (proj["visible"] & valid).nonzero().squeeze(1)
    if ids.numel() == 0:
        return _empty_render(height, width, background, mean)
    mu, conic = proj["means2d"][ids], proj["conic"][ids]
    depth, op = proj["depth"][ids], opacity[ids, 0]
    feats = torch.cat([color[ids], depth[:, None]], -1)  # depth rides along as a channel
    with torch.no_grad():
        g_ids, g_off = _bin_gaussians(mu, proj["radius"][ids], depth, height, width, tile_size)
    pix, p_off, inv_perm = _pixel_layout(height, width, tile_size, mean.device, mean.dtype)
    chunks = []
    for t in range(len(p_off) - 1):
        sel = g_ids[g_off[t]:g_off[t + 1]]
        chunks.append(_render_tile(pix[p_off[t]:p_off[t + 1]], mu[sel], conic[sel], op[sel],
                                   feats[sel]))
    out = torch.cat(chunks)[inv_perm].reshape(height, width, -1)
    acc_color, acc_depth, alpha = out[..., :-2], out[..., -2], out[..., -1]
    # alpha of a covered pixel is >= 1/255, so the division is well conditioned.
    return {"color": acc_color + (1 - alpha)[..., None] * background,
            "alpha": alpha, "depth": acc_depth / alpha.clamp_min(1e-10)}


def _rasterize_gsplat(mean, log_scale, quat, opacity, color, intrinsics, cam2world,
                      height, width, valid, background, tile_size, near):
    import gsplat

    ids = valid.nonzero().squeeze(1)
    if ids.numel() == 0:
        return _empty_render(height, width, background, mean)
    colors, alphas, _ = gsplat.rasterization(
        means=mean[ids], quats=quat[ids], scales=log_scale[ids].exp(),
        opacities=opacity[ids, 0], colors=color[ids],
        viewmats=torch.linalg.inv(cam2world)[None], Ks=intrinsics[None],
        width=width, height=height, near_plane=near, eps2d=DILATION, tile_size=tile_size,
        packed=False, backgrounds=background[None], render_mode="RGB+ED")
    return {"color": colors[0, ..., :-1], "alpha": alphas[0, ..., 0], "depth": colors[0, ..., -1]}


def _use_gsplat(backend, mean):
    if backend not in ("auto", "torch", "gsplat"):
        raise ValueError(f"unknown backend {backend!r}; use 'auto', 'torch' or 'gsplat'")
    if backend == "auto":
        return mean.is_cuda and importlib.util.find_spec("gsplat") is not None
    return backend == "gsplat"


def rasterize_gaussians(
    mean: torch.Tensor,
    log_scale: torch.Tensor,
    quat: torch.Tensor,
    opacity: torch.Tensor,
    color: torch.Tensor,
    intrinsics: torch.Tensor,
    cam2world: torch.Tensor,
    height: int,
    width: int,
    *,
    valid: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
    tile_size: int = 16,
    near: float = 0.01,
    backend: str = "auto",
) -> dict[str, torch.Tensor]:
    """Render 3D Gaussians into one view (3DGS-style tile rasterization), differentiably.

    Unbatched shapes (a leading batch dim B on every per-scene tensor is also accepted; the
    outputs then get it too; ``intrinsics``/``cam2world``/``background`` may stay unbatched
    to share one camera/background across the batch):
        mean: [N, 3] metres, world frame.
        log_scale: [N, 3] log standard deviations (metres) along the Gaussian's axes.
        quat: [N, 4] wxyz rotation (normalised inside).
        opacity: [N, 1] in (0, 1) (already activated).
        color: [N, C] any number of channels (RGB, features, ...).
        intrinsics: [3, 3] pinhole K in pixels.
        cam2world: [4, 4] OpenCV camera frame (x right, y down, z forward).
        height, width: output size in pixels.
        valid: [N] bool, False slots contribute nothing (default: all valid).
        background: [C] colour behind the splats (default zeros).
        tile_size: tile edge in pixels; the image does not depend on it.
        near: near plane in metres.
        backend: "torch" (ours, any device), "gsplat" (CUDA only) or "auto" (gsplat when it
            is installed and the tensors are on CUDA, else torch).
    Returns:
        dict with ``color`` [H, W, C] = sum_i w_i c_i + T_final * background,
        ``alpha`` [H, W] accumulated opacity sum_i w_i = 1 - T_final,
        ``depth`` [H, W] alpha-normalised expected camera z, sum_i w_i z_i / alpha (0 where
        alpha = 0), where w_i = alpha_i prod_{j<i} (1 - alpha_j) over depth-sorted splats.
    Differentiable w.r.t. mean, log_scale, quat, opacity and color (and the camera).
    """
    if mean.dim() == 3:
        return _rasterize_batch(mean, log_scale, quat, opacity, color, intrinsics, cam2world,
                                height, width, valid=valid, background=background,
                                tile_size=tile_size, near=near, backend=backend)
    if valid is None:
        valid = torch.ones(mean.shape[0], dtype=torch.bool, device=mean.device)
    if background is None:
        background = color.new_zeros(color.shape[-1])
    fn = _rasterize_gsplat if _use_gsplat(backend, mean) else _rasterize_torch
    return fn(mean, log_scale, quat, opacity, color, intrinsics, cam2world,
              int(height), int(width), valid.bool(), background, int(tile_size), near)


def _rasterize_batch(mean, log_scale, quat, opacity, color, intrinsics, cam2world,
                     height, width, *, valid, background, **kwargs):
    def item(x, b, unbatched_dim):
        return x if x is None or x.dim() == unbatched_dim else x[b]

    outs = [rasterize_gaussians(
        mean[b], log_scale[b], quat[b], opacity[b], color[b], item(intrinsics, b, 2),
        item(cam2world, b, 2), height, width, valid=item(valid, b, 1),
        background=item(background, b, 1), **kwargs) for b in range(mean.shape[0])]
    return {k: torch.stack([o[k] for o in outs]) for k in ("color", "alpha", "depth")}

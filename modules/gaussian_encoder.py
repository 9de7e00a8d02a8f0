"""``GaussianEncoder``: multi-view RGB-D -> M live Gaussians -> N_o object groups (FF-3DGS substitute).

MVSplat weights cannot be downloaded here, and the simulator gives depth, so the encoder is
pixel-aligned like pixelSplat/MVSplat heads (Charatan et al. 2024; Chen et al. 2024): every sampled
pixel becomes one Gaussian whose mean is the depth unprojection (ray origin + depth * direction)
plus a bounded learned depth residual, and whose log-scale (footprint ~ depth / focal length),
rotation, opacity (bias init about -2) and feature come from a small CNN (DESIGN section 5).

Grouping into objects:
- ``"segmentation"``: the sensor's frame-local instance ids (ids carry no identity across frames;
  persistence comes from the memory);
- ``"cluster"``: k-means on position and colour, which never reads the simulator's segmentation,
  so the method runs on a real camera.

Reads ``("obs", rgb|depth|segmentation|intrinsics|cam2world)``; writes ``("live", ...)``:
``mean`` [B,M,3] metres world frame, ``log_scale`` [B,M,3], ``quat`` [B,M,4] wxyz, ``opacity``
[B,M,1], ``color`` [B,M,3] in [0,1], ``feature`` [B,M,F], ``valid`` [B,M] bool, ``group`` [B,M]
int64 (object slot in 0..N_o-1, -1 = none), ``pixel`` [B,M] int64 (flat index into V*H*W, for
labels gathered outside the policy); and ``("objects", ...)``: ``centroid`` [B,N_o,3], ``count``
[B,N_o], ``mask`` [B,N_o] bool.

Bad input (tests/test_bad_input.py):
- depth 0, inf, NaN, negative or beyond ``MAX_DEPTH`` means no hit: such pixels are sampled only
  when too few valid ones exist and then come out ``valid=False`` with mean 0, never NaN;
- a frame without any valid pixel gives no object token (``("objects","mask")`` all False);
- more segments than ``EncoderConfig.max_objects``: the largest (most sampled Gaussians) keep a
  token, ties to the lower id; the Gaussians of the others get ``group=-1`` (live, never inserted);
  negative segmentation ids mean "no segment" (``group=-1``); huge ids are renumbered;
- wrong dtypes, mismatched view sizes and NaN/inf or zero-focal cameras raise ``ValueError``
  naming the key (:func:`check_views`, which also lists the accepted casts).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from gm_rl.config import EncoderConfig

OBS_KEYS = [("obs", k) for k in ("rgb", "depth", "segmentation", "intrinsics", "cam2world")]
LIVE_KEYS = ["mean", "log_scale", "quat", "opacity", "color", "feature", "valid", "group", "pixel"]
MAX_DEPTH = 5.0  # metres; farther hits are treated as background sky
# Segmentation-free k-means feature scales (metres per unit): height above the table and colour
# separate objects from the table better than planar position does.
HEIGHT_WEIGHT = 3.0
COLOR_WEIGHT = 4.0


def check_views(rgb, depth, seg, intrinsics, cam2world) -> None:
    """Clear errors for malformed multi-view input; each message names the key, what is expected
    and what was received.

    Accepted as documented casts (not errors): depth of any float dtype (float64 -> float32),
    segmentation of any integer dtype (-> int64), intrinsics/cam2world of any float dtype
    (-> float32). Rejected: rgb that is not uint8 (a float image in [0, 1] or [0, 255] is
    ambiguous), integer depth (millimetres or metres?), float segmentation (interpolated ids
    are not ids), views whose rgb/depth/segmentation sizes differ, NaN/inf camera matrices and
    intrinsics without positive focal lengths (they would put NaN into every mean).

    All views of a frame share one (H, W): they are stacked in one tensor on dim V.
    """
    if rgb.dtype != torch.uint8 or rgb.dim() < 4 or rgb.shape[-1] != 3:
        raise ValueError(f"('obs','rgb') must be uint8 [B,V,H,W,3], got {rgb.dtype} {tuple(rgb.shape)}")
    lead = rgb.shape[:-1]
    if min(lead[-3:]) < 1:
        raise ValueError(f"('obs','rgb') needs at least one view of at least 1x1 pixels, got shape {tuple(rgb.shape)}")
    if depth.shape != lead or not torch.is_floating_point(depth):
        raise ValueError(
            f"('obs','depth') must be float metres [B,V,H,W] = {tuple(lead)} (the shape of ('obs','rgb') "
            f"without its channel dim), got {depth.dtype} {tuple(depth.shape)}"
        )
    if seg.shape != lead or seg.is_floating_point() or seg.is_complex():
        raise ValueError(
            f"('obs','segmentation') must be integer ids [B,V,H,W] = {tuple(lead)}, got {seg.dtype} {tuple(seg.shape)}"
        )
    for key, x, n in (("intrinsics", intrinsics, 3), ("cam2world", cam2world, 4)):
        if x.shape != (*lead[:-2], n, n) or not torch.is_floating_point(x):
            raise ValueError(
                f"('obs','{key}') must be float [B,V,{n},{n}] = {(*lead[:-2], n, n)}, got {x.dtype} {tuple(x.shape)}"
            )
        if not bool(torch.isfinite(x).all()):  # a few numbers per view: cheap
            raise ValueError(f"('obs','{key}') must be finite, got NaN/inf in {int((~torch.isfinite(x)).sum())} entries")
    if not bool(((intrinsics[..., 0, 0] > 0) & (intrinsics[..., 1, 1] > 0)).all()):
        raise ValueError(
            f"('obs','intrinsics') must have positive focal lengths fx, fy, got "
            f"fx in [{float(intrinsics[..., 0, 0].min()):.4g}, {float(intrinsics[..., 0, 0].max()):.4g}], "
            f"fy in [{float(intrinsics[..., 1, 1].min()):.4g}, {float(intrinsics[..., 1, 1].max()):.4g}]"
        )


def dense_segment_ids(seg: torch.Tensor, pixels: int) -> torch.Tensor:
    """Ids [B, P] as given when they are below P, else renumbered 0..S-1 in ascending order.

    The pixel sampler and the token budget bincount ids, so a huge id (hashes, 2^40) would
    allocate terabytes; ascending renumbering keeps every count and tie-break as before.
    Negative ids (no segment) stay negative.
    """
    if seg.numel() == 0 or int(seg.max()) < pixels:
        return seg
    uniq, inverse = torch.unique(seg, return_inverse=True)
    return torch.where(seg < 0, -1, inverse - int((uniq < 0).sum()))


def unproject(depth: torch.Tensor, intrinsics: torch.Tensor, cam2world: torch.Tensor, pixel_uv: torch.Tensor) -> torch.Tensor:
    """World points of pixels.

    Args:
        depth: [B, M] z-depth in metres; intrinsics: [B, M, 3, 3]; cam2world: [B, M, 4, 4] (OpenCV);
        pixel_uv: [B, M, 2] pixel centres (u right, v down).
    Returns: [B, M, 3] metres, world frame.
    """
    ones = torch.ones_like(pixel_uv[..., :1])
    rays = torch.linalg.solve(intrinsics, torch.cat([pixel_uv, ones], -1).unsqueeze(-1)).squeeze(-1)
    cam = rays * depth.unsqueeze(-1)
    return (cam2world[..., :3, :3] @ cam.unsqueeze(-1)).squeeze(-1) + cam2world[..., :3, 3]


def sample_pixels(valid: torch.Tensor, seg: torch.Tensor, m: int, generator=None) -> torch.Tensor:
    """Choose ``m`` pixels per batch element, balancing segments.

    Args: valid: [B, P] bool (P = V*H*W); seg: [B, P] int64 frame-local ids.
    Returns: [B, m] int64 flat pixel indices (invalid pixels only when fewer than m are valid).

    Each pixel is weighted by 1/sqrt(area of its segment), so a small cube keeps enough
    Gaussians next to the table that covers most of the image.
    """
    out = []
    for b in range(valid.shape[0]):
        ids = seg[b].clamp(min=0)
        area = torch.bincount(ids[valid[b]], minlength=int(ids.max()) + 1).float()
        weight = torch.where(valid[b], area[ids].clamp(min=1).rsqrt(), torch.full_like(area[ids], 1e-12))
        count = min(m, weight.numel())
        idx = torch.multinomial(weight, count, replacement=False, generator=generator)
        if count < m:
            idx = torch.cat([idx, idx[: m - count].repeat(math.ceil((m - count) / max(count, 1)))[: m - count]])
        out.append(idx)
    return torch.stack(out)


def kmeans_groups(features: torch.Tensor, valid: torch.Tensor, k: int, iters: int) -> torch.Tensor:
    """Segmentation-free grouping: k-means on ``features`` [B, M, D] -> group ids [B, M] (-1 invalid).

    Seeds are spread by farthest-point sampling, which needs no randomness and picks isolated
    small objects early.
    """
    groups = []
    for b in range(features.shape[0]):
        x = features[b][valid[b]]
        if x.shape[0] == 0:
            groups.append(torch.full(valid[b].shape, -1, dtype=torch.int64, device=features.device))
            continue
        kk = min(k, x.shape[0])
        centres = [x[0]]
        dist = (x - x[0]).square().sum(-1)
        for _ in range(kk - 1):
            centres.append(x[dist.argmax()])
            dist = torch.minimum(dist, (x - centres[-1]).square().sum(-1))
        c = torch.stack(centres)
        for _ in range(iters):
            assign = torch.cdist(x, c).argmin(-1)
            c = torch.zeros_like(c).index_add_(0, assign, x) / torch.bincount(assign, minlength=kk).clamp(min=1).unsqueeze(-1)
        g = torch.full(valid[b].shape, -1, dtype=torch.int64, device=features.device)
        g[valid[b]] = torch.cdist(x, c).argmin(-1)
        groups.append(g)
    return torch.stack(groups)


def budget_groups(group: torch.Tensor, valid: torch.Tensor, max_objects: int) -> torch.Tensor:
    """Renumber group ids [B, M] to object slots 0..max_objects-1 (largest groups kept; -1 dropped)."""
    out = torch.full_like(group, -1)
    for b in range(group.shape[0]):
        g = group[b]
        keep = valid[b] & (g >= 0)
        if not keep.any():
            continue
        counts = torch.bincount(g[keep])
        order = torch.argsort(counts, descending=True, stable=True)[:max_objects]
        order = order[counts[order] > 0]
        lut = torch.full((counts.numel(),), -1, dtype=torch.int64, device=g.device)
        lut[order] = torch.arange(order.numel(), device=g.device)
        out[b][keep] = lut[g[keep]]
    return out


def group_centroids(mean: torch.Tensor, group: torch.Tensor, n_o: int):
    """Mean position per object slot: centroid [B, N_o, 3], count [B, N_o], mask [B, N_o]."""
    onehot = F.one_hot(group.clamp(min=0), n_o).float() * (group >= 0).unsqueeze(-1).float()  # [B, M, N_o]
    count = onehot.sum(1)
    centroid = onehot.transpose(1, 2) @ mean / count.clamp(min=1).unsqueeze(-1)
    return centroid, count, count > 0


class PixelGaussianHead(nn.Module):
    """CNN over each view (rgb + depth) at half resolution, then a per-point MLP at sampled pixels."""

    def __init__(self, hidden: int, feature_dim: int):
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(4, hidden, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(),
        )
        self.out_dim = 1 + 3 + 4 + 1 + feature_dim  # depth residual, log-scale, quat, opacity, feature
        self.mlp = nn.Sequential(nn.Linear(hidden + 4, hidden), nn.ReLU(), nn.Linear(hidden, self.out_dim))
        with torch.no_grad():  # start as a plain unprojection: no residual, identity rotation
            self.mlp[-1].weight.mul_(0.01)
            self.mlp[-1].bias.zero_()

    def forward(self, image: torch.Tensor, uv_norm: torch.Tensor, raw: torch.Tensor) -> torch.Tensor:
        """image: [BV, 4, H, W]; uv_norm: [BV, P, 2] in [-1, 1]; raw: [BV, P, 4] -> [BV, P, out_dim]."""
        fmap = self.cnn(image)
        feat = F.grid_sample(fmap, uv_norm.unsqueeze(1), align_corners=False).squeeze(2).transpose(1, 2)
        return self.mlp(torch.cat([feat, raw], -1))


class GaussianEncoder(TensorDictModuleBase):
    """FF-3DGS substitute as a TensorDictModule (see the module docstring for keys and shapes)."""

    in_keys = OBS_KEYS
    out_keys = [("live", k) for k in LIVE_KEYS] + [("objects", k) for k in ("centroid", "count", "mask")]

    def __init__(self, cfg: EncoderConfig, feature_dim: int):
        super().__init__()
        if cfg.grouping not in ("segmentation", "cluster"):
            raise ValueError(f"EncoderConfig.grouping must be 'segmentation' or 'cluster', got {cfg.grouping!r}")
        self.cfg = cfg
        self.feature_dim = feature_dim
        self.head = PixelGaussianHead(cfg.hidden, feature_dim)
        self.generator = None  # set a torch.Generator for reproducible pixel sampling
        if cfg.frozen:
            self.freeze()

    def freeze(self) -> "GaussianEncoder":
        """Stage-two mode of the paper: weights fixed, outputs cacheable."""
        self.cfg.frozen = True
        for p in self.parameters():
            p.requires_grad_(False)
        return self.eval()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rgb, depth, seg, intr, c2w = (tensordict.get(k) for k in OBS_KEYS)
        check_views(rgb, depth, seg, intr, c2w)
        batch = rgb.shape[:-4]
        flat = lambda x, n: x.reshape(-1, *x.shape[len(batch):])  # noqa: E731
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.frozen):
            out = self.encode(flat(rgb, 4), flat(depth, 3), flat(seg, 3), flat(intr, 2), flat(c2w, 2))
        out = out.reshape(*batch) if batch else out.squeeze(0)
        tensordict.update(out)
        return tensordict

    def encode(self, rgb, depth, seg, intr, c2w) -> TensorDict:
        """rgb [B,V,H,W,3] uint8, depth [B,V,H,W], seg [B,V,H,W], intr [B,V,3,3], c2w [B,V,4,4]."""
        b, v, h, w, _ = rgb.shape
        m, n_o = self.cfg.live_gaussians, self.cfg.max_objects
        # no-hit pixels (0, inf, NaN, negative, beyond MAX_DEPTH) are never live Gaussians
        depth = torch.nan_to_num(depth.float(), nan=0.0, posinf=0.0, neginf=0.0)
        intr, c2w = intr.float(), c2w.float()
        valid_px = (depth > 0) & (depth < MAX_DEPTH)
        seg = dense_segment_ids(seg.reshape(b, -1).long(), v * h * w)
        pix = sample_pixels(valid_px.reshape(b, -1), seg, m, self.generator)  # [B, M]
        view = pix // (h * w)
        row = (pix % (h * w)) // w
        col = pix % w
        uv = torch.stack([col.float() + 0.5, row.float() + 0.5], -1)  # [B, M, 2]
        color = rgb.reshape(b, -1, 3).gather(1, pix.unsqueeze(-1).expand(-1, -1, 3)).float() / 255.0
        d = depth.reshape(b, -1).gather(1, pix)
        valid = valid_px.reshape(b, -1).gather(1, pix)

        # per-view CNN, sampled at this view's points (points of other views are masked out)
        image = torch.cat([rgb.float().permute(0, 1, 4, 2, 3) / 255.0, depth.clamp(max=MAX_DEPTH).unsqueeze(2)], 2)
        uv_norm = torch.stack([uv[..., 0] / w * 2 - 1, uv[..., 1] / h * 2 - 1], -1)
        raw = torch.cat([color, d.unsqueeze(-1)], -1)
        heads = torch.zeros(b, m, self.head.out_dim, device=rgb.device)
        outs = self.head(image.reshape(b * v, 4, h, w), uv_norm.repeat_interleave(v, 0), raw.repeat_interleave(v, 0))
        outs = outs.reshape(b, v, m, -1)
        heads = (outs * F.one_hot(view, v).permute(0, 2, 1).unsqueeze(-1).float()).sum(1)

        residual, log_scale, quat, opacity, feature = heads.split([1, 3, 4, 1, self.feature_dim], -1)
        k = intr.gather(1, view[..., None, None].expand(-1, -1, 3, 3))
        cam = c2w.gather(1, view[..., None, None].expand(-1, -1, 4, 4))
        z = d + self.cfg.max_depth_residual * torch.tanh(residual.squeeze(-1))
        mean = unproject(z, k, cam, uv)
        footprint = torch.log(z.clamp(min=1e-3) / k[..., 0, 0]).unsqueeze(-1)  # one pixel at depth z
        log_scale = footprint + log_scale.clamp(-3.0, 3.0)
        quat = quat + torch.tensor([1.0, 0, 0, 0], device=quat.device)
        # a zero quaternion has no rotation matrix (NaN covariance downstream): use the identity
        degenerate = quat.norm(dim=-1, keepdim=True) < 1e-6
        quat = F.normalize(torch.where(degenerate, torch.tensor([1.0, 0, 0, 0], device=quat.device), quat), dim=-1)
        opacity = torch.sigmoid(opacity - 2.0)
        mean = torch.where(valid.unsqueeze(-1), mean, torch.zeros_like(mean))  # never NaN, even for bad pixels

        if self.cfg.grouping == "segmentation":
            group = seg.gather(1, pix)
        else:
            features = torch.cat([mean[..., :2], HEIGHT_WEIGHT * mean[..., 2:], COLOR_WEIGHT * color], -1)
            group = kmeans_groups(features, valid, n_o, self.cfg.cluster_iters)
        group = budget_groups(group, valid, n_o)
        centroid, count, mask = group_centroids(mean, group, n_o)
        live = dict(mean=mean, log_scale=log_scale, quat=quat, opacity=opacity, color=color, feature=feature,
                    valid=valid, group=group, pixel=pix)
        return TensorDict(
            {"live": live, "objects": dict(centroid=centroid, count=count, mask=mask)}, batch_size=[b], device=rgb.device
        )

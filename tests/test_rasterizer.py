"""Tests of the torch tile rasterizer (gm_rl.render): pure tensors, CPU, fast."""
import math

import pytest
import torch

from gm_rl.render import covariance_from_scale_quat, project_gaussians, rasterize_gaussians
from gm_rl.render import rasterizer


def intrinsics(f, height, width, dtype=torch.float32):
    return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)


def look_at(eye, target, dtype=torch.float32):
    """OpenCV cam2world (x right, y down, z forward) looking from eye at target, world z up."""
    eye, target = torch.tensor(eye, dtype=dtype), torch.tensor(target, dtype=dtype)
    z = torch.nn.functional.normalize(target - eye, dim=0)
    up = torch.tensor([0, 0, 1.0], dtype=dtype)
    x = torch.nn.functional.normalize(torch.linalg.cross(z, up), dim=0)
    y = torch.linalg.cross(z, x)
    c2w = torch.eye(4, dtype=dtype)
    c2w[:3, :3] = torch.stack([x, y, z], 1)
    c2w[:3, 3] = eye
    return c2w


def random_scene(n, seed=0, dtype=torch.float32, channels=3):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=dtype)  # noqa: E731
    return {
        "mean": (r(n, 3) - 0.5) * 0.4,
        "log_scale": torch.log(0.01 + 0.03 * r(n, 3)),
        "quat": torch.randn(n, 4, generator=g, dtype=dtype),
        "opacity": 0.1 + 0.85 * r(n, 1),
        "color": r(n, channels),
    }


def render(scene, K, c2w, h, w, **kw):
    return rasterize_gaussians(scene["mean"], scene["log_scale"], scene["quat"], scene["opacity"],
                               scene["color"], K, c2w, h, w, backend="torch", **kw)


def brute_force(scene, K, c2w, h, w, background):
    """Untiled reference: every pixel against every Gaussian, nearest first, 3DGS rules."""
    cov = covariance_from_scale_quat(scene["log_scale"], scene["quat"])
    p = project_gaussians(scene["mean"], cov, K, c2w, height=h, width=w)
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    pix = torch.stack([xs, ys], -1).reshape(-1, 2).to(K.dtype) + 0.5
    trans = torch.ones(len(pix), dtype=K.dtype)
    done = torch.zeros(len(pix), dtype=torch.bool)
    acc_c = torch.zeros(len(pix), scene["color"].shape[1], dtype=K.dtype)
    acc_d, acc_a = torch.zeros(len(pix), dtype=K.dtype), torch.zeros(len(pix), dtype=K.dtype)
    for i in torch.argsort(p["depth"]).tolist():
        if not p["visible"][i]:
            continue
        d = pix - p["means2d"][i]
        maha = ((d @ torch.linalg.inv(p["cov2d"][i])) * d).sum(-1)
        a = (scene["opacity"][i, 0] * torch.exp(-0.5 * maha)).clamp(max=0.99)
        ok = (maha <= 9.0) & (a >= 1 / 255) & ~done
        t_next = trans * (1 - a)
        stop = ok & (t_next < 1e-4)
        done, ok = done | stop, ok & ~stop
        wgt = torch.where(ok, a * trans, torch.zeros_like(a))
        acc_c += wgt[:, None] * scene["color"][i]
        acc_d += wgt * p["depth"][i]
        acc_a += wgt
        trans = torch.where(ok, t_next, trans)
    color = acc_c + (1 - acc_a)[:, None] * background
    depth = acc_d / acc_a.clamp_min(1e-10)
    return {"color": color.reshape(h, w, -1), "alpha": acc_a.reshape(h, w),
            "depth": depth.reshape(h, w), "stopped": done.reshape(h, w)}


def test_covariance_symmetric_psd_and_known_rotation():
    log_scale = torch.log(torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64))
    half = math.pi / 4  # 90 degrees about z, given with a non-unit norm
    quat = 3.0 * torch.tensor([math.cos(half), 0, 0, math.sin(half)], dtype=torch.float64)
    sigma = covariance_from_scale_quat(log_scale, quat)
    rot = torch.tensor([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    s = torch.diag(log_scale.exp())
    torch.testing.assert_close(sigma, rot @ s @ s.T @ rot.T)
    batch = covariance_from_scale_quat(torch.randn(5, 7, 3), torch.randn(5, 7, 4))
    assert batch.shape == (5, 7, 3, 3)
    torch.testing.assert_close(batch, batch.transpose(-1, -2))
    assert (torch.linalg.eigvalsh(batch.double()) > -1e-7).all()


def test_projection_optical_axis_and_behind_camera():
    K = torch.tensor([[120.0, 0, 30.0], [0, 110.0, 20.0], [0, 0, 1]])
    c2w = look_at([0.3, -1.0, 0.4], [0.0, 0.0, 0.1])
    forward = c2w[:3, 2]
    mean = torch.stack([c2w[:3, 3] + 0.8 * forward, c2w[:3, 3] - 0.5 * forward])
    cov = covariance_from_scale_quat(torch.full((2, 3), math.log(0.01)), torch.randn(2, 4))
    p = project_gaussians(mean, cov, K, c2w, height=40, width=60)
    torch.testing.assert_close(p["means2d"][0], torch.tensor([30.0, 20.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(p["depth"], torch.tensor([0.8, -0.5]), atol=1e-5, rtol=0)
    assert p["visible"].tolist() == [True, False]
    assert p["cov2d"].shape == (2, 2, 2) and p["radius"].shape == (2,)
    torch.testing.assert_close(p["cov2d"][0], p["cov2d"][0].T)
    # Far off to the side: its footprint misses the image.
    off = project_gaussians((c2w[:3, 3] + forward + 5 * c2w[:3, 0])[None], cov[:1], K, c2w,
                            height=40, width=60)
    assert not off["visible"][0]


@pytest.mark.parametrize("x_offset", [0.0, 0.013])
def test_single_isotropic_gaussian_matches_analytic_footprint(x_offset):
    f, h, w, z, sigma, opacity = 100.0, 32, 32, 2.0, 0.05, 0.8
    K, c2w = intrinsics(f, h, w), torch.eye(4)
    scene = {"mean": torch.tensor([[x_offset, 0.0, z]]),
             "log_scale": torch.full((1, 3), math.log(sigma)),
             "quat": torch.tensor([[1.0, 0, 0, 0]]), "opacity": torch.tensor([[opacity]]),
             "color": torch.ones(1, 3)}
    out = render(scene, K, c2w, h, w)
    alpha = out["alpha"]
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    u0, v0 = w / 2 + f * x_offset / z, h / 2
    r2 = (xs + 0.5 - u0) ** 2 + (ys + 0.5 - v0) ** 2
    s2 = (f * sigma / z) ** 2 + 0.3
    analytic = opacity * torch.exp(-0.5 * r2 / s2)
    # Inside the support (3 sigma, alpha >= 1/255) the match is exact up to the small
    # anisotropy an off-axis point gets from the projection Jacobian; outside, only the cut tail.
    support = (r2 < 8.5 * s2) & (analytic > 1.05 / 255)
    assert (alpha - analytic).abs()[support].max() < 2e-3
    assert (alpha - analytic).abs().max() <= opacity * math.exp(-4.5) + 1e-4
    total = alpha.sum()
    centroid = torch.stack([(alpha * (xs + 0.5)).sum(), (alpha * (ys + 0.5)).sum()]) / total
    cov = covariance_from_scale_quat(scene["log_scale"], scene["quat"])
    p = project_gaussians(scene["mean"], cov, K, c2w, height=h, width=w)
    torch.testing.assert_close(centroid, p["means2d"][0], atol=0.02, rtol=0)
    torch.testing.assert_close(p["means2d"][0], torch.tensor([u0, v0]), atol=1e-4, rtol=0)
    assert torch.allclose(out["depth"][alpha > 0], torch.tensor(z), atol=1e-5)
    torch.testing.assert_close(out["color"][..., 0], alpha)  # white splat on black


def test_nearer_gaussian_dominates_regardless_of_order():
    h = w = 24
    K, c2w = intrinsics(60.0, h, w), torch.eye(4)

    def two(z_red, z_green, flip):
        scene = {"mean": torch.tensor([[0.0, 0, z_red], [0.01, 0, z_green]]),
                 "log_scale": torch.full((2, 3), math.log(0.1)),
                 "quat": torch.tensor([[1.0, 0, 0, 0]] * 2), "opacity": torch.full((2, 1), 0.99),
                 "color": torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])}
        if flip:
            scene = {k: v.flip(0) for k, v in scene.items()}
        return render(scene, K, c2w, h, w)["color"][h // 2, w // 2]

    for flip in (False, True):
        red = two(1.0, 2.0, flip)
        assert red[0] > 0.95 and red[1] < 0.05
        green = two(2.0, 1.0, flip)
        assert green[1] > 0.95 and green[0] < 0.05
    torch.testing.assert_close(two(1.0, 2.0, False), two(1.0, 2.0, True))


@pytest.mark.parametrize("dense", [False, True])
def test_tiled_matches_brute_force_reference(dense, monkeypatch):
    h, w = 36, 40  # not multiples of the tile size
    scene = random_scene(120 if dense else 50, seed=1)
    if dense:  # opaque enough that pixels reach the T < 1e-4 stop, over several chunks
        scene["opacity"] = 0.6 + 0.39 * scene["opacity"]
        scene["log_scale"] += 0.7
        monkeypatch.setattr(rasterizer, "CHUNK", 8)
    K, c2w = intrinsics(45.0, h, w), look_at([0.5, -0.7, 0.45], [0.0, 0.0, 0.0])
    background = torch.tensor([0.2, 0.3, 0.4])
    ref = brute_force(scene, K, c2w, h, w, background)
    assert (ref["alpha"] == 0).any()  # busy but not fully covered
    assert ref["alpha"].max() > 0.9 and ref["stopped"].any() == dense
    for tile_size in (16, 7):
        out = render(scene, K, c2w, h, w, background=background, tile_size=tile_size)
        for key in ("color", "alpha", "depth"):
            torch.testing.assert_close(out[key], ref[key], atol=1e-5, rtol=1e-5)


def test_gradients_flow_and_gradcheck():
    h, w = 20, 24
    scene = {k: v.requires_grad_() for k, v in random_scene(30, seed=2).items()}
    K, c2w = intrinsics(35.0, h, w), look_at([0.4, -0.6, 0.3], [0.0, 0.0, 0.0])
    out = render(scene, K, c2w, h, w)
    target = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(0))
    loss = ((out["color"] - target) ** 2).mean() + out["depth"].mean() + out["alpha"].mean()
    loss.backward()
    for key, value in scene.items():
        assert torch.isfinite(value.grad).all(), key
        assert value.grad.abs().sum() > 0, key

    tiny = {k: v.detach().double().requires_grad_() for k, v in random_scene(3, seed=3).items()}
    tiny["mean"].data *= 0.3  # keep the three splats overlapping in the small image
    K64, c2w64 = intrinsics(25.0, 10, 12, torch.float64), c2w.double()

    def fn(mean, log_scale, quat, opacity, color):
        o = rasterize_gaussians(mean, log_scale, quat, opacity, color, K64, c2w64, 10, 12,
                                tile_size=4, backend="torch")
        return o["color"], o["alpha"], o["depth"]

    inputs = tuple(tiny[k] for k in ("mean", "log_scale", "quat", "opacity", "color"))
    assert fn(*inputs)[1].max() > 0.3
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_valid_mask_and_empty_input():
    h, w = 18, 22
    K, c2w = intrinsics(30.0, h, w), look_at([0.5, -0.5, 0.4], [0.0, 0.0, 0.0])
    background = torch.tensor([0.1, 0.5, 0.9])
    live, extra = random_scene(12, seed=4), random_scene(6, seed=5)
    both = {k: torch.cat([live[k], extra[k]]) for k in live}
    valid = torch.tensor([True] * 12 + [False] * 6)
    perm = torch.randperm(18, generator=torch.Generator().manual_seed(0))  # interleave slots
    masked = render({k: v[perm] for k, v in both.items()}, K, c2w, h, w, valid=valid[perm],
                    background=background)
    ref = render(live, K, c2w, h, w, background=background)
    for key in ("color", "alpha", "depth"):
        torch.testing.assert_close(masked[key], ref[key])
    assert not torch.allclose(render(both, K, c2w, h, w)["alpha"], ref["alpha"])

    empty = render({k: v[:0] for k, v in live.items()}, K, c2w, h, w, background=background)
    none_valid = render(live, K, c2w, h, w, valid=torch.zeros(12, dtype=torch.bool),
                        background=background)
    for out in (empty, none_valid):
        assert out["color"].shape == (h, w, 3)
        torch.testing.assert_close(out["color"], background.expand(h, w, 3))
        assert (out["alpha"] == 0).all() and (out["depth"] == 0).all()


def test_batched_equals_loop():
    h, w, b, n = 16, 20, 2, 15
    scenes = [random_scene(n, seed=10 + i, channels=4) for i in range(b)]
    batch = {k: torch.stack([s[k] for s in scenes]) for k in scenes[0]}
    K = torch.stack([intrinsics(28.0, h, w), intrinsics(33.0, h, w)])
    c2w = torch.stack([look_at([0.5, -0.5, 0.4], [0, 0, 0]), look_at([-0.4, -0.6, 0.3], [0, 0, 0])])
    valid = torch.rand(b, n, generator=torch.Generator().manual_seed(1)) > 0.3
    background = torch.rand(b, 4)
    out = render(batch, K, c2w, h, w, valid=valid, background=background)
    assert out["color"].shape == (b, h, w, 4) and out["alpha"].shape == (b, h, w)
    for i in range(b):
        one = render(scenes[i], K[i], c2w[i], h, w, valid=valid[i], background=background[i])
        for key in ("color", "alpha", "depth"):
            torch.testing.assert_close(out[key][i], one[key])
    shared = render(batch, K[0], c2w[0], h, w)  # one camera for the whole batch
    torch.testing.assert_close(shared["alpha"][1], render(scenes[1], K[0], c2w[0], h, w)["alpha"])


def test_unknown_backend_rejected():
    scene = random_scene(2)
    with pytest.raises(ValueError):
        rasterize_gaussians(*scene.values(), intrinsics(20.0, 8, 8), torch.eye(4), 8, 8,
                            backend="opengl")

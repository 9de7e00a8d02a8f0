"""Positional encodings PE_3D, PE_T, PE_T^rel (gm_rl.encodings)."""
import math

import pytest
import torch

from gm_rl.encodings import (
    Fourier3D,
    TimeEncoding,
    normalize_to_workspace,
    pe_3d,
    pe_3d_dim,
    pe_time,
    pe_time_relative,
    time_frequencies,
)

LOW = [-0.5, -0.5, 0.0]
HIGH = [0.5, 0.5, 1.0]


def test_pe_3d_shape_and_range():
    xyz = torch.rand(2, 16, 3) - torch.tensor([0.5, 0.5, 0.0])
    out = pe_3d(xyz, LOW, HIGH, num_bands=6)
    assert out.shape == (2, 16, pe_3d_dim(6)) == (2, 16, 39)
    assert out.dtype == torch.float32
    x = normalize_to_workspace(xyz, LOW, HIGH)
    assert (x >= -1).all() and (x <= 1).all()
    assert torch.allclose(out[..., :3], x)
    assert (out[..., 3:].abs() <= 1 + 1e-6).all()
    out2 = pe_3d(xyz, LOW, HIGH, num_bands=6, include_input=False)
    assert out2.shape == (2, 16, 36)
    assert torch.allclose(out2, out[..., 3:])
    # layout: band k, then sin block (3 coords), cos block (3 coords)
    k = 2
    assert torch.allclose(out2[..., 6 * k : 6 * k + 3], torch.sin(2**k * math.pi * x), atol=1e-5)
    assert torch.allclose(out2[..., 6 * k + 3 : 6 * k + 6], torch.cos(2**k * math.pi * x), atol=1e-5)
    # box corners map to -1 / +1
    corners = pe_3d(torch.tensor([LOW, HIGH]), LOW, HIGH, 1)
    assert torch.allclose(corners[:, :3], torch.tensor([[-1.0] * 3, [1.0] * 3]))


def test_pe_3d_distinguishes_nearby_points():
    p = torch.tensor([0.1, -0.2, 0.4])
    q = p + torch.tensor([0.005, 0.0, 0.0])  # 5 mm apart in a 1 m box
    d = (pe_3d(p, LOW, HIGH, 10) - pe_3d(q, LOW, HIGH, 10)).norm()
    assert d > 0.5
    # more bands separate better
    d_low = (pe_3d(p, LOW, HIGH, 2) - pe_3d(q, LOW, HIGH, 2)).norm()
    assert d > 5 * d_low
    with pytest.raises(ValueError):
        pe_3d(p, HIGH, LOW, 4)


def test_pe_time_matches_paper_equation():
    dim, t_max = 8, 100.0
    t = torch.arange(0, 100)
    out = pe_time(t, dim, t_max)
    assert out.shape == (100, dim) and out.dtype == torch.float32
    assert (out.abs() <= 1).all()
    for n in range(1, dim // 2 + 1):
        w = 2 ** (n - 1) * math.pi / t_max
        assert torch.allclose(out[:, 2 * (n - 1)], torch.sin(w * t.double()).float(), atol=1e-6)
        assert torch.allclose(out[:, 2 * (n - 1) + 1], torch.cos(w * t.double()).float(), atol=1e-6)
    # each step within the episode gets a distinct code
    dist = torch.cdist(out, out) + torch.eye(100) * 10
    assert dist.min() > 1e-2
    # pe_time(0) = [0, 1, 0, 1, ...]
    assert torch.equal(pe_time(torch.tensor(0), dim, t_max), torch.tensor([0.0, 1.0] * (dim // 2)))
    with pytest.raises(ValueError):
        pe_time(t, 7, t_max)


def test_pe_time_relative():
    dim, t_max = 16, 200
    t_m = torch.randint(0, 200, (2, 12))
    t = torch.tensor([150, 199])
    rel = pe_time_relative(t_m, t[:, None], dim, t_max)
    assert rel.shape == (2, 12, dim)
    assert torch.allclose(rel, pe_time(t[:, None] - t_m, dim, t_max))
    same = pe_time_relative(t_m, t_m, dim, t_max)
    assert torch.allclose(same, pe_time(torch.zeros(2, 12), dim, t_max).expand(2, 12, dim))
    # shift invariance
    assert torch.allclose(pe_time_relative(t_m + 5, t[:, None] + 5, dim, t_max), rel, atol=1e-6)


def test_geometric_schedule_and_modules():
    w = time_frequencies(8, 100, "geometric")
    assert math.isclose(float(w[0]), math.pi / 100) and math.isclose(float(w[-1]), math.pi)
    assert torch.allclose(time_frequencies(8, 100)[0], w[0])
    te = TimeEncoding(8, 100, "geometric")
    assert te(torch.arange(5)).shape == (5, 8)
    assert torch.allclose(te.relative(torch.tensor([3]), torch.tensor([3])), te(torch.tensor([0])))
    f = Fourier3D(LOW, HIGH, 4)
    xyz = torch.rand(3, 3)
    assert f(xyz).shape == (3, f.out_dim) and f.out_dim == 27
    assert torch.allclose(f(xyz), pe_3d(xyz, LOW, HIGH, 4))
    assert "workspace_low" in dict(f.named_buffers())

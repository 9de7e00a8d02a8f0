"""The pure observation functions, on synthetic tensors."""
import torch

from gm_rl.envs.observations import (
    build_id_lut,
    cam2world_from_extrinsic,
    depth_to_metres,
    frame_local_segmentation,
    privileged_segmentation,
)


def test_depth_mm_to_metres():
    d = torch.tensor([[[[0], [1500]]]], dtype=torch.int16)
    out = depth_to_metres(d)
    assert out.dtype == torch.float32 and out.shape == (1, 1, 2)
    assert out.tolist() == [[[0.0, 1.5]]]


def test_cam2world_inverts_extrinsic():
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g))
    q = q * torch.sign(torch.linalg.det(q))
    ext = torch.cat([q, torch.randn(3, 1, generator=g)], 1)
    c2w = cam2world_from_extrinsic(ext)
    w2c = torch.cat([ext, torch.tensor([[0.0, 0, 0, 1]])], 0)
    torch.testing.assert_close(c2w @ w2c, torch.eye(4), atol=1e-5, rtol=0)


def test_lut_merges_robot_and_background():
    lut = build_id_lut(6, robot_ids=[1, 2, 3], background_ids=[4], object_ids=[6, 5])
    raw = torch.tensor([[0, 1, 2, 3, 4, 5, 6]], dtype=torch.int16)
    assert privileged_segmentation(raw, lut).tolist() == [[0, -1, -1, -1, 0, 2, 1]]


def test_frame_local_ids_are_contiguous_shared_across_views_and_reshuffled():
    # env 0: 2 views of objects 1, 2 and the robot (-1); env 1: only background.
    priv = torch.tensor([[[[0, 1, 2, -1]], [[2, 2, 1, 0]]], [[[0, 0, 0, 0]], [[0, 0, 0, 0]]]])
    g = torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(20):
        local = frame_local_segmentation(priv, g)
        assert local[1].eq(0).all()
        assert (local[0] == 0).equal(priv[0] == 0)
        ids = local[0][priv[0] != 0]
        assert sorted(ids.unique().tolist()) == [1, 2, 3]
        # one privileged id <-> one local id, in every view
        mapping = {(p, l) for p, l in zip(priv[0].flatten().tolist(), local[0].flatten().tolist()) if p}
        assert len(mapping) == 3
        seen.add(tuple(sorted(mapping)))
    assert len(seen) > 1  # labels carry no identity from frame to frame

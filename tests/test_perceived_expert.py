"""The perception-ceiling expert: dense and sampled centroids of the named object, on synthetic views and the real simulator."""
import pytest
import torch

from gm_rl.envs.experts.perceived import PerceivedExpert, dense_centroid
from gm_rl.modules.target_head import target_body


def _camera_above(b=1, h=8, w=8, height=1.0, f=8.0):
    """A pinhole camera at z=height looking straight down (OpenCV axes: x right, y down, z forward)."""
    intr = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]).expand(b, 1, 3, 3)
    c2w = torch.eye(4).clone()
    c2w[:3, :3] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    c2w[2, 3] = height
    return intr, c2w.expand(b, 1, 4, 4)


def test_dense_centroid_is_the_mean_world_point_of_the_bodys_pixels():
    intr, c2w = _camera_above()
    depth = torch.ones(1, 1, 8, 8)  # the floor at z = 0
    seg = torch.zeros(1, 1, 8, 8, dtype=torch.int64)
    seg[0, 0, 2:4, 4:6] = 2  # body 2: four pixels right of and above the image centre
    depth[0, 0, 2:4, 4:6] = 0.9  # its top 10 cm above the floor
    centroid, seen = dense_centroid(depth, intr, c2w, seg, torch.tensor([2]))
    assert seen.tolist() == [True]
    # pixel centres u = 4.5, 5.5 and v = 2.5, 3.5 at depth 0.9: x = (u - 4) / 8 * 0.9, y = -(v - 4) / 8 * 0.9
    torch.testing.assert_close(centroid[0], torch.tensor([0.9 / 8, 1.0 * 0.9 / 8, 0.1]))
    _, seen = dense_centroid(depth, intr, c2w, seg, torch.tensor([3]))
    assert seen.tolist() == [False]
    depth[0, 0, 2:4, 4:6] = float("nan")  # no valid depth on the body: not seen, never NaN
    centroid, seen = dense_centroid(depth, intr, c2w, seg, torch.tensor([2]))
    assert seen.tolist() == [False] and torch.isfinite(centroid).all()


def test_target_body_is_the_object_at_the_target_pose():
    objects = torch.tensor([[[0.0, 0, 0, 1, 0, 0, 0], [0.3, 0.1, 0, 1, 0, 0, 0]]])
    assert target_body(objects, objects[:, 1]).tolist() == [2]


def test_bad_mode_names_the_choices():
    from gm_rl.envs.experts.hidden_bin import HiddenBinExpert

    with pytest.raises(ValueError, match="'true', 'sampled', 'dense'"):
        PerceivedExpert(HiddenBinExpert(), None, mode="oracle")


@pytest.mark.sim
def test_on_the_real_simulator_the_expert_on_the_dense_centroid_still_succeeds(cached_env):
    """The HiddenBin expert with the named cube's position replaced by its pixels' centroid (the
    visible surface, about 1 cm off the centre) finishes 2 sub-tasks; the estimate it acted on stays
    within 3 cm of the cube while it is free and the sampled centroid agrees with the dense one."""
    from gm_rl.config import get_config
    from gm_rl.envs import make_expert
    from gm_rl.modules.gaussian_encoder import GaussianEncoder

    cfg = get_config("tiny").replace(**{"encoder.live_gaussians": 512, "encoder.max_objects": 16})
    encoder = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim).freeze()
    encoder.generator = torch.Generator().manual_seed(0)
    env = cached_env("GM-HiddenBin-v1", "three_view", 64)
    env.set_seed(10000)
    td = env.reset(options={"num_subtasks": 2})
    expert = PerceivedExpert(make_expert(env), encoder, mode="dense")
    roll = env.rollout(100, expert, tensordict=td, auto_reset=False, break_when_any_done=True)
    assert bool(roll["next", "success"][..., -1, :].all())
    for name in ("dense", "sampled"):
        e = torch.tensor(expert.errors[name])
        free = e[:, 4] == 0
        assert free.sum() > 5 and (e[free, :3].norm(dim=-1) < 0.03).float().mean() > 0.9, name

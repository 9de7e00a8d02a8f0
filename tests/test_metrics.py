"""Memory position error and labels on a synthetic scene."""
import torch

from gm_rl.memory import empty_memory
from gm_rl.metrics import body_frame, memory_position_error
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.gaussian_labeler import GaussianLabeler
from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
from scenes import scene
from test_memory_modules import run, small_config


def test_body_frame_roundtrip():
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(1, 2, 4, generator=g), dim=-1)
    pose = torch.cat([torch.randn(1, 2, 3, generator=g), q], -1)
    pts = torch.randn(1, 5, 3, generator=g)
    body = torch.tensor([[0, 1, 2, -1, 1]])
    local = body_frame(pts, body, pose, inverse=True)
    torch.testing.assert_close(body_frame(local, body, pose, inverse=False), pts, atol=1e-5, rtol=0)
    torch.testing.assert_close(local[0, [0, 3]], pts[0, [0, 3]])  # background / robot stay in world


def test_position_error_is_zero_after_insert_and_follows_the_object():
    torch.manual_seed(0)
    cfg = small_config()
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    modules = [enc, GaussianLabeler(), ReadQueries(cfg), GaussianMemory(cfg)]
    obs = scene(boxes=((0.0, 0.0, 0.1, 0.1),))
    obs.set(("privileged", "segmentation"), obs["obs", "segmentation"].clone())
    pose = torch.tensor([[[0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]]])
    obs.set(("privileged", "object_pose"), pose)
    memory = run(modules, obs, empty_memory(cfg.memory.spec(), 1), 0, cfg)["next", "memory"]
    error, count = memory_position_error(memory, pose)
    assert count[0, 0] > 0 and error[0, 0] < 1e-4
    moved = pose.clone()
    moved[..., 0] += 0.05  # the box moved 5 cm but the memory has not seen it
    error, _ = memory_position_error(memory, moved)
    assert abs(float(error[0, 0].detach()) - 5.0) < 1e-3

"""Memory renders and the eta heatmap."""
import torch
from tensordict import TensorDict

from gm_rl.render import render_memory
from scenes import down_camera


def two_gaussian_memory():
    return TensorDict(
        mean=torch.tensor([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0]]),
        log_scale=torch.full((2, 3), -2.5),
        quat=torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]),
        opacity=torch.full((2, 1), 0.95),
        color=torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]),
        valid=torch.tensor([True, True]),
        batch_size=[],
    )


def test_colour_and_eta_renders():
    k, c2w = down_camera(32, 32)
    mem = two_gaussian_memory()
    img = render_memory(mem, k, c2w, 32, 32)
    left, right = img[16, 11], img[16, 20]  # x = -0.3 m and +0.3 m at 1 m: columns 16 -+ 4.8
    assert left[1] > 0.8 and left[0] < 0.3 and right[1] > 0.8
    heat = render_memory(mem, k, c2w, 32, 32, eta=torch.tensor([0.0, 1.0]))
    assert heat[16, 11, 2] > heat[16, 11, 0]  # eta 0: blue (preserve)
    assert heat[16, 20, 0] > heat[16, 20, 2]  # eta 1: red (update)
    assert (heat[0, 0] == 1.0).all()  # white background


def test_invalid_slots_are_not_drawn():
    k, c2w = down_camera(32, 32)
    mem = two_gaussian_memory()
    mem["valid"][1] = False
    img = render_memory(mem, k, c2w, 32, 32)
    assert (img[16, 20] > 0.95).all()

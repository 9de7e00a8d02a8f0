"""``recipes/rollout_trace.py``'s pure parts: which body each pointer chose."""
import torch

from recipes.rollout_trace import body_label, pointed_bodies, token_bodies


def test_pointed_bodies_is_the_commonest_body_of_the_chosen_token_and_none_for_an_empty_one():
    attention = torch.tensor([[[0.1, 0.8, 0.1, 0.0], [0.0, 0.0, 0.2, 0.8]]])  # object: token 1; goal: token 3 (empty)
    group = torch.tensor([[0, 1, 1, 1, 2, -1]])
    body = torch.tensor([[0, 3, -1, 3, 2, 5]])  # token 1: two Gaussians of body 3 (object 2), one of the robot
    bodies = token_bodies(group, body, 4)
    assert bodies.tolist() == [[0, 3, 2, -2]]  # the Gaussian in no token (-1) counts for none
    assert pointed_bodies(attention, bodies).tolist() == [[3, -2]]
    names = ["bin_left", "bin_right", "cube"]
    assert [body_label(i, names) for i in (3, -2, -1, 0)] == ["cube", "none", "robot", "background"]

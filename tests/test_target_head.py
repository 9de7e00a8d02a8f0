"""The grounding auxiliary's pure parts: labels, the pointer's slot label and its loss."""
import torch

from gm_rl.modules.target_head import TargetPointer, pointer_loss, target_offsets, target_slot


def test_target_slot_is_the_token_holding_most_of_the_named_object():
    # two objects; object 1 (body 2) is the target; its Gaussians sit mostly in slot 3
    object_pose = torch.tensor([[[0.0, 0, 0, 1, 0, 0, 0], [0.3, 0, 0, 1, 0, 0, 0]]]).expand(2, 2, 7)
    target_pose = object_pose[:, 1]
    body = torch.tensor([[0, 1, 2, 2, 2, 2], [0, 1, 1, 1, 0, 0]])  # step 1: the target is not seen
    group = torch.tensor([[0, 1, 3, 3, 2, -1], [0, 1, 1, 1, 0, 0]])
    assert target_slot(group, body, object_pose, target_pose, 4).tolist() == [3, -1]


def test_target_offsets_are_in_controller_steps_and_clipped():
    out = target_offsets(torch.tensor([0.1, 0.0, 0.0, 1, 0, 0, 0]), torch.tensor([2.0, 0.0, 0.0]), torch.zeros(3))
    torch.testing.assert_close(out, torch.tensor([1.0, 0, 0, 5.0, 0, 0]))


def test_pointer_offsets_follow_the_chosen_token_and_the_loss_rewards_the_right_choice():
    torch.manual_seed(0)
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"))
    from tensordict import TensorDict

    td = TensorDict({
        ("uma", "q_obs"): torch.randn(1, 3, 16),
        ("objects", "centroid"): torch.tensor([[[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [9.0, 9.0, 9.0]]]),
        ("objects", "mask"): torch.tensor([[True, True, False]]),
        ("objects", "count"): torch.tensor([[4, 9, 0]]),
        ("live", "color"): torch.rand(1, 5, 3),
        ("live", "group"): torch.tensor([[0, 0, 1, 1, -1]]),
        ("obs", "proprio"): torch.zeros(1, 25),
        ("task", "text_embedding"): torch.randn(1, 8),
        ("task", "subtask"): torch.zeros(1, 1, dtype=torch.int64),
    }, [1])
    pointer(td)
    att = td["policy", "target_attention"]
    assert att[0, :, 2].abs().max() < 1e-6  # a masked token is never chosen
    expected = att[0, 0, 0] * torch.tensor([1.0, 0, 0]) + att[0, 0, 1] * torch.tensor([0, 2.0, 0])
    torch.testing.assert_close(td["policy", "target_offset"][0, :3], expected)  # correction starts at zero
    assert td["policy", "z_target"].shape == (1, 1, 16)
    label, mask = torch.tensor([[1.0, 0, 0, 0, 0, 0]]), torch.ones(1, dtype=torch.bool)
    right = torch.tensor([[[1.0, 0, 0], [0.5, 0.5, 0]]])
    wrong = torch.tensor([[[0.0, 1.0, 0], [0.5, 0.5, 0]]])
    pred = td["policy", "target_offset"].detach()
    assert pointer_loss(pred, label, right, torch.tensor([0]), mask) < pointer_loss(pred, label, wrong, torch.tensor([0]), mask)
    # no slot label this step: only the regression counts
    torch.testing.assert_close(pointer_loss(pred, label, wrong, torch.tensor([-1]), mask),
                               pointer_loss(pred, label, right, torch.tensor([-1]), mask))


def test_make_policy_picks_the_grounding_head():
    from gm_rl.config import get_config
    from gm_rl.modules.target_head import TargetHead
    from gm_rl.policy import make_policy

    def heads(**overrides):
        policy = make_policy(get_config("tiny").replace(**overrides))
        return [type(m).__name__ for m in policy.module if isinstance(m, (TargetHead, TargetPointer))]

    assert heads() == ["TargetPointer"]  # the default
    assert heads(**{"policy.target_head": "mlp"}) == ["TargetHead"]
    assert heads(**{"policy.memory_type": "token2d"}) == ["TargetHead"]  # no object tokens to point at
    assert heads(**{"policy.lambda_target": 0.0}) == []

"""The goal pointer over the memory's ghost bank (TargetPointer(ghosts=True), gm_rl.ghost_replay)."""
import sys

import pytest
import torch
from tensordict import TensorDict

from gm_rl.memory import MemorySpec, empty_memory
from gm_rl.modules.target_head import UNIT, TargetPointer, pointer_loss

sys.path.insert(0, "recipes")

KW = dict(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"))
RED = (0.8, 0.1, 0.1)


def _scene(b: int = 1):
    """3 object tokens (one masked) and a memory with 2 ghost entries: entry 0 a red place the memory
    lost (at (0.2, 0.1, 0.05)), entry 1 masked off (no object retired there)."""
    memory = empty_memory(MemorySpec(capacity=4, feature_dim=2, label=False, ghosts=2), b)
    bank = memory.get("ghost")
    bank.set("mean", torch.tensor([[0.2, 0.1, 0.05], [0.0, -0.3, 0.0]]).expand(b, 2, 3).clone())
    bank.set("color", torch.tensor([RED, RED]).expand(b, 2, 3).clone())
    bank.set("count", torch.tensor([30, 30]).expand(b, 2).clone())
    bank.set("t_retired", torch.tensor([5, 5]).expand(b, 2).clone())
    bank.set("valid", torch.tensor([True, False]).expand(b, 2).clone())
    td = TensorDict({
        ("uma", "q_obs"): torch.randn(b, 3, 16),
        ("objects", "centroid"): torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [9.0, 9.0, 9.0]]).expand(b, 3, 3).clone(),
        ("objects", "mask"): torch.tensor([True, True, False]).expand(b, 3).clone(),
        ("objects", "count"): torch.tensor([4, 9, 0]).expand(b, 3).clone(),
        ("live", "color"): torch.rand(b, 5, 3), ("live", "group"): torch.tensor([0, 0, 1, 1, -1]).expand(b, 5).clone(),
        ("obs", "proprio"): torch.zeros(b, 25), ("task", "text_embedding"): torch.randn(b, 8),
        ("task", "subtask"): torch.zeros(b, 1, dtype=torch.int64),
    }, [b])
    td.set("memory", memory)
    return td


def test_ghosts_join_the_goal_candidates_only_and_their_means_set_the_offset():
    torch.manual_seed(0)
    pointer = TargetPointer(**KW, ghosts=True)
    assert ("memory", "ghost", "t_retired") in pointer.in_keys and ("memory", "t_created") in pointer.in_keys
    td = pointer(_scene())
    att = td["policy", "target_attention"]
    assert att.shape == (1, 2, 5)  # C = N_o + G
    assert att[0, 0, 3:].abs().max() < 1e-6  # the object is a body, never a ghost
    assert att[0, :, 2].abs().max() < 1e-6 and att[0, 1, 4].abs().max() < 1e-6  # masked token, masked ghost
    assert att[0, 1, 3] > 1e-3
    candidates = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [9.0, 9.0, 9.0], [0.2, 0.1, 0.05], [0.0, -0.3, 0.0]])
    rel = (candidates / UNIT).clamp(-5, 5)
    torch.testing.assert_close(td["policy", "target_offset"][0, 3:], att[0, 1] @ rel)  # the correction starts at zero


def test_a_ghost_labelled_goal_is_learned_and_a_live_gaussian_older_than_its_retirement_hides_it():
    torch.manual_seed(0)
    pointer = TargetPointer(**KW, ghosts=True, hard=True)
    td = _scene(4)
    opt = torch.optim.Adam(pointer.parameters(), lr=1e-2)
    label, mask, goal = torch.zeros(4, 6), torch.ones(4, dtype=torch.bool), torch.full((4,), 3)
    for _ in range(60):
        out = pointer(td.clone())
        loss = pointer_loss(out["policy", "target_offset"], label, out["policy", "target_attention"],
                            torch.zeros(4, dtype=torch.long), mask, goal=goal)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pointer.eval()
    assert pointer(td.clone())["policy", "target_attention"].argmax(-1)[:, 1].tolist() == [3] * 4
    # a red Gaussian the memory has kept since before the retirement, at the ghost: the place is not empty
    covered = td.clone()
    memory = covered.get("memory")
    for key, value in (("mean", [0.2, 0.1, 0.05]), ("color", list(RED))):
        memory.get(key)[:, 0] = torch.tensor(value)
    memory.get("valid")[:, 0] = True
    memory.get("t_created")[:, 0] = 2
    assert (pointer(covered.clone())["policy", "target_attention"][:, 1, 3] == 0).all()
    memory.get("t_created")[:, 0] = 7  # created after it: the cube coming back, the ghost stays
    assert pointer(covered.clone())["policy", "target_attention"].argmax(-1)[:, 1].tolist() == [3] * 4


def test_ghost_goal_slot_labels_the_ghost_where_no_token_is_near_the_goal():
    from gm_rl.ghost_replay import ghost_goal_slot

    ghost = TensorDict(mean=torch.tensor([[[0.2, 0.1, 0.05], [0.5, 0.5, 0.0]]]).expand(3, 2, 3),
                       valid=torch.tensor([[True, False], [True, True], [False, True]]), batch_size=[3, 2])
    episode = TensorDict({
        ("objects", "centroid"): torch.tensor([[[0.6, 0.0, 0.0], [0.2, 0.1, 0.03]]]).expand(3, 2, 3),
        ("objects", "mask"): torch.ones(3, 2, dtype=torch.bool),
        ("privileged", "goal_pos"): torch.tensor([0.2, 0.1, 0.03]).expand(3, 3),
        ("privileged", "is_grasped"): torch.tensor([True, True, False]),
        "target_slot": torch.tensor([1, 1, 0]),
    }, [3])
    # steps 0-1: the held cube (token 1) is over its goal, so the ghost (2 + 0) is the goal; step 2: the
    # cube is down on its place and nearest (the ghost is masked there)
    assert ghost_goal_slot(episode, ghost, num_tokens=2).tolist() == [2, 2, 1]


def test_pointer_ghosts_needs_a_ghost_bank_and_the_geometric_write():
    from gm_rl.config import apply_overrides, get_config
    from gm_rl.ghost_replay import check_ghost_config
    from gm_rl.policy import make_policy
    from gm_rl.profiles import profile_overrides

    cfg = apply_overrides(get_config("tiny"), profile_overrides("putback") + ["memory.ghost_capacity=0"])
    with pytest.raises(ValueError, match="ghost_capacity"):
        make_policy(cfg)
    with pytest.raises(ValueError, match="ghost_capacity"):
        check_ghost_config(cfg)
    with pytest.raises(ValueError, match="geometric"):
        check_ghost_config(apply_overrides(get_config("tiny"), profile_overrides("putback") + ["memory.write_rule=learned"]))
    with pytest.raises(ValueError, match="ghost_radius"):
        TargetPointer(**KW, ghosts=True, ghost_radius=0.0)


@pytest.mark.sim
def test_a_real_put_back_caches_ghost_goals_where_the_cube_was_and_trains_on_them(tmp_path):
    """One GM-PutBack-v1 expert episode (the cube away, then back) on the real simulator, cached with
    the putback profile: the put-back's goal is labelled on a ghost within the task's 2.5 cm (xy) of
    the original centre, and a single-step batch that carries the bank trains."""
    from bc_curriculum import parse_args, recipe_config

    from gm_rl.bc import SequenceBC, cache_dataset, sample_steps
    from gm_rl.data import DemoDataset, collect_demos
    from gm_rl.policy import make_policy

    collect_demos(tmp_path / "pb", "GM-PutBack-v1", 1, num_subtasks=2, image_size=64, workers=0, progress=False)
    cfg = recipe_config(parse_args(["--profile", "putback"]))
    policy = make_policy(cfg)
    (episode,) = cache_dataset(DemoDataset(tmp_path / "pb"), policy, progress=False)
    n_o, g = cfg.encoder.max_objects, cfg.memory.ghost_capacity
    assert episode["ghost", "valid"].shape == (episode.shape[0], g)
    back = episode["task", "subtask"].reshape(-1) == 1
    on_ghost = back & (episode["goal_slot"] >= n_o)
    assert on_ghost.sum() > 0.5 * back.sum()  # most of the put-back's steps have a ghost goal
    assert not (~back & (episode["goal_slot"] >= n_o)).any()  # moving the cube away, the goal is its marker
    steps = on_ghost.nonzero().reshape(-1)
    mean = episode["ghost", "mean"][steps, episode["goal_slot"][steps] - n_o]
    err = (mean - episode["privileged", "goal_pos"][steps].to(mean.dtype))[:, :2].norm(dim=-1)
    assert err.max() < 0.025, err
    # the replay's bank is the one sequence-mode training threads through the whole memory module
    from gm_rl.bc import collate
    from gm_rl.modules.target_head import ghost_candidates

    read = SequenceBC(policy, None, memory_only=True).replay(collate([episode]))
    for t in (0, len(read) // 2, len(read) - 1):
        memory = read[t]["memory"]
        torch.testing.assert_close(memory["ghost", "mean"][0], episode["ghost", "mean"][t])
        assert torch.equal(ghost_candidates(memory)[-1][0], episode["ghost", "valid"][t])
    trainer = SequenceBC(policy, torch.optim.Adam(policy.parameters(), lr=1e-3))
    batch = sample_steps([episode], [0], 8, torch.Generator().manual_seed(0))
    assert torch.isfinite(torch.tensor(trainer.single_step(batch)["target"]))

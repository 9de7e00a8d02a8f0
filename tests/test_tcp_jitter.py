"""TCP jitter (``gm_rl.data.tcp_jitter``): single steps moved off the expert's path, relabelled there."""
import pytest
import torch
from tensordict import TensorDict

from gm_rl.data.tcp_jitter import MIN_TCP_Z, PROPRIO, TCP_POSE, jitter_tcp
from gm_rl.envs.experts.hidden_bin import HiddenBinExpert
from gm_rl.modules.target_head import target_offsets

DOWN = [0.0, 1.0, 0.0, 0.0]  # TCP pointing down, wxyz
EXPERT = HiddenBinExpert()


def _steps(tcp, obj, goal, grasped, horizon=4):
    """Single steps [B] as the BC cache holds them (proprio ends with the TCP pose)."""
    b = len(tcp)
    tcp_pose = torch.cat([torch.tensor(tcp), torch.tensor([DOWN] * b)], -1)
    td = TensorDict({
        ("privileged", "subtask_kind"): torch.zeros(b, 1, dtype=torch.int64),
        TCP_POSE: tcp_pose,
        ("privileged", "target_pose"): torch.cat([torch.tensor(obj), torch.tensor([[1.0, 0, 0, 0]] * b)], -1),
        ("privileged", "goal_pos"): torch.tensor(goal),
        ("privileged", "is_grasped"): torch.tensor(grasped).reshape(b, 1),
        ("privileged", "target_placed"): torch.zeros(b, 1, dtype=torch.bool),
        PROPRIO: torch.cat([torch.randn(b, 18), tcp_pose], -1),
    }, batch_size=[b])
    labels = HiddenBinExpert()(td.select(*EXPERT.in_keys).clone())["action"]
    td.set("action_chunk", labels.unsqueeze(1).expand(b, horizon, 7).clone())
    td.set("chunk_mask", torch.ones(b, horizon, dtype=torch.bool))
    td.set("target_offset", target_offsets(td[("privileged", "target_pose")], td[("privileged", "goal_pos")], tcp_pose[:, :3]))
    return td


def _batch(b=64):
    g = torch.Generator().manual_seed(0)
    obj = (torch.rand(b, 3, generator=g) * torch.tensor([0.2, 0.2, 0.0]) + torch.tensor([0.0, 0.0, 0.02])).tolist()
    tcp = (torch.tensor(obj) + torch.rand(b, 3, generator=g) * 0.06 + torch.tensor([0.0, 0.0, 0.02])).tolist()
    grasped = [i % 2 == 0 for i in range(b)]
    return _steps(tcp, obj, [[0.1, 0.3, 0.12]] * b, grasped)


def test_moved_steps_carry_the_experts_label_at_the_moved_state():
    batch = _batch()
    before = batch.clone()
    out = jitter_tcp(batch, HiddenBinExpert(), sigma=0.03, share=1.0, generator=torch.Generator().manual_seed(1))
    assert (batch == before).all(), "the input batch must stay as it was"
    delta = out[TCP_POSE][:, :3] - batch[TCP_POSE][:, :3]
    assert delta.norm(dim=-1).gt(0).all() and out[TCP_POSE][:, 2].ge(MIN_TCP_Z - 1e-6).all()
    assert torch.allclose(out[PROPRIO][:, -7:-4] - batch[PROPRIO][:, -7:-4], delta, atol=1e-6)
    assert torch.equal(out[PROPRIO][:, :-7], batch[PROPRIO][:, :-7]) and torch.equal(out[TCP_POSE][:, 3:], batch[TCP_POSE][:, 3:])
    assert torch.allclose(out["target_offset"], target_offsets(out[("privileged", "target_pose")], out[("privileged", "goal_pos")],
                                                               out[TCP_POSE][:, :3]), atol=1e-5)
    relabel = HiddenBinExpert()(out.select(*EXPERT.in_keys).clone())["action"]
    assert torch.equal(out["action_chunk"][:, 0], relabel)
    assert not out["chunk_mask"][:, 1:].any() and out["chunk_mask"][:, 0].all()
    free = ~batch[("privileged", "is_grasped")].reshape(-1)
    assert (out["action_chunk"][free, 0, :3] - batch["action_chunk"][free, 0, :3]).abs().amax(-1).gt(1e-3).float().mean() > 0.5


def test_a_held_objects_carry_label_does_not_depend_on_the_tcp():
    """While the cube is held, the expert moves the cube to the goal: moving the TCP changes its inputs
    (the offsets) but not its position action, which is why a jittered label stays physical."""
    batch = _batch()
    out = jitter_tcp(batch, HiddenBinExpert(), sigma=0.03, share=1.0, generator=torch.Generator().manual_seed(2))
    held = batch[("privileged", "is_grasped")].reshape(-1)
    assert torch.allclose(out["action_chunk"][held, 0, :3], batch["action_chunk"][held, 0, :3], atol=1e-6)


def test_share_picks_that_fraction_and_zero_changes_nothing():
    batch = _batch(400)
    out = jitter_tcp(batch, HiddenBinExpert(), sigma=0.02, share=0.25, generator=torch.Generator().manual_seed(3))
    moved = out["tcp_jittered"]
    assert 0.15 < moved.float().mean() < 0.35
    assert torch.equal(out[PROPRIO][~moved], batch[PROPRIO][~moved]) and out["chunk_mask"][~moved].all()
    none = jitter_tcp(batch, HiddenBinExpert(), sigma=0.02, share=0.0, generator=torch.Generator().manual_seed(3))
    assert (none.exclude("tcp_jittered") == batch).all()


def test_bad_input_names_the_key_and_the_value():
    batch = _batch(4)
    with pytest.raises(KeyError, match="tcp_pose"):
        jitter_tcp(batch.exclude(TCP_POSE), HiddenBinExpert(), 0.02, 0.5, torch.Generator())
    with pytest.raises(ValueError, match="share=1.5"):
        jitter_tcp(batch, HiddenBinExpert(), 0.02, 1.5, torch.Generator())


@pytest.mark.sim
def test_on_a_real_rollout_the_proprio_tcp_is_the_experts_tcp_and_zero_jitter_is_the_recording(cached_env):
    """On the real simulator: the pointer's TCP (the proprio's last 7 entries) is the privileged TCP
    pose the expert reads, so moving both moves one state; with sigma 0 every relabelled step gives
    back the recorded expert action, and with a held cube the jittered carry label is the recorded one."""
    env = cached_env("GM-HiddenBin-v1", "none", 64)
    env.set_seed(5)
    td = env.reset(options={"num_subtasks": 2})
    roll = env.rollout(120, HiddenBinExpert(), tensordict=td, auto_reset=False, break_when_any_done=True).reshape(-1)
    assert bool(roll["next", "success"][-1])
    assert torch.allclose(roll[PROPRIO][:, -7:].float(), roll[TCP_POSE].float(), atol=1e-5)
    steps = roll.select(PROPRIO, *EXPERT.in_keys).clone()
    steps.set("action_chunk", roll["action"].unsqueeze(1).clone())
    steps.set("chunk_mask", torch.ones(roll.shape[0], 1, dtype=torch.bool))
    same = jitter_tcp(steps, HiddenBinExpert(), sigma=0.0, share=1.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(same["action_chunk"], steps["action_chunk"])
    moved = jitter_tcp(steps, HiddenBinExpert(), sigma=0.03, share=1.0, generator=torch.Generator().manual_seed(0))
    held = steps[("privileged", "is_grasped")].reshape(-1).bool()
    assert held.sum() > 5
    assert torch.allclose(moved["action_chunk"][held, 0, :3], roll["action"][held, :3].float(), atol=1e-5)


def test_the_recipe_refuses_jitter_over_several_tasks(tmp_path):
    """One expert labels the moved steps, so --tcp-jitter over two tasks fails before any caching."""
    from test_bc_recipe import load_recipe

    with pytest.raises(ValueError, match="names several"):
        load_recipe().main(["--env-ids", "GM-HiddenBin-v1,GM-PutBack-v1", "--tcp-jitter", "0.02", "--out", str(tmp_path)])

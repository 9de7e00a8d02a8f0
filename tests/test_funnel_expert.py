"""The descent funnel (``primitives.funnel_target``), the funnel HiddenBin expert, and offline
relabelling of recorded episodes (``gm_rl.data.relabel``)."""
import pytest
import torch

from gm_rl.data.relabel import relabel_actions
from gm_rl.envs.experts import primitives as P
from gm_rl.envs.experts.hidden_bin import HiddenBinExpert


def _target(pos, point=(0.0, 0.0, 0.02), **kw):
    return P.funnel_target(torch.tensor([pos]), torch.tensor([point]), **kw)[0]


def test_funnel_lands_on_the_point_when_aligned_and_hovers_when_far():
    assert torch.allclose(_target((0.002, 0.0, 0.2)), torch.tensor([0.0, 0.0, 0.02]))
    far = _target((0.3, 0.0, 0.2))
    assert far[2].item() == pytest.approx(0.02 + P.HOVER) and far[0].item() == pytest.approx(0.0)


def test_funnel_is_continuous_where_the_waypoint_expert_switches():
    """Across the waypoint expert's 8 mm "aligned" edge the funnel's target moves by millimetres."""
    a, b = _target((0.0079, 0.0, 0.05)), _target((0.0081, 0.0, 0.05))
    assert (a - b).abs().max() < 1e-3
    offsets = torch.linspace(0.0, 0.08, 161)
    heights = torch.stack([_target((float(o), 0.0, 0.2))[2] for o in offsets])
    assert heights.diff().abs().max() < 2.5 * 0.0005 + 1e-6  # Lipschitz in the offset (gain 2)


def test_funnel_rises_before_it_sweeps_sideways_when_low():
    low = _target((0.06, 0.0, 0.02))  # at the point's height, 6 cm away: far below the funnel's surface
    assert low[0].item() == pytest.approx(0.06) and low[2].item() > 0.1


def _privileged(tcp_xyz, obj_xyz, goal_xyz, kind=0, grasped=False):
    quat = torch.tensor([0.0, 1.0, 0.0, 0.0])  # pointing down
    from tensordict import TensorDict

    return TensorDict({
        ("privileged", "subtask_kind"): torch.tensor([[kind]]),
        ("privileged", "tcp_pose"): torch.cat([torch.tensor(tcp_xyz), quat]).unsqueeze(0),
        ("privileged", "target_pose"): torch.cat([torch.tensor(obj_xyz), torch.tensor([1.0, 0, 0, 0])]).unsqueeze(0),
        ("privileged", "goal_pos"): torch.tensor([goal_xyz]),
        ("privileged", "is_grasped"): torch.tensor([[grasped]]),
        ("privileged", "target_placed"): torch.tensor([[False]]),
    }, batch_size=[1])


def test_funnel_expert_descends_smoothly_where_the_waypoint_expert_flips():
    """2 cm above the cube, 7.9 vs 8.1 mm off in xy: the waypoint label flips from "descend" to
    "rise to hover"; the funnel label barely changes."""
    def dz(expert, off):
        return expert(_privileged((off, 0.0, 0.04), (0.0, 0.0, 0.02), (0.2, 0.2, 0.1)))["action"][0, 2].item()

    waypoint, funnel = HiddenBinExpert(funnel=False), HiddenBinExpert(funnel=True)
    assert dz(waypoint, 0.0159) < 0 < dz(waypoint, 0.0161)  # its edge at this height: 2 x 8 mm
    assert abs(dz(funnel, 0.0159) - dz(funnel, 0.0161)) < 0.01


def test_relabel_keeps_the_executed_action_and_names_missing_inputs():
    td = _privileged((0.05, 0.0, 0.2), (0.0, 0.0, 0.02), (0.2, 0.2, 0.1))
    td.set("action", torch.zeros(1, 7))
    relabel_actions(td, HiddenBinExpert())
    assert torch.equal(td["executed_action"], torch.zeros(1, 7)) and td["action"].abs().sum() > 0
    with pytest.raises(KeyError, match="goal_pos"):
        relabel_actions(td.exclude(("privileged", "goal_pos")), HiddenBinExpert())


@pytest.mark.sim
@pytest.mark.parametrize("funnel", [True, False])
def test_both_experts_solve_the_real_task_and_relabelling_reproduces_the_recorder(cached_env, funnel):
    """On the real simulator: each expert solves 2- and 3-sub-task episodes; relabelling a rollout
    with the expert that recorded it gives back its actions exactly (the stored privileged state is
    the expert's whole input), and the other expert changes only the position dims."""
    env = cached_env("GM-HiddenBin-v1", "none", 64)
    expert = HiddenBinExpert(funnel=funnel)
    for seed, k in ((4, 3), (5, 2)):
        env.set_seed(seed)
        td = env.reset(options={"num_subtasks": k})
        roll = env.rollout(60 * k, expert, tensordict=td, auto_reset=False, break_when_any_done=True)
        assert bool(roll["next", "success"].reshape(-1)[-1]), (funnel, seed, k)
        same = relabel_actions(roll.clone(), HiddenBinExpert(funnel=funnel))
        assert torch.equal(same["action"], roll["action"])
        other = relabel_actions(roll.clone(), HiddenBinExpert(funnel=not funnel))
        assert torch.equal(other["action"][..., 3:], roll["action"][..., 3:])
        assert not torch.equal(other["action"][..., :3], roll["action"][..., :3])


def test_funnel_expert_releases_a_cube_lowered_past_the_release_point_over_the_bin():
    """put_in_bin: a held cube 2 cm below the release point, 1 cm off the bin's centre, is released
    by the funnel expert (it drops in); the waypoint expert keeps holding it (its 1.2 cm ball)."""
    goal = (0.0, 0.2, 0.11)
    state = lambda: _privileged((0.01, 0.2, 0.09), (0.01, 0.2, 0.09), goal, kind=0, grasped=True)  # noqa: E731
    assert HiddenBinExpert(funnel=True)(state())["action"][0, 6].item() == P.OPEN
    assert HiddenBinExpert(funnel=False)(state())["action"][0, 6].item() == P.CLOSED
    away = _privileged((0.05, 0.2, 0.09), (0.05, 0.2, 0.09), goal, kind=0, grasped=True)  # 5 cm off: over the wall
    assert HiddenBinExpert(funnel=True)(away)["action"][0, 6].item() == P.CLOSED

"""GM-Sequence-v1 on the real simulator: keys and specs, plans (memory sub-tasks, length option),
sub-task events, the scripted expert (incl. a push), and failure on a wrong choice."""
import re

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gm_rl.envs import make_expert
from gm_rl.envs.experts.primitives import pick_place
from gm_rl.envs.tasks.sequence import COLORS, KIND_CODES, make_plan

pytestmark = pytest.mark.sim

ENV_ID = "GM-Sequence-v1"
VISIBLE_WORDS = ("left", "right", "nearer", "farther")


def _state_env(cached_env, k=2):
    return cached_env(ENV_ID, "none", 64, num_subtasks=k)


def _reset(env, seed, **options):
    env.set_seed(seed)
    return env.reset(options=options) if options else env.reset()


def _plan(env):
    return env.unwrapped.plans[0]


def test_resets_and_steps_with_three_views(cached_env):
    env = cached_env(ENV_ID, "three_view", 64, num_subtasks=3)
    check_env_specs(env)
    td = _reset(env, 0)
    assert td["obs", "rgb"].shape == (1, 3, 64, 64, 3)
    assert td["task", "num_subtasks"].item() == 3 and td["task", "subtask"].item() == 0
    assert td["task", "instruction"][0] == _plan(env)[0].instruction
    priv = td["privileged"]
    n_obj = priv["object_pose"].shape[1]
    assert n_obj == 6  # five cubes and the marker
    assert priv["cube_pose"].shape == (1, 5, 7) and priv["target_pose"].shape == (1, 7)
    assert priv["goal_pos"].shape == (1, 3) and priv["is_grasped"].dtype == torch.bool
    assert priv["subtask_kind"].item() == KIND_CODES[_plan(env)[0].kind]
    td = env.rand_step(td)
    assert td["next", "obs", "rgb"].dtype == torch.uint8


def test_plans_hold_a_memory_subtask_and_never_leak_it(cached_env):
    env = _state_env(cached_env)
    for seed in range(12):
        k = 3 + seed % 8
        _reset(env, seed, num_subtasks=k)
        plan = _plan(env)
        assert len(plan) == k
        memory = [j for j, st in enumerate(plan) if st.args["needs_memory"]]
        assert any(j >= 2 for j in memory), (seed, [st.instruction for st in plan])
        for st in plan:
            assert not re.search(r"\d", st.instruction), st.instruction  # no coordinates or indices
            if st.args["needs_memory"]:
                assert not any(w in st.instruction for w in VISIBLE_WORDS), st.instruction


def test_planner_feasibility_over_many_plans():
    """Pure planner check (no sim): targets are never covered, stacks are two high, goals are apart."""
    rng = np.random.RandomState(0)
    for _ in range(150):
        xy = np.array([[-0.05, -0.2], [0.05, -0.1], [-0.05, 0.0], [0.05, 0.1], [-0.05, 0.2]]) + rng.uniform(-0.01, 0.01, (5, 2))
        colors = list(rng.choice(list(COLORS), 4, replace=False))
        colors.append(colors[0])  # one identical pair
        k = int(rng.randint(2, 11))
        plan = make_plan(rng, xy, colors, k)
        on, pos = [-1] * 5, xy.copy()
        assert len(plan) == k and (k < 3 or any(st.args["needs_memory"] for st in plan[2:]))
        for st in plan:
            i = st.args["obj"]
            assert all(o != i for o in on), "target cube has a cube on top"
            if st.kind == "stack":
                b = st.args["base"]
                assert on[b] == -1 and all(o != b for o in on) and b != i
                on[i], pos[i] = b, pos[b]
            else:
                g = np.asarray(st.args["goal"])
                others = [j for j in range(5) if j != i]
                assert np.linalg.norm(pos[others] - g, axis=-1).min() > (0.06 if st.kind == "push" else 0.074)
                if st.kind == "push":
                    assert on[i] == -1
                on[i], pos[i] = -1, g


def test_num_subtasks_option_changes_the_plan_length(cached_env):
    env = _state_env(cached_env, k=2)
    td = _reset(env, 3, num_subtasks=7)
    assert len(_plan(env)) == 7 and td["task", "num_subtasks"].item() == 7
    td = _reset(env, 3)
    assert len(_plan(env)) == 2 and td["task", "num_subtasks"].item() == 2
    with pytest.raises(ValueError):
        _reset(env, 3, num_subtasks=11)


def _run_expert(env, seed, k, steps=None):
    td = _reset(env, seed, num_subtasks=k)
    ro = env.rollout(steps or 60 * k, make_expert(env), auto_reset=False, tensordict=td, break_when_any_done=True)
    return ro.reshape(-1)


@pytest.mark.parametrize("seed", [0, 1])
def test_expert_succeeds_and_events_fire_once_per_subtask(cached_env, seed):
    env = _state_env(cached_env)
    k = 3
    ro = _run_expert(env, seed, k)
    events = ro["next", "task", "subtask_done"].reshape(-1)
    success = ro["next", "success"].reshape(-1)
    index = ro["next", "task", "subtask"].reshape(-1)
    assert bool(success[-1]) and int(events.sum()) == k
    where = events.nonzero().squeeze(-1).tolist()
    assert not success[: where[-1]].any()  # success only with the last event
    assert bool(success[where[-1]])
    for n, t in enumerate(where[:-1]):
        assert int(index[t]) == n + 1 and int(ro["task", "subtask"].reshape(-1)[t]) == n
        assert ro["next", "task", "instruction"][t] == _plan(env)[n + 1].instruction
    assert int(index[-1]) == k - 1  # the index stays on the last sub-task once complete
    reward = ro["next", "reward"].reshape(-1)  # normalized dense: (sub-tasks done + progress) / k
    assert reward[-1] == pytest.approx(1.0) and reward[where[0] - 1] < 1 / k <= reward[where[0]] + 1e-6


def test_push_subtask_with_the_expert(cached_env):
    env = _state_env(cached_env)
    seed = next(s for s in range(50) if (_reset(env, s, num_subtasks=2), _plan(env)[0].kind)[1] == "push")
    ro = _run_expert(env, seed, 2, steps=60)
    kind = ro["privileged", "subtask_kind"].reshape(-1)
    events = ro["next", "task", "subtask_done"].reshape(-1)
    assert int(kind[0]) == KIND_CODES["push"]
    assert bool(events.any()), "the push sub-task did not complete"
    first = int(events.nonzero()[0])
    assert not ro["privileged", "is_grasped"].reshape(-1)[: first + 1].any()  # pushed, never grasped
    cube = ro["next", "privileged", "cube_pose"][first, _plan(env)[0].args["obj"], :3]
    goal = torch.as_tensor(_plan(env)[0].args["goal"], dtype=torch.float32)
    assert (cube[:2] - goal).norm() < 0.03 and abs(float(cube[2]) - 0.02) < 0.005


def test_picking_the_wrong_twin_fails(cached_env):
    """Carrying the identical-looking other cube instead of the named one ends the episode in failure."""
    env = _state_env(cached_env)
    for seed in range(60):
        _reset(env, seed, num_subtasks=2)
        st = _plan(env)[0]
        colors = env.unwrapped.cube_colors[0]
        twins = [j for j in range(5) if j != st.args["obj"] and colors[j] == colors[st.args["obj"]]]
        if st.kind == "pick_place" and twins:
            break
    else:
        pytest.fail("no seed with a twin as first target")
    wrong = twins[0]
    td = _reset(env, seed, num_subtasks=2)
    for _ in range(60):
        p = td["privileged"]
        obj = p["cube_pose"][:, wrong]
        grasped = torch.as_tensor([env.unwrapped.agent.is_grasping(env.unwrapped.cubes[wrong]).item()])
        td["action"] = pick_place(p["tcp_pose"], obj, p["goal_pos"], grasped).clamp(-1, 1)
        td = env.step(td)["next"]
        if td["done"].any():
            break
    assert bool(td["terminated"].any()) and not bool(td["success"].any())
    assert "not the target" in env.unwrapped.fail_reason[0]


def test_reset_is_deterministic_whatever_ran_before(cached_env):
    """The same seed gives the same initial state and the same expert rollout, whether the episode
    before it was short or long (used to differ: PhysX kept the cubes' contact pairs with the table
    from the previous episode, so a seed's outcome depended on the seed run before it)."""
    env = _state_env(cached_env, k=5)
    expert = make_expert(env)

    def episode(seed, steps):
        td = _reset(env, seed, num_subtasks=5)
        start = td["privileged", "object_pose"].clone()
        ro = env.rollout(steps, expert, auto_reset=False, tensordict=td, break_when_any_done=True).reshape(-1)
        return start, ro["next", "privileged", "cube_pose"], ro["action"]

    ref = episode(210, 30)
    episode(209, 200)  # a long episode: pushes, stacks, a hand that ends anywhere
    again = episode(210, 30)
    episode(3, 1)
    once_more = episode(210, 30)
    for other in (again, once_more):
        assert torch.equal(other[0], ref[0]), "initial object poses differ"
        assert other[1].shape == ref[1].shape
        assert torch.allclose(other[1], ref[1], atol=1e-4), float((other[1] - ref[1]).abs().max())
        assert torch.allclose(other[2], ref[2], atol=1e-3), float((other[2] - ref[2]).abs().max())

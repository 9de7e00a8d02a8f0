"""GM-PutBack-v1 on the real simulator: specs, sub-task events, expert, and the put-back checks."""
import pytest
import torch

pytestmark = pytest.mark.sim

ENV_ID = "GM-PutBack-v1"


def _env(cached_env, n=2, cameras="none"):
    return cached_env(ENV_ID, cameras, 64, num_subtasks=n)


def _reset(env, seed, **options):
    env.set_seed(seed)
    return env.reset(options=options) if options else env.reset()


def _run_until(env, policy, td, stop, max_steps=200):
    """Step ``policy`` from ``td`` until ``stop(next_td)``; returns the list of next tds."""
    out = []
    for _ in range(max_steps):
        td = env.step(policy(td))
        nxt = td.get("next")
        out.append(nxt.clone())
        if stop(nxt) or bool(nxt.get("done").any()):
            break
        td = nxt
    return out


def test_three_view_specs_and_step(cached_env):
    from torchrl.envs.utils import check_env_specs

    from gm_rl.envs.tasks.put_back import PALETTE

    env = _env(cached_env, n=3, cameras="three_view")
    check_env_specs(env, seed=0)
    td = _reset(env, 1)
    assert td["obs", "rgb"].shape[-4:] == (3, 64, 64, 3)
    assert td["task", "num_subtasks"].item() == 3
    td = env.rand_step(td)
    assert td["next", "obs", "depth"].shape[-3:] == (3, 64, 64)
    # cubes and markers in use are visible task objects; the parked (unused) ones are in no view
    seg = td["next", "privileged", "segmentation"].reshape(3, 64, 64)
    active = td["next", "privileged", "cube_active"].reshape(-1)
    names = [o.name for o in env._objects]
    for c, (colour, _) in enumerate(PALETTE):
        for kind in ("cube", "marker"):
            visible = bool((seg == names.index(f"{colour}_{kind}") + 1).any())
            assert visible == bool(active[c]), (colour, kind, visible)


def test_subtask_keys_events_and_expert(cached_env):
    from gm_rl.envs import make_expert

    env = _env(cached_env, n=3)
    expert = make_expert(env)
    td = _reset(env, 3)
    first = td["task", "instruction"]
    first = first[0] if isinstance(first, list) else first
    steps = _run_until(env, expert, td, lambda nx: bool(nx["success"].any()), max_steps=300)
    assert bool(steps[-1]["success"].all()), "expert failed at num_subtasks=3, seed 3"
    events = torch.stack([s["task", "subtask_done"].reshape(()) for s in steps])
    index = torch.stack([s["task", "subtask"].reshape(()) for s in steps])
    success = torch.stack([s["success"].reshape(()) for s in steps])
    assert int(events.sum()) == 3  # exactly once per sub-task
    assert success.nonzero().min() == len(steps) - 1  # success only at the end
    assert bool((index.diff() >= 0).all()) and int(index[-1]) == 2
    # the index advances by one right after each event but the last
    ev = events.nonzero().squeeze(-1).tolist()
    for t in ev[:-1]:
        before = int(index[t - 1]) if t > 0 else 0
        assert int(index[t]) == before + 1
    instructions = [first] + [
        (s["task", "instruction"][0] if isinstance(s["task", "instruction"], list) else s["task", "instruction"])
        for s in steps
    ]
    distinct = list(dict.fromkeys(instructions))
    assert len(distinct) == 3
    assert distinct[0].endswith("marker") and distinct[1].endswith("marker")
    assert distinct[2].endswith("back where it was") and distinct[0].split()[2] == distinct[2].split()[2]
    assert all(s["task", "num_subtasks"].item() == 3 for s in steps)


@pytest.mark.parametrize("seed", [11, 12])
def test_expert_succeeds_two_subtasks(cached_env, seed):
    from gm_rl.envs import make_expert

    env = _env(cached_env, n=2)
    td = _reset(env, seed)
    steps = _run_until(env, make_expert(env), td, lambda nx: bool(nx["success"].any()), max_steps=150)
    assert bool(steps[-1]["success"].all()), f"expert failed at seed {seed}"


def test_put_back_needs_original_place(cached_env):
    """Originals recorded at reset; nothing sits there after the move-away; 5 cm off never completes;
    the exact place does."""
    from mani_skill.utils.structs.pose import Pose

    from gm_rl.envs import make_expert
    from gm_rl.envs.tasks.put_back import PALETTE

    env = _env(cached_env, n=2)
    base = env.unwrapped
    td = _reset(env, 5)
    colour = int(td["privileged", "target_color"].reshape(()))
    start = td["privileged", "target_pose"].reshape(7)
    original = td["privileged", "original_pos"].reshape(-1, 3)[colour]
    torch.testing.assert_close(original, start[:3])
    expert = make_expert(env)
    steps = _run_until(env, expert, td, lambda nx: int(nx["task", "subtask"].reshape(())) == 1, max_steps=150)
    nx = steps[-1]
    assert int(nx["task", "subtask"].reshape(())) == 1
    instruction = nx["task", "instruction"]
    instruction = instruction[0] if isinstance(instruction, list) else instruction
    assert instruction == f"put the {PALETTE[colour][0]} cube back where it was"
    assert torch.equal(nx["privileged", "goal_pos"].reshape(3), original)  # privileged only
    # nothing (no cube, no marker) sits at the original place now
    poses = nx["privileged", "object_pose"].reshape(-1, 7)[:, :3]
    assert ((poses[:, :2] - original[:2]).norm(dim=-1) > 0.025).all()

    # teleport the cube 5 cm off the original place: resting, released, yet the sub-task stays open
    cube = base.cubes[colour]
    quat = cube.pose.q
    cube.set_pose(Pose.create_from_pq((original + torch.tensor([0.05, 0.0, 0.0])).reshape(1, 3), quat))
    idle = torch.zeros(*nx.batch_size, 7)
    idle[..., 6] = 1.0
    td = nx
    for _ in range(15):
        td = env.step(td.set("action", idle.clone()))["next"]
        assert not bool(td["task", "subtask_done"].any()) and not bool(td["success"].any())
    # the exact original place completes it
    cube.set_pose(Pose.create_from_pq(original.reshape(1, 3), quat))
    done = False
    for _ in range(15):
        td = env.step(td.set("action", idle.clone()))["next"]
        if bool(td["success"].any()):
            done = True
            break
    assert done and bool(td["task", "subtask_done"].any())


def test_expert_with_shifted_goal_does_not_complete(cached_env):
    from gm_rl.envs.experts.put_back import PutBackExpert

    env = _env(cached_env, n=2)
    td = _reset(env, 6)
    wrong = PutBackExpert(goal_offset=torch.tensor([0.0, 0.05, 0.0]))
    steps = _run_until(env, wrong, td, lambda nx: bool(nx["success"].any()), max_steps=110)
    last = steps[-1]
    assert int(last["task", "subtask"].reshape(())) == 1  # the move-away was done
    assert not bool(last["success"].any())
    pose = last["privileged", "target_pose"].reshape(7)[:3]
    off = (pose - last["privileged", "goal_pos"].reshape(3)).norm()
    assert 0.035 < off < 0.065 and not bool(last["privileged", "is_grasped"].any())


def test_cube_off_table_fails(cached_env):
    from mani_skill.utils.structs.pose import Pose

    env = _env(cached_env, n=2)
    base = env.unwrapped
    td = _reset(env, 7)
    colour = int(td["privileged", "target_color"].reshape(()))
    base.cubes[colour].set_pose(Pose.create_from_pq(torch.tensor([[0.75, 0.0, 0.1]])))
    idle = torch.zeros(*td.batch_size, 7)
    for _ in range(30):
        td = env.step(td.set("action", idle.clone()))["next"]
        if bool(td["done"].any()):
            break
    assert bool(td["terminated"].any()) and not bool(td["success"].any())


def test_layout_num_subtasks_option_and_seeding(cached_env):
    from gm_rl.envs.tasks.put_back import PALETTE, subtask_layout

    assert [subtask_layout(n) for n in (2, 3, 5, 10)] == [(1, False), (1, True), (2, True), (5, False)]
    with pytest.raises(ValueError):
        subtask_layout(11)
    env = _env(cached_env, n=2)
    base = env.unwrapped
    td = _reset(env, 8, num_subtasks=10)
    assert td["task", "num_subtasks"].item() == 10
    active = td["privileged", "cube_active"].reshape(-1)
    assert int(active.sum()) == 5
    plan = base.plans[0]
    kinds = [s.kind for s in plan]
    assert kinds == ["move_away"] * 5 + ["put_back"] * 5
    moved = [s.args["cube"] for s in plan[:5]]
    back = [s.args["cube"] for s in plan[5:]]
    assert sorted(moved) == sorted(back) and len(set(moved)) == 5
    names = {PALETTE[c][0] for c in moved}
    assert all(any(n in s.instruction for n in names) for s in plan)
    orig = td["privileged", "original_pos"].reshape(-1, 3)[active]
    marks = td["privileged", "marker_pos"].reshape(-1, 3)[active]
    pts = torch.cat([orig, marks])[:, :2]
    dist = torch.cdist(pts, pts) + torch.eye(len(pts))
    assert dist.min() >= 0.09 - 1e-4
    # instructions never carry coordinates
    assert not any(ch.isdigit() for s in plan for ch in s.instruction)
    # same seed, same layout; another seed, another one; odd n adds the distractor sub-task
    again = _reset(env, 8, num_subtasks=10)
    torch.testing.assert_close(again["privileged", "original_pos"], td["privileged", "original_pos"])
    other = _reset(env, 9, num_subtasks=5)
    assert [s.kind for s in base.plans[0]] == ["move_away"] * 2 + ["intervene"] + ["put_back"] * 2
    assert int(other["privileged", "cube_active"].sum()) == 3
    assert not torch.allclose(other["privileged", "original_pos"], td["privileged", "original_pos"])
    # back to the constructor's default
    assert _reset(env, 8)["task", "num_subtasks"].item() == 2


def test_funnel_carry_is_continuous_where_the_waypoint_carry_switches():
    """Revision 2's carry (``carry_funnel``) moves the TCP as a continuous function of the held cube's
    offset; revision 1's (``carry_place``) switches from an xy correction at constant height to a rise
    at 3 cm, where a policy's ~1 cm goal error averaged the two labels into a stall (session 25)."""
    from gm_rl.envs.experts.put_back import PutBackExpert, carry_funnel, carry_place

    assert PutBackExpert().revision == 2 and PutBackExpert(funnel=False).revision == 1
    tcp = torch.tensor([0.0, 0.0, 0.06, 0.0, 1.0, 0.0, 0.0]).repeat(2, 1)
    obj = torch.tensor([0.0, 0.0, 0.02, 1.0, 0.0, 0.0, 0.0]).repeat(2, 1)
    goal = torch.tensor([[0.0295, 0.0, 0.02], [0.0305, 0.0, 0.02]])  # either side of carry_place's 3 cm
    jump = lambda a: (a[0, :3] - a[1, :3]).norm()  # noqa: E731
    assert jump(carry_place(tcp, obj, goal)) > 0.2
    assert jump(carry_funnel(tcp, obj, goal)) < 0.05
    assert (carry_funnel(tcp, obj, goal)[:, 6] < 0).all()  # 3 cm off: still held

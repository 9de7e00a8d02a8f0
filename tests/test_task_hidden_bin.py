"""GM-HiddenBin-v1 on the real simulator: specs, sub-task events, the expert, failures, and hiding."""
import re

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gm_rl.envs import make_expert
from gm_rl.envs.experts import primitives as P
from gm_rl.envs.tasks.hidden_bin import BIN_FLOOR, CUBE_HALF, LID_CLOSE_DELAY, LID_TOP, TOUCH_HEIGHT, TOUCH_WAIT_HEIGHT, HiddenBinEnv
from gm_rl.modules.target_head import named_colour

pytestmark = pytest.mark.sim

ENV_ID = "GM-HiddenBin-v1"


def _reset(env, seed, k):
    env.set_seed(seed)
    return env.reset(options={"num_subtasks": k})


def _run_expert_until(env, td, expert, stop, max_steps):
    """Step the expert until ``stop(td)``; returns the last observation td (already step_mdp'd)."""
    for _ in range(max_steps):
        if stop(td):
            return td
        td = env.step(expert(td))["next"]
        assert not td["done"].any() or stop(td)
    raise AssertionError("condition not reached")


def _object_index(env, name):
    names = [o.name for o in env._objects]
    return names.index(name)


def test_resets_steps_and_specs_three_view(cached_env):
    env = cached_env(ENV_ID, "three_view", 64)
    check_env_specs(env)
    td = _reset(env, 0, 3)
    assert td["obs", "rgb"].shape == (1, 3, 64, 64, 3)
    assert td["task", "num_subtasks"].item() == 3 and td["task", "subtask"].item() == 0
    assert re.fullmatch(r"put the \w+ cube in the (left|right) bin", td["task", "instruction"][0])
    for key in ("subtask_kind", "target_pose", "goal_pos", "is_grasped", "cube_bin", "bin_pose", "lid_pose"):
        assert ("privileged", key) in td.keys(True)
    td = env.rand_step(td)
    assert td["next", "obs", "rgb"].shape == (1, 3, 64, 64, 3)


def test_subtask_events_and_expert_success(cached_env):
    """Each sub-task's event fires exactly once, the index advances, success only at the end."""
    env = cached_env(ENV_ID, "none", 64)
    expert = make_expert(env)
    for seed, k in ((1, 3), (2, 2), (3, 2)):
        td = _reset(env, seed, k)
        roll = env.rollout(60 * k, expert, tensordict=td, auto_reset=False, break_when_any_done=True)
        nxt = roll["next"]
        events = nxt["task", "subtask_done"].reshape(-1)
        success = nxt["success"].reshape(-1)
        sub = nxt["task", "subtask"].reshape(-1)
        assert success[-1] and not success[:-1].any(), (seed, k)
        assert int(events.sum()) == k, (seed, k)
        assert events[-1]
        # the index advances by one right after each event (and stays at k-1 at the end)
        expected = torch.cumsum(events.long(), 0).clamp(max=k - 1)
        assert torch.equal(sub, expected), (sub, expected)
        assert int(roll["task", "subtask"].reshape(-1)[0]) == 0
        # (normalised) dense reward = (completed sub-tasks + progress of the current one) / k
        reward = nxt["reward"].reshape(-1) * k
        at_events = reward[events]
        assert torch.all(at_events >= torch.arange(1, k + 1) - 1e-5) and abs(float(reward[-1]) - k) < 1e-5
        assert float(reward[0]) < 0.5 and float(reward[: int(events.nonzero()[0, 0])].max()) <= 1.0 + 1e-5
        instructions = roll[0]["next", "task", "instruction"]
        instructions = instructions.tolist() if hasattr(instructions, "tolist") else list(instructions)
        assert instructions[-1].startswith("touch the lid of the bin that holds the")
        assert len(set(instructions)) >= min(k, 2)
        # every sub-task names a cube of the task's palette: the memory cue's colour label; the touch's is put_in_bin's
        rgb, named = named_colour(instructions, HiddenBinEnv.cube_colours)
        assert named.all() and torch.equal(rgb[-1], rgb[0]), instructions


def test_success_survives_the_reset_that_follows_it(cached_env):
    """A collector steps past a done step with ``step_and_maybe_reset``; the reset must not erase
    the recorded success (it once did: the observation's ``success`` viewed a buffer the reset cleared
    in place, so every evaluation counted successful episodes as failures)."""
    env = cached_env(ENV_ID, "none", 64)
    expert = make_expert(env)
    td = _reset(env, 2, 2)
    roll = env.rollout(90, expert, tensordict=td, auto_reset=False, break_when_any_done=False)
    done = roll["next", "done"].reshape(-1).nonzero().reshape(-1)
    assert len(done) >= 1
    assert bool(roll["next", "success"].reshape(-1)[done[0]])


def test_lids_close_a_few_steps_after_put_in_bin(cached_env):
    """The lids stay open LID_CLOSE_DELAY steps after put_in_bin completes, so the views show the cube
    resting in its bin; meanwhile the touch goal hovers above where the lid will be, and no touch counts."""
    env = cached_env(ENV_ID, "three_view", 64)
    expert = make_expert(env)
    u = env.unwrapped
    td = _reset(env, 6, 2)
    cube_k = _object_index(env, "cube") + 1
    td = _run_expert_until(env, td, expert, lambda t: t["task", "subtask"].item() == 1, 120)
    assert td["task", "subtask_done"].all() and not td["privileged", "lids_closed"].any()
    holder = int(td["privileged", "cube_bin"])
    assert bool(u._in_bin(u.cube.pose.p)[0, holder])
    assert (td["privileged", "segmentation"] == cube_k).any()  # seen where it rests
    goal = td["privileged", "goal_pos"][0]
    assert torch.allclose(goal[:2], u.bin_xy[0, holder], atol=1e-5)
    assert abs(float(goal[2]) - (LID_TOP + 0.008 + TOUCH_WAIT_HEIGHT)) < 1e-5
    # the target is the lid itself, where it still rests behind its bin
    torch.testing.assert_close(td["privileged", "target_pose"][0], td["privileged", "lid_pose"][0, holder])
    for step in range(LID_CLOSE_DELAY):
        assert not td["privileged", "lids_closed"].any(), step
        td = env.step(expert(td))["next"]
        assert not td["done"].any()
    assert td["privileged", "lids_closed"].all()
    assert not (td["privileged", "segmentation"] == cube_k).any()
    assert abs(float(td["privileged", "goal_pos"][0, 2]) - (LID_TOP + 0.008)) < 1e-5
    lids = td["privileged", "lid_pose"][0, :, :3]
    assert torch.allclose(lids[:, :2], u.bin_xy[0], atol=1e-5)


def test_touching_the_wrong_lid_fails(cached_env):
    env = cached_env(ENV_ID, "none", 64)
    expert = make_expert(env)
    td = _reset(env, 4, 2)
    td = _run_expert_until(env, td, expert, lambda t: t["privileged", "lids_closed"].all(), 120)
    wrong = 1 - int(td["privileged", "cube_bin"])
    lid = td["privileged", "lid_pose"][0, wrong, :3]
    yaw = P.yaw_of(td["privileged", "tcp_pose"][:, 3:])
    for t in range(60):
        tcp = td["privileged", "tcp_pose"]
        point = lid.clone()
        point[2] = LID_TOP + 0.005
        above = point.clone()
        above[2] += 0.1
        far = (tcp[0, :2] - point[:2]).norm() > 0.01
        target = above if far else point
        a = P.action(P.move_to(tcp[:, :3], target[None]), P.orient_down(tcp[:, 3:], yaw), P.CLOSED)
        td = env.step(td.set("action", a))["next"]
        if td["done"].any():
            break
    assert td["terminated"].all() and not td["success"].any()
    assert env.unwrapped._failed[0]


def _press_lid(env, td, lid_xyz, height, steps, max_descent=1.0, gripper=P.OPEN):
    """Hold the gripper (open: as the expert's touch) over ``lid_xyz`` [3] with the TCP ``height`` m above the lid's top,
    descending at most ``max_descent`` of the action's range a step; returns (td, lowest TCP
    height above the top, whether the episode ended)."""
    yaw = P.yaw_of(td["privileged", "tcp_pose"][:, 3:])
    lowest = float("inf")
    for _ in range(steps):
        tcp = td["privileged", "tcp_pose"]
        point = lid_xyz.clone()
        point[2] = LID_TOP + height
        dpos = P.move_to(tcp[:, :3], point[None])
        dpos[:, 2] = dpos[:, 2].clamp(min=-max_descent)
        td = env.step(td.set("action", P.action(dpos, P.orient_down(tcp[:, 3:], yaw), gripper)))["next"]
        lowest = min(lowest, float(td["privileged", "tcp_pose"][0, 2]) - LID_TOP)
        if td["done"].any():
            return td, lowest, True
    return td, lowest, False


def test_a_gripper_resting_on_the_right_lid_touches_it_and_hovering_does_not(cached_env):
    """A slow descent onto the lid with the gripper open (the expert's touch since its revision 3)
    counts; 2 cm of air under the fingers does not. (Closed-loop touches that stalled 2.6 cm above
    a lid had a cube caught in their closed fingers.)"""
    env = cached_env(ENV_ID, "none", 64)
    expert = make_expert(env)
    td = _reset(env, 4, 2)
    td = _run_expert_until(env, td, expert, lambda t: t["privileged", "lids_closed"].all(), 120)
    right = int(td["privileged", "cube_bin"])
    lid = td["privileged", "lid_pose"][0, right, :3]
    td, lowest, done = _press_lid(env, td, lid, 0.045, 30)  # 4.5 cm above the top: 2 cm of air below the fingers
    assert not done and lowest > 0.035, lowest
    td, lowest, done = _press_lid(env, td, lid, -0.02, 40, max_descent=0.05)  # down at 5 mm a step, into the lid
    assert done and td["success"].all(), lowest
    assert 0.0 < lowest < TOUCH_HEIGHT, lowest


def test_cube_dropped_in_the_wrong_bin_fails(cached_env):
    from mani_skill.utils.structs.pose import Pose

    env = cached_env(ENV_ID, "none", 64)
    td = _reset(env, 5, 3)
    u = env.unwrapped
    wrong = 1 - int(u.cube_bin[0])
    p = torch.zeros(1, 3)
    p[0, :2] = u.bin_xy[0, wrong]
    p[0, 2] = BIN_FLOOR + CUBE_HALF + 0.002
    u.cube.set_pose(Pose.create_from_pq(p))
    for _ in range(10):
        td = env.step(td.set("action", torch.tensor([[0, 0, 0, 0, 0, 0, 1.0]])))["next"]
        if td["done"].any():
            break
    assert td["terminated"].all() and not td["success"].any()


def test_last_instruction_names_no_bin(cached_env):
    """The touch instruction is the same text whichever bin holds the cube (only the colour varies)."""
    env = cached_env(ENV_ID, "none", 64)
    u = env.unwrapped
    seen_bins, templates = set(), set()
    for seed in range(12):
        _reset(env, seed, 2 + seed % 3)
        last = u.plans[0][-1].instruction
        colour = u.episode_colours[0]["cube"]
        assert "left" not in last and "right" not in last
        templates.add(last.replace(colour, "<c>"))
        seen_bins.add(int(u.cube_bin[0]))
    assert seen_bins == {0, 1}
    assert templates == {"touch the lid of the bin that holds the <c> cube"}
    # seeded: the same seed gives the same layout, colours and plan
    a = _reset(env, 7, 5)
    plan_a = [s.instruction for s in u.plans[0]]
    b = _reset(env, 7, 5)
    assert plan_a == [s.instruction for s in u.plans[0]]
    assert torch.equal(a["privileged", "object_pose"], b["privileged", "object_pose"])


def test_pick_place_targets_the_twin_nearer_to_the_marker(cached_env):
    """Of two identical cubes the plan (so the expert and the privileged target) names the one nearer
    to the marker, an observable choice; the expert then moves that one and completes the episode."""
    env = cached_env(ENV_ID, "none", 64)
    u = env.unwrapped
    expert = make_expert(env)
    ambiguous = 0
    for seed in range(30):
        td = _reset(env, seed, 3)
        st = u.plans[0][1]
        assert st.kind == "pick_place" and st.args["obj"] in st.args["candidates"]
        if len(st.args["candidates"]) < 2:
            continue
        ambiguous += 1
        cubes = torch.stack([c.pose.p[0, :2] for c in u.cubes])
        marker = u.marker_xy[0, st.args["marker"]]
        dist = {c: float((cubes[c] - marker).norm()) for c in st.args["candidates"]}
        assert dist[st.args["obj"]] == min(dist.values()), (seed, dist)
        if ambiguous == 1:  # one episode through the simulator: the expert moves the named twin
            other = next(c for c in st.args["candidates"] if c != st.args["obj"])
            start = cubes[other].clone()
            roll = env.rollout(200, expert, tensordict=td, auto_reset=False, break_when_any_done=True)
            assert roll["next", "success"].reshape(-1)[-1], seed
            assert float((u.cubes[other].pose.p[0, :2] - start).norm()) < 0.01
    assert ambiguous >= 10


def test_hidden_at_last_subtask_three_view(cached_env):
    """At the last sub-task the cube is invisible in every view and the render does not depend on
    which bin holds it: moving the cube to the other bin leaves every image unchanged."""
    from mani_skill.utils.structs.pose import Pose

    env = cached_env(ENV_ID, "three_view", 64)
    expert = make_expert(env)
    td = _reset(env, 6, 2)
    cube_k = _object_index(env, "cube") + 1  # privileged segmentation ids are object index + 1
    assert (td["privileged", "segmentation"] == cube_k).any()  # visible before the lids close
    td = _run_expert_until(env, td, expert, lambda t: t["privileged", "lids_closed"].all(), 120)
    instruction = td["task", "instruction"][0]
    assert "left" not in instruction and "right" not in instruction
    assert not (td["privileged", "segmentation"] == cube_k).any()
    lids = td["privileged", "lid_pose"][0, :, :3]
    bins = td["privileged", "bin_pose"][0, :, :3]
    assert torch.allclose(lids[:, :2], bins[:, :2], atol=1e-4) and torch.all(lids[:, 2] > 0.05)

    u = env.unwrapped
    uids = env.camera_uids
    before = u.get_obs()["sensor_data"]
    cube = u.cube.pose.p.clone()
    holder = int(td["privileged", "cube_bin"])
    other = u.bin_xy[0, 1 - holder]
    moved = cube.clone()
    moved[0, :2] = other + (cube[0, :2] - u.bin_xy[0, holder])
    u.cube.set_pose(Pose.create_from_pq(moved, u.cube.pose.q))
    after = u.get_obs()["sensor_data"]
    for uid in uids:
        for key in ("rgb", "depth", "segmentation"):
            assert torch.equal(before[uid][key], after[uid][key]), (uid, key)
    # the two closed bins look alike: same colour statistics of their lid pixels (overhead view)
    seg = td["privileged", "segmentation"][0, 2]
    rgb = td["obs", "rgb"][0, 2].float()
    means = []
    for name in ("lid_left", "lid_right"):
        mask = seg == _object_index(env, name) + 1
        assert mask.sum() > 10
        means.append(rgb[mask].mean(0))
    assert (means[0] - means[1]).abs().max() < 20


def test_num_subtasks_validation(cached_env):
    from gm_rl.envs import make_env

    env = cached_env(ENV_ID, "none", 64)
    for k in (2, 10):
        assert _reset(env, 0, k)["task", "num_subtasks"].item() == k
    with pytest.raises(ValueError):
        _reset(env, 0, 11)
    with pytest.raises(ValueError):
        make_env(ENV_ID, cameras="none", num_subtasks=1)


def test_the_prior_primitives_span_the_experts_real_episode(cached_env):
    """``policy.prior_form=primitives`` assumes the expert's position action is, at each step, one of
    ``primitive_actions`` on the true offsets. On a real 3-sub-task episode it is, on nearly every step
    (the exception: the last steps of ``put_in_bin``'s retreat, which slows as it nears its height)."""
    from gm_rl.modules.action_prior import primitive_actions
    from gm_rl.modules.target_head import target_offsets

    env = cached_env(ENV_ID, "none", 64)
    expert = make_expert(env)
    td = _reset(env, 4, 3)
    roll = env.rollout(150, expert, tensordict=td, auto_reset=False, break_when_any_done=True)
    assert roll["next", "success"].any()
    tcp = roll["privileged", "tcp_pose"].reshape(-1, 7)[:, :3]
    offset = target_offsets(roll["privileged", "target_pose"].reshape(-1, 7), roll["privileged", "goal_pos"].reshape(-1, 3), tcp)
    gap = (primitive_actions(offset) - roll["action"].reshape(-1, 7)[:, None, :3]).abs().amax(-1).amin(-1)
    assert (gap < 1e-4).float().mean() > 0.9, gap

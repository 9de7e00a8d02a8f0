"""make_env on the real ManiSkill simulator with real CPU (lavapipe) rendering."""
import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gm_rl.envs import make_env

pytestmark = pytest.mark.sim

OBS_KEYS = {
    ("obs", "rgb"): torch.uint8,
    ("obs", "depth"): torch.float32,
    ("obs", "segmentation"): torch.int64,
    ("obs", "intrinsics"): torch.float32,
    ("obs", "cam2world"): torch.float32,
    ("obs", "proprio"): torch.float32,
    ("task", "subtask"): torch.int64,
    ("task", "subtask_done"): torch.bool,
    ("task", "num_subtasks"): torch.int64,
    ("privileged", "object_pose"): torch.float32,
    ("privileged", "segmentation"): torch.int64,
    "success": torch.bool,
}


@pytest.mark.parametrize("cameras,views", [("single", 1), ("two_view", 2), ("three_view", 3)])
def test_specs_and_keys_for_every_rig(cached_env, cameras, views):
    env = cached_env("PickCube-v1", cameras, (40, 56))
    check_env_specs(env)
    td = env.reset()
    assert env.batch_size == (1,)
    for key, dtype in OBS_KEYS.items():
        assert td.get(key).dtype == dtype, key
    assert td["obs", "rgb"].shape == (1, views, 40, 56, 3)
    assert td["obs", "depth"].shape == td["obs", "segmentation"].shape == (1, views, 40, 56)
    assert td["obs", "cam2world"].shape == (1, views, 4, 4)
    assert isinstance(td["task", "instruction"][0], str) and "cube" in td["task", "instruction"][0]
    assert len(set(env.camera_uids)) == views


def test_views_are_distinct_viewpoints(cached_env):
    td = cached_env("PickCube-v1", "three_view", 64).reset()
    c2w = td["obs", "cam2world"][0]
    eyes, forwards = c2w[:, :3, 3], c2w[:, :3, 2]
    for a in range(3):
        for b in range(a + 1, 3):
            angle = math.degrees(math.acos(float((forwards[a] * forwards[b]).sum().clamp(-1, 1))))
            assert 15 < angle < 45, (a, b, angle)  # the added views orbit ~30 degrees off the front
            assert (eyes[a] - eyes[b]).norm() > 0.1
    rgb = td["obs", "rgb"][0].float()
    assert (rgb[0] - rgb[1]).abs().mean() > 5 and (rgb[0] - rgb[2]).abs().mean() > 5


def test_geometry_object_projects_onto_its_segment_at_its_depth(cached_env):
    """cam2world (OpenCV), intrinsics, depth in metres and privileged segmentation agree."""
    env = cached_env("PickCube-v1", "three_view", 96)
    td = env.reset()
    cube = td["privileged", "object_pose"][0, 0, :3]
    for v in range(3):
        world2cam = torch.linalg.inv(td["obs", "cam2world"][0, v])
        p_cam = world2cam[:3, :3] @ cube + world2cam[:3, 3]
        uvw = td["obs", "intrinsics"][0, v] @ p_cam
        u, w = int(uvw[0] / uvw[2]), int(uvw[1] / uvw[2])
        seg = td["privileged", "segmentation"][0, v]
        if not (0 <= u < 96 and 0 <= w < 96) or seg[w, u] != 1:
            continue  # the cube may be hidden by the arm in this view
        # depth of the visible cube face is within a cube half-diagonal of its centre's depth
        assert abs(float(td["obs", "depth"][0, v, w, u]) - float(p_cam[2])) < 0.04
        break
    else:
        pytest.fail("the cube's centre projects onto the cube's segment in no view")


def test_segmentation_is_frame_local_with_robot_merged(cached_env):
    env = cached_env("PickCube-v1", "three_view", 64)
    env.set_seed(0)
    td = env.reset()
    mappings = set()
    for _ in range(8):
        local, priv = td["obs", "segmentation"][0], td["privileged", "segmentation"][0]
        assert ((local == 0) == (priv == 0)).all()
        assert local[priv == -1].unique().numel() == 1  # every robot link is one segment
        pairs = torch.stack([priv.flatten(), local.flatten()], 1).unique(dim=0)
        pairs = pairs[pairs[:, 0] != 0]
        assert pairs[:, 0].unique().numel() == pairs.shape[0]  # consistent across the three views
        mappings.add(tuple(map(tuple, pairs.tolist())))
        td = env.rand_step(td)["next"]
    assert len(mappings) > 1  # relabelled each frame: ids carry no identity


def test_depth_is_metric(cached_env):
    td = cached_env("PickCube-v1", "three_view", 64).reset()
    depth = td["obs", "depth"]
    hit = depth[depth > 0]
    assert hit.numel() > 0.5 * depth.numel() and 0.2 < hit.median() < 3.0


def test_same_seed_same_initial_state(cached_env):
    env = cached_env("PickCube-v1", "single", 32)
    env.set_seed(7)
    a = env.reset()
    env.rand_step(a.clone())
    env.set_seed(7)
    b = env.reset()
    env.set_seed(8)
    c = env.reset()
    torch.testing.assert_close(a["privileged", "object_pose"], b["privileged", "object_pose"])
    assert (a["obs", "rgb"] == b["obs", "rgb"]).all()
    assert not torch.allclose(a["privileged", "object_pose"], c["privileged", "object_pose"])


def test_rollout_reward_done_success(cached_env):
    env = cached_env("PickCube-v1", "single", 32, max_episode_steps=6)
    r = env.rollout(10, break_when_any_done=True)
    assert r.shape == (1, 6)
    assert r["next", "truncated"][0, -1].item() and r["next", "done"][0, -1].item()
    assert not r["next", "done"][0, :-1].any()
    assert r["next", "reward"].dtype == torch.float32 and r["next", "reward"].shape == (1, 6, 1)
    assert r["next", "success"].shape == (1, 6, 1)


def test_positive_rotation_command_turns_tcp_positively(cached_env):
    """The rotation-sign correction (gm_rl.envs.controller): +1 on r_i turns the TCP about +axis i."""
    from scipy.spatial.transform import Rotation

    env = cached_env("PickCube-v1", "single", 32)
    for axis in range(3):
        td = env.reset()
        q0 = env.unwrapped.agent.tcp.pose.q[0].numpy()
        action = torch.zeros(1, 7)
        action[0, 3 + axis] = 1.0
        for _ in range(5):
            td = env.step(td.set("action", action))["next"]
        q1 = env.unwrapped.agent.tcp.pose.q[0].numpy()
        r0, r1 = Rotation.from_quat(q0[[1, 2, 3, 0]]), Rotation.from_quat(q1[[1, 2, 3, 0]])
        rotvec = (r1 * r0.inv()).as_rotvec()  # world (= root-aligned) frame
        assert rotvec[axis] > 0.1, (axis, rotvec)
        assert abs(rotvec[axis]) > 3 * max(abs(rotvec[i]) for i in range(3) if i != axis)


def test_other_task_and_third_party_registration():
    from mani_skill.envs.tasks.tabletop.push_cube import PushCubeEnv
    from mani_skill.utils.registration import register_env

    @register_env("ThirdPartyPushCube-v0", max_episode_steps=20, override=True)
    class ThirdPartyPushCube(PushCubeEnv):
        """**Task Description:** Push the cube to the target."""

    for env_id in ("StackCube-v1", "ThirdPartyPushCube-v0"):
        env = make_env(env_id, cameras="two_view", image_size=32, seed=0)
        check_env_specs(env)
        assert env.max_episode_steps in (20, 50)
        env.close()


# ---------------------------------------------------------------- bad input
def test_unknown_env_id_suggests_close_matches():
    with pytest.raises(KeyError, match="PickCube-v1"):
        make_env("PickCub-v1")


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(cameras="fisheye"), "unknown camera rig"),
        (dict(image_size=0), "image_size"),
        (dict(image_size=-8), "image_size"),
        (dict(num_envs=0), "num_envs"),
        (dict(sim_backend="tpu"), "sim_backend"),
        (dict(obs_mode="state"), "obs_mode"),
    ],
)
def test_bad_arguments_are_refused_before_building(kwargs, match):
    with pytest.raises((ValueError, KeyError), match=match):
        make_env("PickCube-v1", **kwargs)


@pytest.mark.parametrize(
    "action,error,match",
    [
        (torch.zeros(1, 6), ValueError, r"shape \(1, 7\)"),
        (torch.zeros(7), ValueError, r"shape \(1, 7\)"),
        (torch.zeros(1, 7, dtype=torch.int64), TypeError, "floating-point"),
        (torch.full((1, 7), float("nan")), ValueError, "NaN"),
    ],
)
def test_bad_actions_are_refused(cached_env, action, error, match):
    env = cached_env("PickCube-v1", "single", 32)
    td = env.reset()
    with pytest.raises(error, match=match):
        env.step(td.set("action", action) if action.shape == (1, 7) else _force(td, action))


def _force(td, action):
    out = td.clone()
    out._tensordict["action"] = action  # bypass the batch-size check of TensorDict.set
    return out


def test_no_camera_rig_is_state_only_and_fast_to_build():
    env = make_env("PickCube-v1", cameras="none", seed=0)
    check_env_specs(env)
    td = env.reset()
    assert ("obs", "rgb") not in td.keys(True) and ("obs", "proprio") in td.keys(True)
    assert td["privileged", "object_pose"].shape == (1, 1, 7)
    env.close()

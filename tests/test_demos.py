"""Demonstration datasets on the real simulator: collect, reload, resume after a kill, checksums, filters.

Collection runs in-process (``workers=0``, the same ``collect_demos`` the recipe calls) so the file
stays fast; the spawned-worker path has its own ``slow`` test.
"""
import json
import shutil

import pytest
import torch
from tensordict import TensorDict

from gm_rl.data import CorruptEpisodeError, DemoDataset, collect_demos, demos, random_policy
from gm_rl.envs.experts import ScriptedExpert, primitives, register_expert

pytestmark = pytest.mark.sim

ENV = dict(env_id="PickCube-v1", cameras="two_view", image_size=32, max_episode_steps=4)
GOAL = torch.tensor([0.05, 0.05, 0.12])  # a fixed world goal above the table


@register_expert("PickCube-v1")
class PickCubeTestExpert(ScriptedExpert):
    """Pick-and-place of PickCube's cube towards ``GOAL``, on privileged pose and proprio only."""

    in_keys = [("privileged", "object_pose"), ("obs", "proprio")]

    def act(self, td):
        proprio = td.get(("obs", "proprio"))
        tcp, cube = proprio[:, -7:], td.get(("privileged", "object_pose"))[:, 0]
        width = proprio[:, 7:9].sum(-1)  # Panda finger joints: ~0.08 open, ~0.04 on a 4 cm cube
        grasped = (width > 0.03) & (width < 0.07) & ((tcp[:, :3] - cube[:, :3]).norm(dim=-1) < 0.03)
        return primitives.pick_place(tcp, cube, GOAL.expand(len(td), 3), grasped)


class FailAt:
    """Policy factory whose policy raises at step ``step`` of seed index ``index`` (a crash mid-episode)."""

    def __init__(self, index, step, seed=0):
        self.seed, self.step = seed + index, step

    def __call__(self, env, seed):
        expert, calls = demos.expert_policy(env, seed), [0]

        def policy(td):
            calls[0] += 1
            if seed == self.seed and calls[0] > self.step:
                raise RuntimeError("simulated crash mid-episode")
            return expert(td)

        return policy


def collect(out, episodes, **kw):
    kw = {**ENV, "workers": 0, "only_success": False, "progress": False, **kw}
    return collect_demos(out, kw.pop("env_id"), episodes, **kw)


def visible(root):
    return sorted(p.name for p in (root / "episodes").iterdir() if not p.name.startswith("."))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, cached_env):
    # a live env keeps the renderer up, so the envs collect_demos builds and closes start in ~1 s
    cached_env("PickCube-v1", "two_view", 32)
    root = tmp_path_factory.mktemp("demos") / "ds"
    summary = collect(root, 2)
    return root, summary


def test_collect_and_reload_match_env_specs(dataset, cached_env):
    root, summary = dataset
    assert summary["written"] == 2 and summary["steps"] == 8
    ds = DemoDataset(root)
    assert len(ds) == 2 and ds.indices == [0, 1] and ds.num_steps == 8
    env = cached_env("PickCube-v1", "two_view", 32)
    ep = ds.episode(0)
    assert ep.batch_size == (4,)
    for key, spec in env.observation_spec.items(True, True):
        if key == ("task", "instruction"):
            assert ep.get(key).tolist()[0].startswith("A simple task")
            continue
        assert ep.get(key).dtype == spec.dtype, key
        assert ep.get(key).shape[1:] == spec.shape[1:], key  # spec [1, ...], episode [T, ...]
    assert ep["action"].shape == (4, 7) and ep["next", "reward"].shape == (4, 1)
    assert ep["step"].tolist() == [0, 1, 2, 3] and ep["episode_id"].tolist() == [0] * 4
    assert ep["next", "truncated"][-1].item() and not ep["next", "done"][:-1].any()
    assert ds.final_observation(0)["obs", "depth"].shape == (2, 32, 32)
    meta = ds.metas[1]
    assert meta["seed"] == 1 and meta["cameras"] == "two_view" and meta["image_size"] == [32, 32]
    assert {"gm_rl", "torch", "mani_skill"} <= set(meta["versions"]) and meta["length"] == 4
    assert json.loads((root / "dataset.json").read_text())["config"]["env_id"] == "PickCube-v1"


def test_first_step_round_trips_the_env_observation(dataset, cached_env):
    """Same seed -> same reset: the stored step 0 equals the env's observation (depth within 1 mm)."""
    env = cached_env("PickCube-v1", "two_view", 32)
    env.set_seed(1)
    obs = env.reset()[0]
    step0 = DemoDataset(dataset[0]).episode(1)[0]
    assert (step0["obs", "depth"] - obs["obs", "depth"]).abs().max() <= 1e-3 + 1e-6
    assert torch.equal(step0["obs", "rgb"], obs["obs", "rgb"])
    assert torch.equal(step0["privileged", "segmentation"], obs["privileged", "segmentation"])
    assert torch.equal(step0["obs", "segmentation"], obs["obs", "segmentation"])


def test_depth_codec():
    depth = torch.tensor([0.0, 0.0004, 0.5, 1.2345, 70.0, float("inf"), float("nan")])
    td = demos.decode(demos.encode(TensorDict({"depth": depth}, []), {"depth": "depth_mm_uint16"}), {"depth": "depth_mm_uint16"})
    back = td["depth"]
    assert back.dtype == torch.float32
    assert (back[:4] - depth[:4]).abs().max() <= 5e-4 + 1e-6
    assert back[4] == pytest.approx(65.535) and back[5] == 0 and back[6] == 0  # far clamped, no hit -> 0


def test_slices_and_replay_buffer_shapes(dataset):
    ds = DemoDataset(dataset[0])
    g = torch.Generator().manual_seed(0)
    batch = ds.sample_slices(3, 2, generator=g)
    assert batch.batch_size == (3, 2) and batch["mask"].all()
    assert batch["obs", "rgb"].shape == (3, 2, 2, 32, 32, 3) and batch["obs", "depth"].dtype == torch.float32
    assert ((batch["step"][:, 1] - batch["step"][:, 0]) == 1).all()
    padded = ds.sample_slices(2, 6, generator=g)  # longer than the 4-step episodes: padded and masked
    assert padded["mask"].sum(-1).tolist() == [4, 4] and padded["step"][:, -1].tolist() == [3, 3]
    assert len(padded["task", "instruction"].tolist()[0]) == 6
    rb = ds.as_replay_buffer(batch_size=3, seq_len=2)
    sample = rb.sample()
    assert sample.batch_size == (3, 2) and sample["obs", "segmentation"].dtype == torch.int64
    assert (sample["episode_id"][:, 0] == sample["episode_id"][:, 1]).all() and sample["mask"].all()


def test_kill_leaves_no_partial_episode_and_rerun_completes_the_rest(tmp_path, monkeypatch):
    root, kw = tmp_path / "ds", dict(max_episode_steps=3)
    with pytest.raises(RuntimeError, match="simulated crash"):
        collect(root, 3, policy_factory=FailAt(index=1, step=2), **kw)
    assert visible(root) == ["000000"]
    first = (root / "episodes/000000/meta.json").read_text()

    # a kill between writing the files and the rename: the temp dir stays, invisible
    def killed(tmp, final_dir):
        raise KeyboardInterrupt

    monkeypatch.setattr(demos, "_commit", killed)
    with pytest.raises(KeyboardInterrupt):
        collect(root, 3, **kw)
    monkeypatch.undo()
    assert visible(root) == ["000000"] and list((root / "episodes").glob(".tmp-000001-*"))
    assert len(DemoDataset(root)) == 1

    summary = collect(root, 3, **kw)
    assert summary["written"] == 2 and summary["skipped_existing"] == 1
    ds = DemoDataset(root)
    assert ds.indices == [0, 1, 2] and not list((root / "episodes").glob(".tmp-*"))
    assert (root / "episodes/000000/meta.json").read_text() == first  # untouched, not rewritten
    assert [m["seed"] for m in ds.metas] == [0, 1, 2] and ds.num_steps == 9
    assert collect(root, 3, **kw)["attempted"] == 0
    with pytest.raises(ValueError, match="different config"):
        collect(root, 3, cameras="single", **kw)
    # a task or expert revision change (what a seed's episode asks for or records) refuses to resume,
    # and a dataset from before revisions were recorded counts as revision 1
    info = json.loads((root / "dataset.json").read_text())
    assert info["config"]["revision"] == demos.revisions(info["config"]["env_id"])
    monkeypatch.setattr(demos, "revisions", lambda env_id: {"task": 99, "expert": 1})
    with pytest.raises(ValueError, match="revision"):
        collect(root, 3, **kw)
    del info["config"]["revision"]
    (root / "dataset.json").write_text(json.dumps(info))
    monkeypatch.setattr(demos, "revisions", lambda env_id: {"task": 1, "expert": 1})
    assert collect(root, 3, **kw)["attempted"] == 0


def test_corrupted_file_is_detected(dataset, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(dataset[0], root)
    rgb = root / "episodes/000001/steps/obs/rgb.memmap"
    data = bytearray(rgb.read_bytes())
    data[100] ^= 0xFF
    rgb.write_bytes(bytes(data))
    ds = DemoDataset(root)
    ds.episode(0)  # the intact episode still loads
    with pytest.raises(CorruptEpisodeError, match=r"steps/obs/rgb\.memmap is corrupted"):
        ds.episode(1)
    (root / "episodes/000000/steps/action.memmap").unlink()
    with pytest.raises(CorruptEpisodeError, match=r"action\.memmap is missing"):
        DemoDataset(root).episode(0)


def test_filter_by_num_subtasks(cached_env, tmp_path):
    env = cached_env("PickCube-v1", "two_view", 32)
    root = tmp_path / "curriculum"
    env.set_seed(0)
    steps, final, strings, codecs = demos.record_episode(env, random_policy(env, 0), max_steps=3)
    for index, k in enumerate([2, 5, 10, 5]):
        demos.write_episode(root, index, steps, final, strings, codecs, dict(num_subtasks=k))
    ds = DemoDataset(root)
    assert ds.episodes() == [0, 1, 2, 3] and ds.episodes(5) == [1, 3] and ds.episodes([2, 10]) == [0, 2]
    batch = ds.sample_slices(8, 2, num_subtasks=5, generator=torch.Generator().manual_seed(0))
    assert set(batch["episode_id"].flatten().tolist()) <= {1, 3}
    assert set(ds.as_replay_buffer(4, 2, num_subtasks=10).sample()["episode_id"].flatten().tolist()) == {2}
    with pytest.raises(ValueError, match="no episodes"):
        ds.sample_slices(1, 2, num_subtasks=7)
    assert [demos.schedule([2, 5, 10], i) for i in range(5)] == [2, 5, 10, 2, 5]


def test_only_success_records_failures_and_does_not_retry(tmp_path):
    root = tmp_path / "ds"
    kw = dict(only_success=True, policy_factory=random_policy, max_episode_steps=2)
    summary = collect(root, 2, **kw)
    assert summary["written"] == 0 and summary["unsuccessful"] == [0, 1]
    assert visible(root) == ["000000.failed.json", "000001.failed.json"] and len(DemoDataset(root)) == 0
    assert collect(root, 2, **kw)["attempted"] == 0


@pytest.mark.slow
def test_spawned_workers(tmp_path):
    """The recipe's default path: 2 spawned workers, each with its own env (~1-2 min here)."""
    root = tmp_path / "ds"
    summary = collect(root, 3, workers=2, policy_factory=random_policy)
    assert summary["written"] == 3 and DemoDataset(root).indices == [0, 1, 2]


def test_worker_exits_when_its_parent_is_killed(tmp_path):
    """SIGKILL of the collecting process must not leave an orphan worker collecting on its own."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import psutil

    code = (f"from gm_rl.data import collect_demos, random_policy; collect_demos({str(tmp_path / 'ds')!r}, "
            "'PickCube-v1', 500, workers=1, policy_factory=random_policy, only_success=False, "
            "max_episode_steps=3, cameras='single', image_size=16, progress=False)")
    parent = subprocess.Popen([sys.executable, "-c", code], env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (tmp_path / "ds" / "episodes").exists():
            time.sleep(0.5)  # the worker has started collecting
        workers = psutil.Process(parent.pid).children(recursive=True)
        assert workers, "no worker process was spawned"
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    gone, alive = psutil.wait_procs(workers, timeout=20)
    for p in alive:
        p.kill()
    assert not [p for p in alive if "spawn_main" in " ".join(p.cmdline())]

"""Faults in worker processes: a demo-collection worker or an evaluation collector worker that is
killed mid-run is restarted and the run completes (real simulator, real SIGKILLs).

Each test spawns fresh worker processes (~8 s of CPU each to import torch, torchrl and ManiSkill, ~13 s more
to start the renderer when cameras are on), and pays that again for every restart.
"""
import os
import signal
import threading
import time

import psutil
import pytest
import torch
from tensordict import TensorDictBase

from gm_rl.data import DemoDataset, collect_demos, demos, random_policy

pytestmark = pytest.mark.sim

CHEAP = dict(cameras="none", image_size=16, max_episode_steps=3, only_success=False, progress=False)


def spawned_workers():
    """This process's multiprocessing-spawn children (the resource tracker excluded)."""
    out = []
    for child in psutil.Process().children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in cmd:
            out.append(child)
    return out


class Killer(threading.Thread):
    """SIGKILL, once, the first spawned worker for which ``ready(pid)`` holds; ``victim`` is its pid."""

    def __init__(self, ready, timeout=300.0):
        super().__init__(daemon=True)
        self.ready, self.timeout, self.victim = ready, timeout, None

    def run(self):
        deadline = time.time() + self.timeout
        while time.time() < deadline and self.victim is None:
            for proc in spawned_workers():
                if self.ready(proc.pid):
                    os.kill(proc.pid, signal.SIGKILL)
                    self.victim = proc.pid
                    return
            time.sleep(0.02)


def stalled_writing(root):
    """``ready`` for ``Killer``: the worker stalls mid-write (``StallWritingAt``: its
    ``.tmp-<index>-<pid>-stalled`` dir exists), so it is mid-run with at least that index still to report."""
    return lambda pid: any((root / "episodes").glob(f".tmp-*-{pid}-stalled"))


class StallWritingAt:
    """Policy factory whose worker, once per collection, stalls in the state a kill mid-write leaves:
    at seed index ``index`` it makes its ``.tmp-<index>-<pid>-*`` dir and sleeps until killed.

    A real 3-step episode without cameras is written in a few milliseconds, too short a window for a
    polling killer to hit reliably (CI missed it once on a fast machine), so the killer waits for
    this stall instead (``stalled_writing``); the ``marker`` file keeps the restarted worker from
    stalling again at the same index.
    """

    def __init__(self, root, index, seed=0):
        self.root, self.index, self.seed = root, index, seed + index
        self.marker = root.parent / "stalled-once"

    def __call__(self, env, seed):
        if seed == self.seed and not self.marker.exists():
            self.marker.write_text(str(os.getpid()))
            tmp = demos.episodes_dir(self.root) / f".tmp-{demos.episode_name(self.index)}-{os.getpid()}-stalled"
            tmp.mkdir(parents=True)
            (tmp / "strings.json").write_text("{")  # half-written
            time.sleep(120)  # the killer's poll finds it within ~0.1 s
        return random_policy(env, seed)


def test_killed_demo_worker_is_restarted_and_collection_completes(tmp_path, caplog):
    root = tmp_path / "ds"
    killer = Killer(stalled_writing(root))
    killer.start()
    summary = collect_demos(root, "PickCube-v1", 12, workers=2, policy_factory=StallWritingAt(root, 5), **CHEAP)
    killer.join(timeout=1)
    assert killer.victim is not None, "no worker was killed"
    assert not psutil.pid_exists(killer.victim) or psutil.Process(killer.victim).status() == psutil.STATUS_ZOMBIE
    assert any("restarting it" in r.getMessage() and str(killer.victim) in r.getMessage() for r in caplog.records)
    # every index reported exactly once (attempted counts reports), all on disk, nothing half-written left
    assert summary["attempted"] == 12 and summary["written"] == 12
    ds = DemoDataset(root)
    assert ds.indices == list(range(12)) and ds.num_steps == 12 * 3
    for i in range(len(ds)):
        assert ds.episode(i)["episode_id"].unique().tolist() == [ds.indices[i]]  # checksums verified too
    assert not list((root / "episodes").glob(".tmp-*"))
    assert not spawned_workers()


class KillSelfAt:
    """Policy factory whose worker process SIGKILLs itself when it starts seed index ``index``."""

    def __init__(self, index, seed=0):
        self.seed = seed + index

    def __call__(self, env, seed):
        if seed == self.seed:
            os.kill(os.getpid(), signal.SIGKILL)
        return random_policy(env, seed)


def test_demo_worker_that_keeps_dying_raises_naming_the_indices(tmp_path, caplog):
    root = tmp_path / "ds"
    with pytest.raises(demos.WorkerCrashError, match=r"SIGKILL \(exit code -9\), with 2 seed indices \[1, 2\]"):
        collect_demos(root, "PickCube-v1", 3, workers=1, policy_factory=KillSelfAt(1), max_restarts=1, **CHEAP)
    assert sum("restarting it (restart 1 of 1)" in r.getMessage() for r in caplog.records) == 1
    assert DemoDataset(root).indices == [0]  # what was collected before the fault stays
    assert not spawned_workers()


class RaiseAt(KillSelfAt):
    """Policy factory that raises a Python exception at seed index ``index`` (a bug, not a fault)."""

    def __call__(self, env, seed):
        if seed == self.seed:
            raise ValueError("a bug in the policy factory")
        return random_policy(env, seed)


def test_python_exception_in_a_demo_worker_is_raised_not_restarted(tmp_path, caplog):
    with pytest.raises(RuntimeError, match="(?s)collection worker failed.*ValueError: a bug in the policy factory"):
        collect_demos(tmp_path / "ds", "PickCube-v1", 2, workers=1, policy_factory=RaiseAt(1), **CHEAP)
    assert not [r for r in caplog.records if "restarting" in r.getMessage()]
    assert not spawned_workers()


# ---------------------------------------------------------------------------- evaluation
class RandomActions:
    """A stateless picklable policy: uniform actions in [-1, 1] (the workers import this module)."""

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        return td.set("action", torch.rand(*td.batch_size, 7) * 2 - 1)


def kill_after_first_counted_episode(monkeypatch):
    """A started ``Killer`` that SIGKILLs one evaluation worker as soon as ``evaluate`` has counted
    its first whole episode (``_record`` runs in this process, once per finished episode)."""
    from gm_rl import evaluation

    counted, record = threading.Event(), evaluation._record

    def record_and_signal(step, length):
        counted.set()
        return record(step, length)

    monkeypatch.setattr(evaluation, "_record", record_and_signal)
    killer = Killer(lambda pid: counted.is_set())
    killer.start()
    return killer


def tiny_config():
    from gm_rl.config import get_config

    return get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128, "policy.horizon": 4})


def test_killed_eval_worker_is_replaced_and_only_whole_episodes_count(monkeypatch, caplog):
    """2 workers, no cameras: both finish their first 4-step episode in the same batch, then one is
    killed; the episodes in progress are dropped and one new worker (seed stream 2) runs the third."""
    from gm_rl import evaluation

    factory = evaluation.eval_env_factory("PickCube-v1", tiny_config(), num_subtasks=1, cameras="none", image_size=16,
                                          seed=700, steps_per_subtask=4)
    killer = kill_after_first_counted_episode(monkeypatch)
    out = evaluation.evaluate(RandomActions(), factory, 3, workers=2, frames_per_batch=4, progress=False)
    killer.join(timeout=1)
    assert killer.victim is not None, "no worker was killed"
    assert out["restarts"] == 1 and len(out["episodes"]) == 3
    assert [(e["stream"], e["stream_episode"], e["length"]) for e in out["episodes"]] == [(0, 0, 4), (1, 0, 4), (2, 0, 4)]
    assert any("rebuilding the collector" in r.getMessage() and "SIGKILL" in r.getMessage() for r in caplog.records)
    assert not spawned_workers()  # the worker that survived the kill was stopped, not orphaned


class RaiseAtStep(RandomActions):
    """Raises a Python exception at the env's third step (a bug in the policy, not a fault)."""

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if int(td.get("step_count").max()) >= 2:
            raise ValueError("a bug in the policy")
        return super().__call__(td)


def test_python_exception_in_an_eval_worker_is_raised_not_restarted(caplog):
    from gm_rl import evaluation

    factory = evaluation.eval_env_factory("PickCube-v1", tiny_config(), num_subtasks=1, cameras="none", image_size=16,
                                          seed=700, steps_per_subtask=4)
    with pytest.raises(evaluation.EvalWorkerCrashError, match=r"Python exception: worker 0 \(exit code 1\)"):
        evaluation.evaluate(RaiseAtStep(), factory, 1, workers=1, frames_per_batch=4, progress=False)
    assert not [r for r in caplog.records if "rebuilding" in r.getMessage()]
    assert not spawned_workers()


@pytest.mark.slow
def test_killed_eval_worker_with_the_policy_on_rendered_views(monkeypatch, caplog):
    """The same with the untrained GaussMemory policy on a rendered camera (~65 s of CPU here: two
    workers each start the renderer and unpickle the policy): the memory trace covers exactly the
    steps of the two counted episodes."""
    from gm_rl import evaluation
    from gm_rl.policy import make_policy

    cfg = tiny_config()
    policy = make_policy(cfg).eval()
    factory = evaluation.eval_env_factory("PickCube-v1", cfg, num_subtasks=1, cameras="single", image_size=32, seed=500,
                                          steps_per_subtask=4)
    killer = kill_after_first_counted_episode(monkeypatch)
    out = evaluation.evaluate(policy, factory, 2, workers=1, frames_per_batch=2, progress=False)
    killer.join(timeout=1)
    assert killer.victim is not None, "no worker was killed"
    assert out["restarts"] == 1 and len(out["episodes"]) == 2
    # one whole episode from the first worker (seed 500), one from its replacement (seed 501)
    assert [(e["stream"], e["stream_episode"], e["length"]) for e in out["episodes"]] == [(0, 0, 4), (1, 0, 4)]
    assert out["trace"]["episode"] == [0] * 4 + [1] * 4 and len(out["trace"]["memory_size"]) == 8
    assert any("rebuilding the collector" in r.getMessage() and "SIGKILL" in r.getMessage() for r in caplog.records)
    assert not spawned_workers()

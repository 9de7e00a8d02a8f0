"""Evaluate a policy on a task with TorchRL collectors: success rate over N episodes and the
memory's behaviour (size, inserts, prunes, mean eta) per step.

In this process (default, ``workers=0``): one ``Collector``; the env is seeded once (``seed``), and
torch's global generator with the same seed (restored afterwards), so the sequence of evaluation
episodes is fixed by the seed; use seeds away from the demonstrations'
(``collect_demos`` uses 0..N-1). Episodes end at success, failure or ``steps_per_subtask *
num_subtasks`` steps. The memory is dropped from collected batches (``postproc``) so rollouts do not
store the Gaussians of every frame.

In worker processes (``workers=N``): a ``MultiSyncCollector`` runs one env per worker, and a worker
that dies (killed by a signal, a segfault in the simulator) is replaced; see ``evaluate``.
"""
from __future__ import annotations

import logging
import math
import signal
import threading

import torch
from tqdm import tqdm

log = logging.getLogger(__name__)


class EvalWorkerCrashError(RuntimeError):
    """Evaluation worker processes kept dying past ``max_restarts``, or one died of a Python exception."""


def eval_env_factory(env_id: str, config, *, num_subtasks: int, cameras: str, image_size: int, seed: int,
                     steps_per_subtask: int = 60):
    """A picklable zero-argument env constructor for the collector (``.seed``: its env's seed)."""
    # the whole config: its policy.memory_type says which memory the env carries (Gaussian or 2D tokens)
    return _EnvFactory(env_id, config, num_subtasks, cameras, image_size, seed, steps_per_subtask)


class _EnvFactory:
    def __init__(self, env_id, memory, num_subtasks, cameras, image_size, seed, steps_per_subtask):
        self.args = (env_id, memory, num_subtasks, cameras, image_size, seed, steps_per_subtask)

    @property
    def seed(self) -> int:
        return self.args[5]

    def __call__(self):
        from gm_rl.envs import make_env

        env_id, memory, k, cameras, size, seed, per = self.args
        kwargs = {"num_subtasks": k} if env_id.startswith("GM-") else {}
        return make_env(env_id, cameras=cameras, image_size=size, seed=seed, memory=memory,
                        max_episode_steps=per * k, **kwargs)


class _Reseeded:
    """``factory()`` whose env is seeded with ``seed`` (its first reset, and later ones through the
    env's own generator) in a worker process, which also seeds that process's torch generator, so a
    stochastic policy's noise (the diffusion head's) is reproducible and differs between workers."""

    def __init__(self, factory, seed: int):
        self.factory, self.seed = factory, seed

    def __call__(self):
        torch.manual_seed(self.seed)
        env = self.factory()
        env.set_seed(self.seed)
        return env


def _drop_memory(td):
    return td.exclude("memory", ("next", "memory"), ("uma", "match"), ("live",), ("objects",), ("policy", "z_2d"))


class _RecordThenDrop:
    """Collector ``postproc``: hand the batch [T] (memory included) to ``recorder``, then drop the memory."""

    def __init__(self, recorder):
        self.recorder = recorder

    def __call__(self, td):
        self.recorder(td.reshape(-1))
        return _drop_memory(td)


def _trace_row(step) -> dict | None:
    """Memory statistics of one step [] (None for a policy without memory)."""
    if ("uma", "eta") not in step.keys(True):
        return None
    return dict(memory_size=int(step.get(("uma", "memory_size")).sum()), eta=float(step.get(("uma", "eta")).mean()),
                inserted=int(step.get(("uma", "inserted")).sum()), pruned=int(step.get(("uma", "pruned")).sum()))


def _record(step, length: int) -> dict:
    """The evaluation record of the episode whose last step is ``step`` []. ``policy_subtask``: the
    policy's own tau at the end (``SubtaskTracker``; None without one). Below ``subtasks_done`` its
    completion head missed an event, above it the head fired early."""
    keys = step.keys(True)
    return dict(
        success=bool(step.get(("next", "success")).any()),
        length=length,
        subtasks_done=int(step.get(("next", "task", "subtask")).max()) if ("next", "task", "subtask") in keys else None,
        policy_subtask=int(step.get(("next", "policy", "subtask")).max()) if ("next", "policy", "subtask") in keys else None,
    )


@torch.no_grad()
def evaluate(policy, env_factory, episodes: int, *, frames_per_batch: int = 64, progress: bool = True,
             workers: int = 0, max_restarts: int = 3, seed: int | None = None, recorder=None) -> dict:
    """Run ``episodes`` full episodes; returns success rate, per-episode records and step traces.

    Returns ``dict(success_rate=float, episodes=[{success, length, subtasks_done, policy_subtask}, ...] (``episodes``
    of them), trace={memory_size, eta, inserted, pruned, episode: one entry per step of the counted
    episodes})``, ``trace["episode"]`` indexing ``episodes``.

    ``workers=0`` (default) steps the env built by ``env_factory`` in this process. ``workers=N`` runs
    ``N`` envs in worker processes (a ``MultiSyncCollector``); each record then also names its
    ``stream`` and its position in it (``stream_episode``), and the result counts ``restarts``.
    Seeds: stream ``s`` is ``env_factory()`` re-seeded with ``seed + s`` (``seed`` defaults to the
    factory's ``.seed``, else 0), and worker ``w`` of the ``g``-th collector runs stream
    ``g * N + w``. Episodes are counted round-robin over the streams (episode ``j`` of worker ``w`` is
    number ``j * N + w``), not in the order they finish, so short (often successful) episodes are not
    favoured, and without a crash the result depends only on ``(seed, N, episodes)``, not on timing or
    ``frames_per_batch``. When a worker dies (a signal, a segfault), every episode in progress is
    discarded (only complete episodes count), the collector is rebuilt on the next ``N`` streams
    (new seeds, so no counted episode is replayed), and it runs the episodes still missing, at most
    ``max_restarts`` times; which episodes count then depends on when the crash came. A worker that
    exits with a positive code (a Python exception; its traceback is on stderr) raises
    ``EvalWorkerCrashError`` at once, as the same exception would in this process, and one that fails
    to start (torchrl re-raises its exception) is not restarted either.

    ``recorder`` (``workers=0`` only): called with every collected batch, flattened to [T] steps in
    collection order, *before* the memory is dropped from it, for analyses that need the memory of
    every step (``gm_rl.memory_analysis.EpisodeRecorder``). The collector reuses its buffers: copy
    what you keep. It also sees the steps collected past the last counted episode.
    """
    if recorder is not None and workers > 0:
        raise ValueError("evaluate(recorder=...) runs in this process only (workers=0)")
    if workers > 0:
        return _evaluate_in_workers(policy, env_factory, episodes, workers=workers, frames_per_batch=frames_per_batch,
                                    progress=progress, max_restarts=max_restarts, seed=seed)
    # torch's global generator drives the frozen encoder's pixel sampling and any policy noise: seed
    # it as a worker seeds its stream (``_Reseeded``), inside fork_rng so the caller's state survives
    with torch.random.fork_rng():
        torch.manual_seed(_base_seed(env_factory, seed))
        return _evaluate_here(policy, env_factory, episodes, frames_per_batch=frames_per_batch, progress=progress,
                              recorder=recorder)


def _base_seed(env_factory, seed: int | None) -> int:
    return int(seed if seed is not None else getattr(env_factory, "seed", 0) or 0)


def _evaluate_here(policy, env_factory, episodes: int, *, frames_per_batch: int, progress: bool, recorder) -> dict:
    from torchrl.collectors import Collector

    postproc = _drop_memory if recorder is None else _RecordThenDrop(recorder)
    collector = Collector(env_factory, policy, frames_per_batch=frames_per_batch, total_frames=-1,
                          postproc=postproc, auto_register_policy_transforms=False)
    records, trace = [], {"memory_size": [], "eta": [], "inserted": [], "pruned": [], "episode": []}
    length = 0
    bar = tqdm(total=episodes, desc="evaluating", disable=not progress)
    try:
        for batch in collector:
            batch = batch.reshape(-1)
            for i in range(batch.shape[0]):
                step = batch[i]
                length += 1
                row = _trace_row(step)
                if row is not None:
                    for key, value in row.items():
                        trace[key].append(value)
                    trace["episode"].append(len(records))
                if bool(step.get(("next", "done")).any()):
                    records.append(_record(step, length))
                    length = 0
                    bar.update(1)
                    _show_success(bar, records)
                    if len(records) >= episodes:
                        break
            if len(records) >= episodes:
                break
    finally:
        bar.close()
        collector.shutdown()
    rate = sum(r["success"] for r in records) / max(len(records), 1)
    return dict(success_rate=rate, episodes=records, trace=trace)


# ---------------------------------------------------------------------------- worker processes
def _exit_code(proc):
    """``proc``'s exit code, None while it runs or once torchrl has closed it (it was alive then)."""
    try:
        return proc.exitcode
    except ValueError:  # "process object is closed"
        return None


def _describe(codes: dict) -> str:
    parts = []
    for worker, code in sorted(codes.items()):
        try:
            why = f"signal {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
        except ValueError:
            why = f"signal {-code}"
        parts.append(f"worker {worker} ({why})")
    return ", ".join(parts)


class _WorkerGuard(threading.Thread):
    """Watches the worker processes of a collector from a thread; at the first death it SIGKILLs the
    others. torchrl 0.15 notices a dead worker itself within ~1 s while it waits on its queue, but not
    in every wait (its start-up waits on each worker's pipe in turn, and a weight sync can wait on
    pipes too); once every worker is dead every such pipe reads EOF, so no wait outlives the crash."""

    def __init__(self, period: float = 0.5):
        super().__init__(daemon=True, name="eval-worker-guard")
        self.period, self.collector, self.first = period, None, {}
        self._stopped = threading.Event()

    def procs(self) -> list:
        return list(getattr(self.collector, "procs", None) or ())

    def dead(self) -> dict:
        """Worker index -> exit code of the workers known dead: those the guard saw die first, then
        any found dead now (the others torchrl or the guard stopped after the first death)."""
        now = {i: c for i, p in enumerate(self.procs()) if (c := _exit_code(p)) is not None}
        return {**now, **self.first}

    def run(self):
        while not self._stopped.wait(self.period):
            dead = {i: c for i, p in enumerate(self.procs()) if (c := _exit_code(p)) is not None}
            if dead:
                self.first = dead
                _kill(self.procs())
                return

    def stop(self):
        self._stopped.set()
        if self.is_alive():
            self.join()


def _kill(procs) -> None:
    for proc in procs:
        try:
            if proc.is_alive():
                proc.kill()
            proc.join(timeout=5)
        except (ValueError, OSError):  # closed by torchrl, or already reaped
            pass


def _guarded_collector_class():
    from torchrl.collectors import MultiSyncCollector

    class GuardedMultiSyncCollector(MultiSyncCollector):
        """A ``MultiSyncCollector`` whose workers ``guard`` watches from the moment they start (the
        guard keeps the collector, so the processes stay reachable if the constructor raises)."""

        def __init__(self, *args, guard: _WorkerGuard, **kwargs):
            guard.collector = self
            guard.start()
            super().__init__(*args, **kwargs)

    return GuardedMultiSyncCollector


class _Crash(Exception):
    """Worker processes of a collector were killed by signals (``dead``: worker index -> exit code)."""

    def __init__(self, dead: dict):
        super().__init__(_describe(dead))
        self.dead = dead


def _show_success(bar, records: list) -> None:
    """The running success count on the progress bar, so a long evaluation's log says how it is going
    (and what was reached if it is cut)."""
    bar.set_postfix(success=f"{sum(bool(r['success']) for r in records)}/{len(records)}")


def _run_collector(policy, factories: list, need: int, generation: int, first_stream: int, accepted: list, bar,
                   frames_per_batch: int) -> None:
    """Collect with one env per factory until row ``r`` of the batches (worker ``r``, stream
    ``first_stream + r`` when each worker steps one env) has finished its quota of
    ``len(range(r, need, rows))`` episodes; append each counted episode to ``accepted`` as it
    completes, so that what was counted survives a crash. Raises ``_Crash`` if a worker dies."""
    n = len(factories)
    guard = _WorkerGuard()
    collector = None
    rows = quota = None
    try:
        collector = _guarded_collector_class()(
            factories, policy, frames_per_batch=n * math.ceil(frames_per_batch / n), total_frames=-1,
            postproc=_drop_memory, auto_register_policy_transforms=False, cat_results="stack", guard=guard)
        for batch in collector:
            batch = batch.reshape(-1, batch.shape[-1])  # [streams, time]: worker (x env batch) by step
            if quota is None:
                rows = batch.shape[0]
                quota = [len(range(r, need, rows)) for r in range(rows)]
                state = [dict(length=0, trace=[], count=0) for _ in range(rows)]
            for t in range(batch.shape[1]):
                for r in range(rows):
                    step, st = batch[r, t], state[r]
                    st["length"] += 1
                    row = _trace_row(step)
                    if row is not None:
                        st["trace"].append(row)
                    if bool(step.get(("next", "done")).any()):
                        if st["count"] < quota[r]:
                            record = dict(_record(step, st["length"]), stream=first_stream + r,
                                          stream_episode=st["count"])
                            accepted.append(((generation, st["count"] * rows + r), record, st["trace"]))
                            bar.update(1)
                            _show_success(bar, [item[1] for item in accepted])
                        st.update(length=0, trace=[], count=st["count"] + 1)
            if all(s["count"] >= q for s, q in zip(state, quota)):
                return
    except Exception as err:
        dead = guard.dead()
        if any(code > 0 for code in dead.values()):
            raise EvalWorkerCrashError(
                f"evaluation worker died of a Python exception: {_describe(dead)} (its traceback is on stderr "
                "above); not restarted, a restart would raise it again") from err
        if not any(code < 0 for code in dead.values()):
            raise  # no worker was killed: a bug here, or a worker's failed start-up that torchrl re-raises
        raise _Crash(dead) from err
    finally:
        guard.stop()
        if collector is not None:
            collector.shutdown(timeout=10, raise_on_error=False)
        _kill(guard.procs())


def _evaluate_in_workers(policy, env_factory, episodes: int, *, workers: int, frames_per_batch: int, progress: bool,
                         max_restarts: int, seed: int | None) -> dict:
    base = _base_seed(env_factory, seed)
    accepted, restarts, generation = [], 0, 0
    threads = torch.get_num_threads()  # torchrl lowers this process's threads while its workers run
    bar = tqdm(total=episodes, desc=f"evaluating ({workers} workers)", disable=not progress)
    try:
        while len(accepted) < episodes:
            need = episodes - len(accepted)
            n = min(workers, need)  # no worker for a stream that would have nothing to count
            factories = [_Reseeded(env_factory, base + generation * workers + w) for w in range(n)]
            try:
                _run_collector(policy, factories, need, generation, generation * workers, accepted, bar, frames_per_batch)
            except _Crash as crash:
                if restarts >= max_restarts:
                    raise EvalWorkerCrashError(
                        f"evaluation workers died {restarts + 1} times, last: {crash}; {len(accepted)} of {episodes} "
                        f"episodes were done (max_restarts={max_restarts})") from crash.__cause__
                restarts += 1
                log.warning("evaluation worker died: %s; %d of %d episodes done, episodes in progress discarded; "
                            "rebuilding the collector on new seeds (restart %d of %d)",
                            crash, len(accepted), episodes, restarts, max_restarts)
            generation += 1
    finally:
        bar.close()
        torch.set_num_threads(threads)
    accepted.sort(key=lambda item: item[0])
    records, trace = [], {"memory_size": [], "eta": [], "inserted": [], "pruned": [], "episode": []}
    for _, record, rows in accepted[:episodes]:
        for row in rows:
            for key, value in row.items():
                trace[key].append(value)
            trace["episode"].append(len(records))
        records.append(record)
    rate = sum(r["success"] for r in records) / max(len(records), 1)
    return dict(success_rate=rate, episodes=records, trace=trace, restarts=restarts)

"""A long policy-in-the-loop run that checks the memory stays bounded (issue 7: bounded memory).

``soak(policy, env, steps, capacity)`` steps ``policy`` and ``env`` for ``steps`` steps across as
many episodes as fit (the env resets itself at ``done`` through ``step_and_maybe_reset``) and checks,
every step, the memory the next step will read, ``("memory", ...)`` after ``step_mdp``:

* live slots (``valid``, bool [B,N]) never exceed ``capacity``;
* no floating tensor of the memory holds NaN or inf, in any slot (free slots hold fixed values).

Every ``report_every`` steps it records the process RSS, the number of live Python objects and
the memory's size, so the caller can tell whether the process keeps growing. Used by
``benchmarks/soak.py`` (the 5,000-step run) and ``tests/test_soak.py`` (a short one).
"""
from __future__ import annotations

import gc
import time

import torch
from tensordict import TensorDictBase
from tqdm import tqdm


def rss_mib() -> float:
    """Resident set size of this process in MiB (``VmRSS`` of /proc/self/status, else psutil)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def nonfinite_keys(memory: TensorDictBase) -> list:
    """Keys of the floating leaves of ``memory`` that hold a NaN or inf anywhere."""
    bad = []
    for key, value in memory.items(include_nested=True, leaves_only=True):
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad.append(key)
    return bad


def _get(td: TensorDictBase, key, default=0) -> int:
    return int(td.get(key).sum()) if key in td.keys(True, True) else default


@torch.no_grad()
def soak(policy, env, steps: int, capacity: int, *, report_every: int = 100, progress: bool = True,
         stop_on_failure: bool = False) -> dict:
    """Run ``policy`` in ``env`` for ``steps`` steps; returns the checks and the series.

    Returns a dict with
        ``steps``, ``episodes`` (completed), ``seconds``, ``max_size`` (most live slots seen),
        ``cap_exceeded`` / ``nan_steps``: steps at which a check failed (lists of ints, empty = pass),
        ``nan_keys``: the offending memory keys the first time non-finite values were seen,
        ``inserts`` / ``prunes`` / ``writes``: totals over the run (``("uma", ...)`` of the policy),
        ``series``: per report step lists ``step``, ``rss_mib``, ``objects`` (gc-tracked objects),
        ``size`` (live slots at that step, summed over the batch), ``window_max`` (most live slots of
        one env since the previous report), ``episodes``.
    """
    series = {"step": [], "rss_mib": [], "objects": [], "size": [], "window_max": [], "episodes": []}
    window = [0]  # most live slots (one env) since the last report
    out = dict(steps=0, episodes=0, max_size=0, cap_exceeded=[], nan_steps=[], nan_keys=[],
               inserts=0, prunes=0, writes=0)

    def check(td, step):
        memory = td.get("memory")
        size = memory.get("valid").sum(-1)  # [B] live slots per env
        out["max_size"] = max(out["max_size"], int(size.max()))
        window[0] = max(window[0], int(size.max()))
        if bool((size > capacity).any()):
            out["cap_exceeded"].append(step)
        bad = nonfinite_keys(memory)
        if bad:
            out["nan_steps"].append(step)
            out["nan_keys"] = out["nan_keys"] or [str(k) for k in bad]
        return int(size.sum())

    def record(step, size):
        gc.collect()  # count what is really alive, not what is waiting for the collector
        series["step"].append(step)
        series["rss_mib"].append(rss_mib())
        series["objects"].append(len(gc.get_objects()))
        series["size"].append(size)
        series["window_max"].append(window[0])
        series["episodes"].append(out["episodes"])
        window[0] = 0

    td = env.reset()
    record(0, check(td, 0))
    start = time.perf_counter()
    bar = tqdm(total=steps, desc="soak", disable=not progress, mininterval=5)
    for step in range(1, steps + 1):
        td = policy(td)
        out["inserts"] += _get(td, ("uma", "inserted"))
        out["prunes"] += _get(td, ("uma", "pruned"))
        out["writes"] += _get(td, ("uma", "written"))
        stepped, td = env.step_and_maybe_reset(td)
        # ``stepped`` holds this transition (and, as "next", the memory the policy wrote);
        # ``td`` is the root of the next step: that memory, or an empty one after a reset.
        out["episodes"] += int(stepped.get(("next", "done")).sum())
        check(stepped.get("next"), step)
        size = check(td, step)
        del stepped  # keep only one step's tensordicts alive
        if step % report_every == 0 or step == steps:
            record(step, size)
            bar.set_postfix(rss=f"{series['rss_mib'][-1]:.0f}MiB", size=size, eps=out["episodes"])
        bar.update(1)
        if stop_on_failure and (out["cap_exceeded"] or out["nan_steps"]):
            break
    bar.close()
    out.update(steps=step, seconds=time.perf_counter() - start, series=series)
    return out

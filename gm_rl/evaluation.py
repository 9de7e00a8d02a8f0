"""Evaluate a policy on a task with a TorchRL ``Collector``: success rate over N episodes and the
memory's behaviour (size, inserts, prunes, mean eta) per step.

The env is seeded once (``seed``), so the sequence of evaluation episodes is fixed by the seed;
use seeds away from the demonstrations' (``collect_demos`` uses 0..N-1). Episodes end at success,
failure or ``steps_per_subtask * num_subtasks`` steps. The memory is dropped from collected batches
(``postproc``) so rollouts do not store the Gaussians of every frame.
"""
from __future__ import annotations

import torch
from tqdm import tqdm


def eval_env_factory(env_id: str, config, *, num_subtasks: int, cameras: str, image_size: int, seed: int,
                     steps_per_subtask: int = 60):
    """A picklable zero-argument env constructor for the collector."""
    return _EnvFactory(env_id, config.memory, num_subtasks, cameras, image_size, seed, steps_per_subtask)


class _EnvFactory:
    def __init__(self, env_id, memory, num_subtasks, cameras, image_size, seed, steps_per_subtask):
        self.args = (env_id, memory, num_subtasks, cameras, image_size, seed, steps_per_subtask)

    def __call__(self):
        from gm_rl.envs import make_env

        env_id, memory, k, cameras, size, seed, per = self.args
        kwargs = {"num_subtasks": k} if env_id.startswith("GM-") else {}
        return make_env(env_id, cameras=cameras, image_size=size, seed=seed, memory=memory,
                        max_episode_steps=per * k, **kwargs)


def _drop_memory(td):
    return td.exclude("memory", ("next", "memory"), ("uma", "match"), ("live",), ("objects",), ("policy", "z_2d"))


@torch.no_grad()
def evaluate(policy, env_factory, episodes: int, *, frames_per_batch: int = 64, progress: bool = True) -> dict:
    """Run ``episodes`` full episodes; returns success rate, per-episode records and step traces."""
    from torchrl.collectors import Collector

    collector = Collector(env_factory, policy, frames_per_batch=frames_per_batch, total_frames=-1,
                          postproc=_drop_memory, auto_register_policy_transforms=False)
    records, trace = [], {"memory_size": [], "eta": [], "inserted": [], "pruned": [], "episode": []}
    length = 0
    bar = tqdm(total=episodes, desc="evaluating", disable=not progress)
    try:
        for batch in collector:
            batch = batch.reshape(-1)
            for i in range(batch.shape[0]):
                step = batch[i]
                length += 1
                if ("uma", "eta") in step.keys(True):
                    trace["memory_size"].append(int(step.get(("uma", "memory_size")).sum()))
                    trace["eta"].append(float(step.get(("uma", "eta")).mean()))
                    trace["inserted"].append(int(step.get(("uma", "inserted")).sum()))
                    trace["pruned"].append(int(step.get(("uma", "pruned")).sum()))
                    trace["episode"].append(len(records))
                if bool(step.get(("next", "done")).any()):
                    records.append(dict(
                        success=bool(step.get(("next", "success")).any()),
                        length=length,
                        subtasks_done=int(step.get(("next", "task", "subtask")).max()) if ("next", "task", "subtask") in step.keys(True) else None,
                    ))
                    length = 0
                    bar.update(1)
                    if len(records) >= episodes:
                        break
            if len(records) >= episodes:
                break
    finally:
        bar.close()
        collector.shutdown()
    rate = sum(r["success"] for r in records) / max(len(records), 1)
    return dict(success_rate=rate, episodes=records, trace=trace)


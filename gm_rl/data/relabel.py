"""Relabel recorded episodes with the current scripted expert (offline, from privileged state).

Demonstrations and DAgger rounds store every privileged input the experts read (``privileged/*``
at each step, before the action), so a changed expert can label old states without re-running the
simulator. The states stay those the *recording* policy visited; only the BC target changes. The
first relabelling keeps the executed action under ``EXECUTED`` (DAgger rounds already have it).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from gm_rl.data.demos import EXECUTED


@torch.no_grad()
def relabel_actions(episode: TensorDictBase, expert) -> TensorDictBase:
    """``episode`` [T] with ``"action"`` [T, 7] replaced by ``expert``'s action at every step (in place).

    ``expert``: a ``ScriptedExpert`` (``in_keys`` under ``privileged``). Raises ``KeyError`` naming the
    privileged keys the episode lacks."""
    missing = [k for k in expert.in_keys if k not in episode.keys(True, True)]
    if missing:
        raise KeyError(f"cannot relabel: the episode lacks the expert's inputs {missing}")
    if EXECUTED not in episode.keys():
        episode.set(EXECUTED, episode.get("action").clone())
    labels = expert(episode.select(*expert.in_keys).clone()).get("action")
    episode.set("action", labels.to(episode.get("action").dtype))
    return episode


def expert_for(dataset):
    """The current scripted expert of a ``DemoDataset``'s task (its episodes' recorded env id)."""
    from gm_rl.envs.experts import EXPERTS

    env_ids = {m["env_id"] for m in dataset.metas}
    if len(env_ids) != 1 or next(iter(env_ids)) not in EXPERTS:
        raise KeyError(f"cannot relabel {dataset}: its episodes' env ids are {sorted(env_ids)}; experts exist for {sorted(EXPERTS)}")
    return EXPERTS[env_ids.pop()]()

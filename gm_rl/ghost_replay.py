"""The ghost bank every cached demonstration step's memory holds, for ``TargetPointer(ghosts=True)``.

Why: the issue-5 chain trains the pointers on shuffled single steps with an empty memory
(``SequenceBC.single_step``), and an empty memory has no ghost bank, so a put-back's goal (the
cube's original place, ``gm_rl.memory.ghosts``) would have no candidate to be labelled on. The
bank depends on nothing learned under ``MemoryConfig.write_rule="geometric"`` (the write carves
and inserts by depth and colour), so it can be replayed once from the cached encoder outputs,
exactly as sequence-mode training writes it (teacher-forced tau, a write every
``PolicyConfig.write_every`` steps and at each recorded completion event), and stored per step.

``replay_ghosts`` adds to each cached episode [T]:

- ``"ghost"``: the bank of the memory read at step t (before its write), [T,G] with the keys of
  ``gm_rl.memory.state`` (mean [T,G,3] metres world, color, count, t_created, t_retired,
  object_id), whose ``valid`` [T,G] is the candidate mask (``target_head.ghost_candidates``);
- ``"goal_slot"`` relabelled over the candidates (tokens, then ghosts): a label >= N_o is a ghost.

``SequenceBC`` puts that bank into the empty memory of its single steps; in an empty memory every
valid entry counts as vanished, so the pointer sees exactly the candidates recorded here.
"""
from __future__ import annotations

import torch
from tqdm import tqdm

from gm_rl.memory.ops import where_batch
from gm_rl.modules.gaussian_memory import GaussianMemory
from gm_rl.modules.memory_commit import write_due
from gm_rl.modules.target_head import TargetPointer, ghost_candidates, goal_slot
from gm_rl.policy import find_module

GEOMETRIC_KEYS = tuple(("obs", k) for k in ("depth", "rgb", "intrinsics", "cam2world"))  # the write's carving reads them
GOAL_KEYS = (("privileged", "goal_pos"), ("privileged", "is_grasped"))  # what the relabel reads (cache_episode keeps them)


def check_ghost_config(cfg) -> None:
    """Raise where ``cfg`` (a ``Config``) cannot replay a ghost bank without a learned write."""
    if cfg.memory.ghost_capacity < 1:
        raise ValueError("replay_ghosts needs memory.ghost_capacity > 0 (PolicyConfig.pointer_ghosts points at the bank), "
                         f"got {cfg.memory.ghost_capacity}")
    if cfg.memory.write_rule != "geometric":
        raise ValueError("replay_ghosts replays the memory's write once, before training: that holds only for "
                         f"memory.write_rule='geometric' (nothing learned), got {cfg.memory.write_rule!r}")


def ghost_goal_slot(episode, ghost, num_tokens: int, radius: float = 0.1) -> torch.Tensor:
    """``goal_slot`` over tokens and ghosts: episode [T] (cached, with ``GOAL_KEYS`` and
    ``target_slot``), ghost [T,G] (``valid``: the candidates) -> [T] int64 in [-1, N_o + G)."""
    centroid = torch.cat([episode.get(("objects", "centroid")), ghost.get("mean").to(episode.get(("objects", "centroid")).dtype)], 1)
    mask = torch.cat([episode.get(("objects", "mask")).bool(), ghost.get("valid").bool()], 1)
    slot = episode.get("target_slot").reshape(-1)
    held = episode.get(("privileged", "is_grasped")).reshape(-1).bool()
    goal = episode.get(("privileged", "goal_pos")).float().to(centroid.dtype)
    exclude = torch.where(held & (slot < num_tokens), slot, torch.full_like(slot, -1))
    return goal_slot(centroid, mask, goal, exclude, radius)


@torch.no_grad()
def replay_ghosts(episodes: list, policy, batch: int = 16, progress: bool = True) -> dict:
    """Write ``"ghost"`` [T,G] and the relabelled ``"goal_slot"`` [T] into each cached episode [T]
    of ``episodes`` (``bc.cache_episode``'s output, in place), ``batch`` episodes replayed at once.
    Returns {"steps", "ghost_goals", "token_goals"}: how many steps there were and how many have
    their goal labelled on a ghost / on a token (printed with ``progress``)."""
    cfg = policy.config
    check_ghost_config(cfg)
    memory_module = find_module(policy, GaussianMemory)
    radius = find_module(policy, TargetPointer).ghost_radius
    n_o = cfg.encoder.max_objects
    for e in episodes:
        missing = [k for k in (*GOAL_KEYS, "target_slot") if k not in e.keys(True, True)]
        if missing:
            raise KeyError(f"replay_ghosts: a cached episode lacks {missing} (bc.cache_episode keeps them for pointer_ghosts)")
    from gm_rl.bc import collate  # (gm_rl.bc calls this module)

    inputs = ["live", ("objects", "mask"), *GEOMETRIC_KEYS, ("task", "subtask"), ("task", "subtask_done")]
    counts = dict(steps=0, ghost_goals=0, token_goals=0)
    chunks = range(0, len(episodes), batch)
    for start in tqdm(list(chunks), desc="replaying ghost banks", disable=not progress):
        group = episodes[start:start + batch]
        padded = collate([e.select(*inputs) for e in group])  # [b, T], "mask": the steps that exist
        memory = memory_module.initial_state(len(group))
        records = []
        for t in range(padded.shape[1]):
            td = padded[:, t].clone(False)
            alive = td.get("mask").reshape(-1).bool()
            records.append(_record(memory, radius))
            step = torch.full((len(group),), t, dtype=torch.int64)
            write = write_due(step, td.get(("task", "subtask_done")).reshape(-1).bool(), cfg.policy.write_every)
            write = write & alive & bool(cfg.policy.memory)
            # teacher-forced tau, as SequenceBC.forward_step; the read is skipped (the geometric write ignores it)
            written, _ = memory_module.geometric_write(td, memory, step, td.get(("task", "subtask")).reshape(-1).long(), write)
            memory = where_batch(write, written, memory)
        bank = torch.stack(records, 1)  # [b, T, G]
        for i, e in enumerate(group):
            ghost = bank[i, :e.shape[0]]
            e.set("ghost", ghost)
            e.set("goal_slot", ghost_goal_slot(e, ghost, n_o))
            label = e.get("goal_slot")
            counts["steps"] += e.shape[0]
            counts["ghost_goals"] += int((label >= n_o).sum())
            counts["token_goals"] += int(((label >= 0) & (label < n_o)).sum())
    if progress:
        print(f"ghost banks: {counts['ghost_goals']} of {counts['steps']} steps have their goal on a ghost, "
              f"{counts['token_goals']} on a token")
    return counts


def _record(memory, radius: float):
    """The ghost bank of ``memory`` [B] with ``valid`` := ``ghost_candidates``' mask."""
    bank = memory.get("ghost").clone()
    bank.set("valid", ghost_candidates(memory, radius)[-1])
    return bank


def with_ghosts(memory, batch):
    """An empty memory [B] given the cached bank ``batch["ghost"]`` [B,G] (``replay_ghosts``), or as is
    where the batch has none."""
    if "ghost" not in batch.keys():
        return memory
    memory.set("ghost", batch.get("ghost").to(memory.device))
    return memory

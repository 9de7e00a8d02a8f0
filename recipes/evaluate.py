"""Evaluate a trained BC checkpoint on a task with a TorchRL Collector.

    bash scripts/gm python recipes/evaluate.py runs/bc_curriculum/default/checkpoint.pt \
        --env-id GM-HiddenBin-v1 --num-subtasks 3 --episodes 100

The policy is rebuilt from the config stored in the checkpoint (``make_policy``) and its weights
are loaded after the checksum is verified. Results go to ``--out`` (default: next to the
checkpoint, ``eval_<env>_<k>.json``, with the ``--set`` overrides appended, e.g.
``eval_GM-HiddenBin-v1_2_policy.memory=False.json``, so a memory-off evaluation never overwrites
the memory-on one, and ``_seed<s>`` after ``<k>`` for a ``--seed`` other than the default 10000)
and are printed as a table row.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path

SEED = 10_000  # the evaluation seeds of docs/RESULTS.md; a result file names any other


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--env-id", default="GM-HiddenBin-v1")
    p.add_argument("--num-subtasks", type=int, default=3)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=SEED, help="evaluation seed (demonstrations use 0..N-1)")
    p.add_argument("--steps-per-subtask", type=int, default=60)
    p.add_argument("--cameras", default=None, help="default: the rig the checkpoint was trained with")
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--workers", type=int, default=0, help="envs in worker processes (0: this process)")
    p.add_argument("--out", default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config override at evaluation, e.g. --set policy.subtask_source=env")
    return p.parse_args(argv)


def default_out(checkpoint: str, env_id: str, num_subtasks: int, overrides, seed: int = SEED) -> Path:
    """``eval_<env>_<k>[_seed<s>][_<override>...].json`` beside ``checkpoint`` (the seed only where it is
    not the default, so the default's files keep their names; unsafe filename characters -> ``-``)."""
    parts = [f"eval_{env_id}_{num_subtasks}"] + ([f"seed{seed}"] if seed != SEED else [])
    parts += [re.sub(r"[^A-Za-z0-9._=-]", "-", o) for o in overrides]
    return Path(checkpoint).parent / ("_".join(parts) + ".json")


def outcome_counts(episodes: list, step_limit: int) -> dict:
    """How the episodes ended, from their records: succeeded, failed early (a failure condition ended
    the episode before the step limit, e.g. the wrong lid touched) or timed out, and the failures
    per sub-task they ended in (``subtasks_done``, the 0-based index of the sub-task under way)."""
    failed = [e for e in episodes if not e["success"]]
    where = {}
    for e in failed:
        where[e.get("subtasks_done")] = where.get(e.get("subtasks_done"), 0) + 1
    return {"succeeded": len(episodes) - len(failed),
            "failed early": sum(e["length"] < step_limit for e in failed),
            "timed out": sum(e["length"] >= step_limit for e in failed),
            "failures by sub-task": {str(k): n for k, n in sorted(where.items(), key=lambda kv: (kv[0] is None, kv[0] or 0))}}


def main(argv=None):
    args = parse_args(argv)
    import torch

    from gm_rl.evaluation import eval_env_factory, evaluate
    from gm_rl.policy import load_policy

    policy, cfg, state = load_policy(args.checkpoint, args.overrides)
    trained = state.get("args", {})
    cameras = args.cameras or trained.get("cameras", "three_view")
    size = args.image_size or trained.get("image_size", 64)
    torch.manual_seed(args.seed)
    factory = eval_env_factory(args.env_id, cfg, num_subtasks=args.num_subtasks, cameras=cameras, image_size=size,
                               seed=args.seed, steps_per_subtask=args.steps_per_subtask)
    start = time.time()
    out = evaluate(policy, factory, args.episodes, workers=args.workers)
    out.update(checkpoint=str(args.checkpoint), iteration=state.get("iteration"), env_id=args.env_id,
               num_subtasks=args.num_subtasks, seed=args.seed, minutes=(time.time() - start) / 60,
               memory=cfg.policy.memory, overrides=args.overrides,
               outcomes=outcome_counts(out["episodes"], args.steps_per_subtask * args.num_subtasks))
    path = Path(args.out) if args.out else default_out(args.checkpoint, args.env_id, args.num_subtasks, args.overrides, args.seed)
    tmp = path.with_name(f".{path.name}.tmp")  # atomic: a killed run leaves no half-written result
    tmp.write_text(json.dumps(out, indent=1))
    os.replace(tmp, path)
    print(f"| {args.env_id} | {args.num_subtasks} | memory {'on' if cfg.policy.memory else 'off'} | "
          f"{100 * out['success_rate']:.0f}% | {len(out['episodes'])} episodes | iteration {out['iteration']} |")
    print("outcomes:", json.dumps(out["outcomes"]))
    print(f"written {path}")
    return out


if __name__ == "__main__":
    main()

"""Collect scripted-expert demonstrations into a resumable on-disk dataset (CleanRL style).

    bash scripts/gm python recipes/collect_demos.py --env-id GM-Sequence-v1 --episodes 300 \
        --num-subtasks 2,5,10 --out data/demos/gm_sequence

Seed index i uses seed ``--seed + i`` and sub-task count ``--num-subtasks[i % len]``; rerunning the
same command after a kill writes only the missing episodes. Format: ``gm_rl/data/demos.py``.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="GM-Sequence-v1", help="any env id with a registered expert")
    p.add_argument("--episodes", type=int, default=100, help="seed indices 0..N-1 to attempt")
    p.add_argument("--num-subtasks", default=None,
                   help="one int, or a comma list cycled over episodes (curriculum, e.g. 2,5,10); default: task default")
    p.add_argument("--cameras", default="three_view", help="camera rig: single | two_view | three_view")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--workers", type=int, default=2, help="spawned worker processes (0 = in this process)")
    p.add_argument("--seed", type=int, default=0, help="base seed: episode i uses seed + i")
    p.add_argument("--out", default="data/demos/default")
    p.add_argument("--only-success", action=argparse.BooleanOptionalAction, default=True,
                   help="keep only successful episodes (failures are recorded and not retried)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the task's step limit")
    p.add_argument("--policy", choices=["expert", "random"], default="expert",
                   help="expert = make_expert(env); random = uniform actions (smoke runs, bytes/step)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def parse_num_subtasks(text):
    if text is None:
        return None
    values = [int(v) for v in str(text).split(",") if v.strip()]
    return values[0] if len(values) == 1 else values


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch import; workers inherit it
    import gm_rl.envs  # noqa: F401  (registers GM- tasks and experts)
    from gm_rl.data import DemoDataset, collect_demos, expert_policy, random_policy

    summary = collect_demos(
        args.out, args.env_id, args.episodes, num_subtasks=parse_num_subtasks(args.num_subtasks),
        cameras=args.cameras, image_size=args.image_size, workers=args.workers, seed=args.seed,
        only_success=args.only_success, max_episode_steps=args.max_episode_steps,
        policy_factory=expert_policy if args.policy == "expert" else random_policy, progress=not args.no_progress,
    )
    ds = DemoDataset(args.out, verify=False)
    print(f"dataset      {Path(args.out).resolve()}  ({len(ds)} episodes, {ds.num_steps} steps in total)")
    print(f"this run     attempted {summary['attempted']}, written {summary['written']}, "
          f"already settled {summary['skipped_existing']}, unsuccessful {len(summary['unsuccessful'])} "
          f"{summary['unsuccessful'][:10]}{' (recorded, not retried)' if args.only_success else ' (kept)'}")
    print(f"success rate {summary['success_rate']:.1%}   steps written {summary['steps']}")
    print(f"bytes/step   {summary['bytes_per_step'] / 1e3:.1f} KB this run, {ds.bytes_per_step / 1e3:.1f} KB dataset "
          f"({args.cameras} {args.image_size}x{args.image_size})")
    print(f"wall time    {summary['wall_s']:.1f} s")
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()

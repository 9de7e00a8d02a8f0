"""Success table of the scripted experts: every GM- family at several horizons, seeded episodes.

    python recipes/expert_success.py                                   # 100 episodes x {2,5,10} x 3 families
    python recipes/expert_success.py --episodes 20 --env-ids GM-PutBack-v1 --num-subtasks 2 5

Episodes run state-only (``cameras="none"``: the experts read privileged state, not pixels) in
parallel worker processes; episode i of a cell uses seed ``--seed + i``. Prints a markdown table
and writes it (with the command) to ``--out``.
"""
import argparse
import multiprocessing as mp
import os
import sys
import time

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--env-ids", nargs="+", default=["GM-HiddenBin-v1", "GM-PutBack-v1", "GM-Sequence-v1"])
parser.add_argument("--num-subtasks", nargs="+", type=int, default=[2, 5, 10])
parser.add_argument("--episodes", type=int, default=100)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--workers", type=int, default=2)
parser.add_argument("--out", default="docs/EXPERT_SUCCESS.md")


def run_cell(job):
    """(env_id, num_subtasks, seeds) -> list of (seed, success, steps)."""
    env_id, k, seeds = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from gm_rl.envs import make_env, make_expert

    env = make_env(env_id, cameras="none", num_subtasks=k)
    expert = make_expert(env)
    results = []
    for seed in seeds:
        env.set_seed(seed)
        with torch.no_grad():
            r = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
        results.append((seed, bool(r["next", "success"][..., -1, :].all()), int(r.shape[-1])))
    env.close()
    return env_id, k, results


def main(args):
    from tqdm import tqdm

    jobs = []
    for env_id in args.env_ids:
        for k in args.num_subtasks:
            seeds = list(range(args.seed, args.seed + args.episodes))
            chunk = max(1, len(seeds) // (2 * args.workers))
            jobs += [(env_id, k, seeds[i : i + chunk]) for i in range(0, len(seeds), chunk)]
    table = {}
    start = time.time()
    with mp.get_context("spawn").Pool(args.workers) as pool, tqdm(total=len(args.env_ids) * len(args.num_subtasks) * args.episodes, desc="expert episodes") as bar:
        for env_id, k, results in pool.imap_unordered(run_cell, jobs):
            table.setdefault((env_id, k), []).extend(results)
            bar.update(len(results))
    lines = [
        f"Expert success over {args.episodes} seeded episodes per cell (seeds {args.seed}..{args.seed + args.episodes - 1}), state-only.",
        "",
        "| env | " + " | ".join(f"{k} sub-tasks" for k in args.num_subtasks) + " |",
        "|---|" + "---|" * len(args.num_subtasks),
    ]
    for env_id in args.env_ids:
        cells = []
        for k in args.num_subtasks:
            res = table[(env_id, k)]
            rate = sum(s for _, s, _ in res) / len(res)
            steps = sum(n for _, _, n in res) / len(res)
            cells.append(f"{100 * rate:.0f}% (mean {steps:.0f} steps)")
        lines.append(f"| {env_id} | " + " | ".join(cells) + " |")
    failures = {key: [s for s, ok, _ in res if not ok] for key, res in table.items()}
    lines += ["", "Failed seeds: " + ", ".join(f"{e} k={k}: {sorted(f)[:10]}" for (e, k), f in sorted(failures.items()) if f) if any(failures.values()) else "", ""]
    lines += [f"Command: `python recipes/expert_success.py {' '.join(sys.argv[1:])}` ({time.time() - start:.0f} s on this machine)."]
    text = "\n".join(lines) + "\n"
    print(text)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".tmp", "w") as f:
        f.write(text)
    os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main(parser.parse_args())

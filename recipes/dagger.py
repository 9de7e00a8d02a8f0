"""DAgger rounds on a BC checkpoint: roll the policy out, relabel with the scripted expert, retrain.

    bash scripts/gm python recipes/dagger.py --init runs/bc_curriculum/hb_tgt/checkpoint.pt \
        --run-name hb_dagger --rounds 2 --episodes-per-round 24 --pretrain-iterations 600

Round r, top to bottom (each part resumable; a finished part is never redone):
(1) roll out the round's policy (round 0: ``--init``; then the previous round's checkpoint) on
    ``--episodes-per-round`` fresh layouts, executing the expert's action with probability
    beta_r = ``--beta`` x ``--beta-decay``^r and the policy's otherwise, and store every visited state
    with the expert's label (``gm_rl.data.dagger``) in ``<data-dir>/<run-name>/round_<r>``; seeds
    ``--dagger-seed + 1000 r + i`` are disjoint from the demonstrations' (0..) and evaluation's (10000..);
(2) train ``recipes/bc_curriculum.py`` run ``<run-name>_r<r>`` from the round's policy on the
    demonstrations plus every round collected so far (DAgger's aggregation), and ``--extra-data``'s
    rounds of earlier runs;
(3) after the last round, that recipe evaluates the final policy (``--eval-episodes``).
Everything the training recipe takes passes through after ``--`` (e.g. ``-- --set policy.memory=False``);
its ``--set`` overrides also apply to the learner in the rollouts.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass
from pathlib import Path


# ---- config -------------------------------------------------------------------------------
@dataclass
class Args:
    init: str = "runs/bc_curriculum/default/checkpoint.pt"  # BC checkpoint of round 0's rollouts
    run_name: str = "dagger"
    env_id: str = "GM-HiddenBin-v1"
    rounds: int = 2
    episodes_per_round: int = 24
    num_subtasks: str = "2,3"  # cycled over a round's rollouts
    steps_per_subtask: int = 50  # rollout step limit = this x the largest sub-task count
    beta: float = 0.5  # round 0's probability of executing the expert's action at a step
    beta_decay: float = 0.5
    dagger_seed: int = 20_000
    workers: int = 1
    data_dir: str = "data/dagger"
    demo_dir: str = "data/demos"
    demos: int = 240
    demo_subtasks: str = "2,3,3,4,5"
    extra_data: str = ""  # comma list of earlier DAgger rounds (other runs') aggregated with this run's
    pretrain_iterations: int = 600  # per round: single-step iterations on demos + rollouts
    iterations: int = 0  # per round: sequence-mode iterations
    eval_episodes: int = 20  # after the last round (0: none)
    eval_subtasks: str = "3"
    out: str = "runs/bc_curriculum"


def parse_args(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, value in asdict(Args()).items():
        p.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    return Args(**vars(p.parse_args(argv))), passthrough


def learner_overrides(passthrough: list) -> list:
    """The ``--profile``'s and ``--set`` values among the training recipe's flags, in the order the
    recipe applies them: the rollouts' learner gets them too, so it acts as the policy it is trained
    as (e.g. ``policy.residual=False``)."""
    from gm_rl.profiles import profile_overrides

    flags = list(zip(passthrough[:-1], passthrough[1:]))
    profile = [profile_overrides(value) for flag, value in flags if flag == "--profile"]
    return (profile[-1] if profile else []) + [value for flag, value in flags if flag == "--set"]


def run_finished(run: Path, total: int) -> bool:
    """Whether training run ``run`` has reached ``total`` iterations (its metrics.csv, written with
    each checkpoint)."""
    metrics = run / "metrics.csv"
    return metrics.exists() and len(metrics.read_text().strip().splitlines()) - 1 >= total


def main(argv=None):
    args, passthrough = parse_args(argv)
    sys.path.insert(0, str(Path(__file__).parent))
    import bc_curriculum

    from gm_rl.data.dagger import collect_dagger

    ks = [int(k) for k in args.num_subtasks.split(",")]
    policy_ckpt, rounds = args.init, []
    earlier = [r for r in args.extra_data.split(",") if r]
    if "--extra-data" in passthrough:
        raise ValueError("pass earlier rounds as dagger.py's own --extra-data (before --): after -- it would replace this run's rounds")
    for r in range(args.rounds):
        beta = args.beta * args.beta_decay ** r
        root = Path(args.data_dir) / args.run_name / f"round_{r}"
        print(f"round {r}: rollouts of {policy_ckpt} with beta {beta:.3f} -> {root}")
        collect_dagger(root, args.env_id, policy_ckpt, args.episodes_per_round, beta=beta, num_subtasks=ks,
                       seed=args.dagger_seed + 1000 * r, max_episode_steps=args.steps_per_subtask * max(ks), workers=args.workers,
                       overrides=learner_overrides(passthrough))
        rounds.append(str(root))
        run_name = f"{args.run_name}_r{r}"
        last = r == args.rounds - 1
        if not last and run_finished(Path(args.out) / run_name, args.pretrain_iterations + args.iterations):
            print(f"round {r}: {run_name} already trained")  # (a rerun with more --rounds skips re-caching it)
            policy_ckpt = str(Path(args.out) / run_name / "checkpoint.pt")
            continue
        bc_curriculum.main([
            "--run-name", run_name, "--env-ids", args.env_id, "--no-collect", "--demo-dir", args.demo_dir,
            "--demos", str(args.demos), "--demo-subtasks", args.demo_subtasks, "--extra-data", ",".join(earlier + rounds),
            "--init-from", policy_ckpt, "--pretrain-iterations", str(args.pretrain_iterations),
            "--iterations", str(args.iterations), "--ckpt-every", "100", "--out", args.out,
            "--eval-episodes", str(args.eval_episodes if last else 0), "--eval-subtasks", args.eval_subtasks,
            "--steps-per-subtask", str(args.steps_per_subtask), *passthrough,
        ])
        policy_ckpt = str(Path(args.out) / run_name / "checkpoint.pt")
    print(f"final policy: {policy_ckpt}")
    return policy_ckpt


if __name__ == "__main__":
    main()

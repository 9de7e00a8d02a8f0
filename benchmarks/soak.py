"""Bounded memory over time: a long soak on the real simulator with the policy in the loop.

    bash scripts/gm python benchmarks/soak.py                              # 5,000 steps, untrained tiny policy
    bash scripts/gm python benchmarks/soak.py --checkpoint runs/bc_curriculum/hb_full/checkpoint.pt \
        --plot runs/soak.png

Steps ``make_policy(cfg)`` and ``make_env(..., memory=cfg)`` for ``--steps`` steps across many
episodes (reset at done) and checks every step that the memory's live slots never exceed
``memory.capacity`` and that no floating memory tensor holds NaN/inf (``gm_rl.soak``). Every
``--report-every`` steps it records the process RSS and the memory size, then prints a table and a
verdict: the two checks, RSS after warm-up (``--warmup`` steps), at the midpoint and at the end, and
the growth over the second half as a ratio end / midpoint measured in this one run. Exits 1 if a
check fails; the RSS ratio is reported, not asserted.
"""
import argparse
import json
import sys

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--steps", type=int, default=5000)
parser.add_argument("--env-id", default="GM-HiddenBin-v1")
parser.add_argument("--num-subtasks", type=int, default=2)
parser.add_argument("--steps-per-subtask", type=int, default=60, help="episode limit = this * num_subtasks")
parser.add_argument("--cameras", default="three_view")
parser.add_argument("--image-size", type=int, default=64)
parser.add_argument("--checkpoint", default=None, help="a recipe checkpoint.pt; default: an untrained policy")
parser.add_argument("--preset", default="tiny", help="config preset when no checkpoint is given")
parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="config override, e.g. --set memory.capacity=512")
parser.add_argument("--seed", type=int, default=20_000)
parser.add_argument("--report-every", type=int, default=100)
parser.add_argument("--warmup", type=int, default=100, help="the 'start' RSS is taken at this step")
parser.add_argument("--plot", default=None, help="write a PNG of RSS and memory size over steps here")
parser.add_argument("--json", default=None, help="write the results as JSON here")
parser.add_argument("--no-progress", action="store_true")
args = parser.parse_args()

import torch  # noqa: E402

from gm_rl.config import apply_overrides, config_from_dict, get_config  # noqa: E402
from gm_rl.envs import make_env  # noqa: E402
from gm_rl.policy import make_policy  # noqa: E402
from gm_rl.soak import rss_mib, soak  # noqa: E402


def build_config_and_policy():
    if args.checkpoint:
        from gm_rl.checkpoint import load_checkpoint

        state = load_checkpoint(args.checkpoint)
        cfg = apply_overrides(config_from_dict(state["config"]), args.overrides)
        policy = make_policy(cfg)
        policy.load_state_dict(state["policy"])
        return cfg, policy, f"{args.checkpoint} (iteration {state.get('iteration')})"
    cfg = get_config(args.preset)
    if args.preset == "tiny":
        # the recipe's tiny CPU sizes (recipes/bc_curriculum.py recipe_config)
        cfg = cfg.replace(**{"memory.capacity": 1024, "encoder.live_gaussians": 512, "memory.visibility_aware": True})
    cfg = apply_overrides(cfg, args.overrides)
    return cfg, make_policy(cfg), f"untrained {args.preset}"


def at_step(series, step):
    """Index of the first report at or after ``step`` (the last one if none)."""
    for i, s in enumerate(series["step"]):
        if s >= step:
            return i
    return len(series["step"]) - 1


def plot(series, capacity, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(series["step"], series["rss_mib"], color="tab:blue")
    ax.set_xlabel("env step")
    ax.set_ylabel("process RSS (MiB)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(series["step"], series["window_max"], color="tab:orange", alpha=0.7, label="max since last report")
    ax2.plot(series["step"], series["size"], color="tab:orange", alpha=0.3, linestyle=":", label="at report step")
    ax2.axhline(capacity, color="tab:red", linestyle="--", label=f"cap {capacity}")
    ax2.set_ylabel("live memory slots", color="tab:orange")
    ax2.legend(loc="lower right")
    ax.set_title("soak: RSS and memory size")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main():
    torch.manual_seed(args.seed)
    print(f"RSS before building: {rss_mib():.0f} MiB")
    cfg, policy, source = build_config_and_policy()
    policy.eval()
    capacity = cfg.memory.capacity
    kwargs = {"num_subtasks": args.num_subtasks} if args.env_id.startswith("GM-") else {}
    env = make_env(args.env_id, cameras=args.cameras, image_size=args.image_size, seed=args.seed, memory=cfg,
                   max_episode_steps=args.steps_per_subtask * args.num_subtasks, **kwargs)
    print(f"policy: {source}; env {args.env_id} ({args.num_subtasks} sub-tasks, {args.cameras} {args.image_size}px); "
          f"cap {capacity}; {torch.get_num_threads()} torch threads")
    out = soak(policy, env, args.steps, capacity, report_every=args.report_every, progress=not args.no_progress)
    env.close()

    s = out["series"]
    print(f"\n{'step':>6} {'RSS MiB':>9} {'objects':>9} {'mem size':>9} {'max since':>9} {'episodes':>9}")
    for i in range(len(s["step"])):
        print(f"{s['step'][i]:>6} {s['rss_mib'][i]:9.1f} {s['objects'][i]:9d} {s['size'][i]:9d} "
              f"{s['window_max'][i]:9d} {s['episodes'][i]:9d}")
    i0, im, i1 = at_step(s, args.warmup), at_step(s, out["steps"] // 2), len(s["step"]) - 1
    rss0, rssm, rss1 = s["rss_mib"][i0], s["rss_mib"][im], s["rss_mib"][i1]
    cap_ok, nan_ok = not out["cap_exceeded"], not out["nan_steps"]
    print(f"\nsteps {out['steps']}, episodes completed {out['episodes']}, {out['seconds'] / out['steps']:.3f} s/step")
    print(f"memory: max live slots {out['max_size']} / cap {capacity}; inserts {out['inserts']}, "
          f"prunes {out['prunes']}, writes {out['writes']}")
    print(f"cap never exceeded: {'yes' if cap_ok else 'NO, at steps ' + str(out['cap_exceeded'][:10])}")
    print(f"NaN/inf never seen: {'yes' if nan_ok else 'NO, at steps ' + str(out['nan_steps'][:10]) + ' in ' + str(out['nan_keys'])}")
    print(f"RSS: start (step {s['step'][i0]}) {rss0:.1f} MiB, midpoint (step {s['step'][im]}) {rssm:.1f} MiB, "
          f"end (step {s['step'][i1]}) {rss1:.1f} MiB")
    print(f"RSS growth over the second half: end / midpoint = {rss1 / rssm:.3f} "
          f"(first half: midpoint / start = {rssm / rss0:.3f}); one run, not asserted")
    print(f"gc-tracked objects: start {s['objects'][i0]}, midpoint {s['objects'][im]}, end {s['objects'][i1]}")
    if args.plot:
        plot(s, capacity, args.plot)
        print(f"written {args.plot}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(args=vars(args), source=source, capacity=capacity, rss_start=rss0, rss_mid=rssm,
                           rss_end=rss1, **out), f, indent=1)
        print(f"written {args.json}")
    return 0 if cap_ok and nan_ok else 1


if __name__ == "__main__":
    sys.exit(main())

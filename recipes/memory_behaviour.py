"""The paper's "Emergent Memory Behavior" figures from real evaluation episodes of a trained checkpoint.

    bash scripts/gm python recipes/memory_behaviour.py runs/bc_curriculum/hb_step_full/checkpoint.pt \
        --env-id GM-HiddenBin-v1 --episodes 3 --num-subtasks 3 --out docs/

The checkpoint's policy acts (CPU simulator, ``gm_rl.evaluation.evaluate``, the same Collector loop
and seeds as ``recipes/evaluate.py``), with a ``GaussianLabeler`` added after its encoder so every
inserted memory Gaussian carries its ground-truth body (metrics only); ``evaluate``'s ``recorder``
hook keeps, per step, the gate eta of every memory slot with its label, the memory size, inserts,
prunes and position errors (``gm_rl.memory_analysis.EpisodeRecorder``). Writes to ``--out``:

- ``<prefix>_eta_distribution.png`` (a): eta of manipulated vs background Gaussians (every live slot
  at every step of every episode), means and their ratio (paper: ~0.74 vs ~0.06);
- ``<prefix>_eta_over_time.png`` (b): mean eta per body through episode ``--show-episode``;
- ``<prefix>_memory_size.png`` (c): live Gaussians, inserts and prunes per step of that episode;
- ``<prefix>_renders.png`` (d): at a few times of that episode, the front camera's rgb, the memory
  rendered from it, the eta heatmap (blue = preserve, red = update; linear as in the paper, and
  log-scaled over the episode's range) and the ground-truth body of each Gaussian;
- ``<prefix>.json``: the numbers (group statistics, ratio, per-episode values, position errors).

"Manipulated" (``gm_rl.memory_analysis``): a body that moved more than 2 cm in the episode or was
the current sub-task's target at some step. The gate is also reported on "matched" slots only
(match evidence w_k > ``--min-evidence``), the ones an observation token attended to that step.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--env-id", default="GM-HiddenBin-v1")
    p.add_argument("--num-subtasks", type=int, default=3)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=10_000, help="evaluation seed (demonstrations use 0..N-1)")
    p.add_argument("--steps-per-subtask", type=int, default=50)
    p.add_argument("--cameras", default=None, help="default: the rig the checkpoint was trained with")
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--show-episode", type=int, default=0, help="the episode of figures (b)-(d)")
    p.add_argument("--render-times", type=int, default=6, help="columns of figure (d)")
    p.add_argument("--render-scale", type=int, default=2, help="memory renders at this multiple of the image size")
    p.add_argument("--min-evidence", type=float, default=1e-3, help="w_k above which a slot counts as matched")
    p.add_argument("--out", default="docs")
    p.add_argument("--prefix", default=None, help="file name prefix (default: memory_behaviour_<env>)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config override at evaluation, e.g. --set policy.subtask_source=env")
    return p.parse_args(argv)


class _Prebuilt:
    """An env factory returning one env built here (so its body names can be read first)."""

    def __init__(self, env, seed: int):
        self.env, self.seed = env, seed

    def __call__(self):
        return self.env


def main(argv=None):
    args = parse_args(argv)
    import torch

    from gm_rl import memory_analysis as ma
    from gm_rl import plots
    from gm_rl.checkpoint import load_checkpoint
    from gm_rl.config import apply_overrides, config_from_dict
    from gm_rl.evaluation import eval_env_factory, evaluate
    from gm_rl.policy import make_policy

    state = load_checkpoint(args.checkpoint)
    cfg = apply_overrides(config_from_dict(state["config"]), args.overrides)
    if not cfg.memory.label:
        raise ValueError("memory_behaviour needs memory.label=True (ground-truth labels of memory Gaussians)")
    trained = state.get("args", {})
    cameras = args.cameras or trained.get("cameras", "three_view")
    size = args.image_size or trained.get("image_size", 64)
    torch.manual_seed(args.seed)
    policy = make_policy(cfg)
    weights = ma.load_policy_weights(policy, state["policy"])
    print(f"weights: loaded {weights['loaded']}; left at initialisation: {weights['fresh'] or 'none'}")
    policy = ma.with_labeler(policy)
    policy.eval()
    factory = eval_env_factory(args.env_id, cfg, num_subtasks=args.num_subtasks, cameras=cameras, image_size=size,
                               seed=args.seed, steps_per_subtask=args.steps_per_subtask)
    env = factory()
    names = ma.body_names(env)
    recorder = ma.EpisodeRecorder(len(names), render_episodes=(args.show_episode,))
    start = time.time()
    out = evaluate(policy, _Prebuilt(env, args.seed), args.episodes, recorder=recorder)
    minutes = (time.time() - start) / 60
    episodes = recorder.episodes[:len(out["episodes"])]
    print(f"{len(episodes)} episodes in {minutes:.1f} min, success {100 * out['success_rate']:.0f}%, "
          f"lengths {[e['eta'].shape[0] for e in episodes]}")

    # ---- numbers --------------------------------------------------------------------------
    groups = ma.episode_eta_groups(episodes)
    matched = ma.episode_eta_groups(episodes, min_evidence=args.min_evidence)
    stats = {g: ma.summarize(v) for g, v in groups.items()}
    stats_matched = {g: ma.summarize(v) for g, v in matched.items()}
    table, _ = ma.episode_error_tables(episodes)
    per_episode = []
    for i, ep in enumerate(episodes):
        manip = ma.manipulated_bodies(ep["object_pose"], ep.get("target_pose"))
        g = ma.eta_by_group(ep["eta"], ep["body"], manip, ep["valid"])
        live = ep["valid"].sum(-1).float()
        per_episode.append(dict(
            episode=i, length=int(ep["eta"].shape[0]), success=out["episodes"][i]["success"],
            subtasks_done=out["episodes"][i].get("subtasks_done"),
            manipulated_bodies=[names[k] for k in manip.nonzero().flatten().tolist()],
            eta_mean={k: ma.summarize(v)["mean"] for k, v in g.items()},
            eta_live_mean=float((ep["eta"] * ep["valid"]).sum() / ep["valid"].sum().clamp(min=1)),
            memory_size_mean=float(live.mean()), memory_size_max=int(live.max()),
            inserted=int(ep["inserted"].sum()), pruned=int(ep["pruned"].sum()),
            labels_in_memory={n: int(c) for n, c in zip(ma.per_object_columns(names),
                                                        _label_counts(ep, len(names)).tolist()) if c},
        ))
    ratio = ma.eta_ratio(groups)
    result = dict(
        checkpoint=str(args.checkpoint), iteration=state.get("iteration"), env_id=args.env_id,
        num_subtasks=args.num_subtasks, seed=args.seed, episodes=len(episodes), success_rate=out["success_rate"],
        minutes=minutes, cameras=cameras, image_size=size, overrides=args.overrides, weights=weights,
        body_names=names, eta=stats, eta_ratio_manipulated_over_background=ratio,
        eta_matched=dict(min_evidence=args.min_evidence, groups=stats_matched, ratio=ma.eta_ratio(matched)),
        position_error_cm=table, per_episode=per_episode, command=" ".join(["python", *sys.argv]),
    )

    # ---- figures --------------------------------------------------------------------------
    prefix = args.prefix or f"memory_behaviour_{args.env_id}"
    title = f"{args.env_id}, {args.num_subtasks} sub-tasks, {len(episodes)} evaluation episodes of {Path(args.checkpoint).parent.name}"
    figures = plots.behaviour_figures(
        episodes, names, out=args.out, prefix=prefix, title=title, capacity=cfg.memory.capacity, show=args.show_episode,
        render_times=args.render_times, scale=args.render_scale,
        note=f"success {100 * out['success_rate']:.0f}%; every live slot at every step")
    result.update(render_steps=figures["render_steps"], render_log_range=figures["render_log_range"],
                  figures=figures["paths"])
    json_path = os.path.join(args.out, f"{prefix}.json")
    Path(json_path).write_text(json.dumps(ma.json_ready(result), indent=1))
    m, b = stats["manipulated"]["mean"], stats["background"]["mean"]
    print(f"eta manipulated {m:.3g} (n={stats['manipulated']['n']}), background {b:.3g} (n={stats['background']['n']}), "
          f"ratio {ratio:.3g}; robot {stats['robot']['mean']:.3g} (n={stats['robot']['n']}), "
          f"static objects {stats['static_objects']['mean']:.3g} (n={stats['static_objects']['n']})")
    print(f"written {json_path} and {prefix}_*.png in {args.out}")
    try:
        env.close()
    except Exception:  # noqa: BLE001  the collector may have closed it
        pass
    return result


def _label_counts(ep: dict, num_bodies: int):
    """Gaussian-steps per column of ``per_object_columns`` (robot, background, bodies) in an episode."""
    import torch

    col = ep["body"].long().clamp(-1, num_bodies) + 1
    return torch.zeros(num_bodies + 2, dtype=torch.long).scatter_add_(0, col[ep["valid"]], torch.ones_like(col[ep["valid"]]))




if __name__ == "__main__":
    main()

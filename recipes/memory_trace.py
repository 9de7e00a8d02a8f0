"""Where one body's memory Gaussians go under a variant's write, step by step, on expert demonstrations.

    bash scripts/gm python recipes/memory_trace.py --checkpoint runs/s39/s39_tok/checkpoint.pt \
        --define learned="--set memory.write_rule=learned" --variants learned \
        --demo-dir data/demos/heldout_hb_k3_s60000 --episodes 8 --body cube --out runs/trace

The replay is ``recipes/memory_quality.py``'s (same variants, checkpoint loading and teacher-forced
completion events; the expert's recorded episode drives the scene, nothing is trained). Where
memory_quality reports how far a body's Gaussians are from it, this follows the Gaussians labelled
with one body (``--body``, default HiddenBin's cube, the body the lids hide) through every write
(``gm_rl.memory_analysis.body_slot_trace``):

- how many the memory holds, inserts, and loses: *pruned* (the existence rule froze them,
  ``write_prunes``) or *evicted* (overwritten by an insert into a full memory, which takes the
  slots of lowest existence);
- where their centroid is, against the body's true centre and against the TCP (a memory that drags
  the hidden cube with the gripper that left it shows a small distance to the TCP);
- their mean gate eta, match evidence w_k and existence;
- which body's observation token carries most of their matched mass: what the write pulls them
  towards;
- and, for the whole scene, the insertion head's calls against L_insert's labels (tokens whose surface
  the memory lacks inserted or missed, tokens it holds re-inserted or skipped).

Outputs in ``--out``: ``<prefix>.json`` (per variant, a summary over the steps after the body was
first seen, split into those no camera sees it and the rest; the per-step series of every episode),
``<prefix>.csv`` (one row per variant x episode x step) and ``<prefix>_<variant>.png`` (episode
``--show-episode``, occluded steps shaded). A body never seen in an episode's views contributes no
steps.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SERIES = ("held", "inserted", "lost_pruned", "lost_evicted", "to_body_cm", "to_tcp_cm", "eta", "evidence", "existence",
          "top_token_body", "top_token_share")
# the insertion head's calls (p_new > 0.5) against L_insert's labels (gm_rl.losses.insertion_labels), per write:
# tokens the memory lacks inserted / missed, tokens it holds inserted / skipped, those held tokens' Gaussians inserted,
# and how many labelled tokens the coverage test (c_j < 0.5, ops.token_coverage) would call as the labels do
INSERTION = ("new_inserted", "new_missed", "held_inserted", "held_skipped", "held_gaussians_inserted",
             "coverage_agrees")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", default="full", help="comma list of variant names (as memory_quality.py)")
    p.add_argument("--define", action="append", default=[], metavar='NAME="ARGS"',
                   help='a variant from bc_curriculum arguments, e.g. --define learned="--set memory.write_rule=learned"')
    p.add_argument("--checkpoint", default=None, help="weights (and base config) of the variants")
    p.add_argument("--demo-dir", default="data/demos/GM-HiddenBin-v1_three_view_64_k2-3")
    p.add_argument("--episodes", type=int, default=8, help="the first N episodes of the dataset (0: all)")
    p.add_argument("--body", default="cube", help="the task body to follow, by name")
    p.add_argument("--seed", type=int, default=0, help="initialisation and encoder pixel-sampling seed")
    p.add_argument("--min-pixels", type=int, default=1, help="a body with fewer pixels in every view is occluded")
    p.add_argument("--show-episode", type=int, default=0, help="the episode (position among those replayed) plotted")
    p.add_argument("--out", default="runs/memory_trace")
    p.add_argument("--prefix", default=None, help="file name prefix (default: memory_trace_<env>_<body>)")
    return p.parse_args(argv)


def _memory_quality():
    """recipes/memory_quality.py as a module: its variant table, configs, skip rule and body names."""
    spec = importlib.util.spec_from_file_location("_memory_quality", ROOT / "recipes" / "memory_quality.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def insertion_calls(td, memory, mem_cfg, robot: bool = False) -> dict:
    """The write's insertion calls at one step against ``insertion_labels`` on the memory it read:
    dict of [B] float tensors keyed by ``INSERTION`` (zero where the step did not write). ``mem_cfg``
    (MemoryConfig) gives the coverage test its novelty radius and colour."""
    from gm_rl.losses import insertion_labels
    from gm_rl.memory.ops import token_coverage

    live = td.get("live")
    label, size = insertion_labels(live.get("group"), live.get(("label", "body_id")), live.get("mean"),
                                   td.get(("objects", "mask")), memory, robot=robot, by_gaussians=True)
    # a labelled token (by_gaussians weighs each by its live Gaussians) of a step that wrote
    weight = (size > 0) & td.get(("uma", "written")).reshape(-1, 1)
    call = td.get(("uma", "p_new")) > 0.5
    new, held = label.bool() & weight, ~label.bool() & weight
    c = token_coverage(live, memory, label.shape[1], mem_cfg.novelty_radius, mem_cfg.novelty_colour)
    return {"new_inserted": (call & new).sum(-1).float(), "new_missed": (~call & new).sum(-1).float(),
            "held_inserted": (call & held).sum(-1).float(), "held_skipped": (~call & held).sum(-1).float(),
            "held_gaussians_inserted": (size * (call & held)).sum(-1).float(),
            "coverage_agrees": (((c < 0.5) == label.bool()) & weight).sum(-1).float()}


def tracer(stream, body: int, robot_label: bool = False):
    """``replay_episode``'s observer: the ``body_slot_trace`` of each write and its ``insertion_calls``
    (``robot_label``: as ``PolicyConfig.insert_robot_label``; the coverage test with the stream's memory
    config), batch 1 -> dict of [1] tensors."""
    import torch

    from gm_rl import memory_analysis as ma
    from gm_rl.metrics import token_bodies

    memory_module = stream.modules[-1]

    def observe(t, td, memory, committed):
        live = td.get("live")
        match = td.get(("uma", "match"))
        tokens = token_bodies(live.get("group"), live.get(("label", "body_id")), match.shape[1], live.get("valid"))
        pruned = ma.write_prunes(memory_module, td, memory) & td.get(("uma", "written")).reshape(-1, 1)
        pose = td.get(("privileged", "object_pose"))[:, body - 1, :3].float()
        tcp = td.get(("privileged", "tcp_pose"), None)  # a recording without the TCP: distances to it are NaN
        tcp = torch.full_like(pose, float("nan")) if tcp is None else tcp[:, :3].float()
        trace = ma.body_slot_trace(memory, committed, match.float(), td.get(("uma", "eta")).float(), body, pose, tcp,
                                   pruned, tokens)
        return {**trace, **insertion_calls(td, memory, memory_module.cfg.memory, robot_label)}

    return observe


def summarize(episodes: list, names: list) -> dict:
    """Summary over the (step, episode) pairs after the body was first seen, split by whether a camera
    sees it; ``episodes``: dicts of [T] tensors (the trace plus ``occluded``, ``seen`` and ``size``)."""
    import torch

    from gm_rl import memory_analysis as ma

    def mean(x):
        return float(x.mean()) if x.numel() else None

    out = {}
    for split in ("occluded", "visible"):
        def pick(e):
            return e["seen"] & (e["occluded"] if split == "occluded" else ~e["occluded"])

        cat = {k: torch.cat([e[k][pick(e)] for e in episodes]).float() for k in (*SERIES, "size")}
        held = cat["held"] > 0

        def med(x):
            x = x[held & torch.isfinite(x)]
            return float(x.median()) if x.numel() else None

        top = cat["top_token_body"][held].long()
        out[split] = dict(
            steps=int(held.numel()), held_steps=int(held.sum()), gaussians_held_mean=mean(cat["held"]),
            inserted=int(cat["inserted"].sum()), lost_pruned=int(cat["lost_pruned"].sum()),
            lost_evicted=int(cat["lost_evicted"].sum()),
            to_body_cm_median=med(cat["to_body_cm"]), to_tcp_cm_median=med(cat["to_tcp_cm"]),
            nearer_tcp_steps=int((held & (cat["to_tcp_cm"] < cat["to_body_cm"])).sum()),
            eta_median=med(cat["eta"]), evidence_median=med(cat["evidence"]), existence_median=med(cat["existence"]),
            top_token_body={ma.body_label(v, names): int((top == v).sum()) for v in top.unique().tolist()},
            memory_size_mean=mean(cat["size"]),
        )
    out["insertion"] = {k: int(sum(float(e[k].sum()) for e in episodes)) for k in INSERTION if all(k in e for e in episodes)}
    return out


def main(argv=None):
    args = parse_args(argv)
    import torch
    from tqdm import tqdm

    from gm_rl import memory_analysis as ma
    from gm_rl import plots
    from gm_rl.checkpoint import load_checkpoint
    from gm_rl.data import DemoDataset
    from gm_rl.policy import make_policy

    mq = _memory_quality()
    dataset = DemoDataset(args.demo_dir)
    info = dataset.info.get("config", {})
    env_id = info.get("env_id") or dataset.metas[0]["env_id"]
    names = mq._names(env_id, dataset)
    if args.body not in names:
        raise KeyError(f"--body {args.body!r} is not a body of {env_id}; its bodies: {names}")
    body = names.index(args.body) + 1  # memory labels: 0 background, k the k-th body
    indices = list(range(len(dataset)))[: args.episodes or None]
    if not 0 <= args.show_episode < len(indices):
        raise ValueError(f"--show-episode must index the {len(indices)} replayed episodes, got {args.show_episode}")
    table, source = mq.variant_table(args.define)
    wanted = mq.selected_variants(args.variants, table, source)
    state = load_checkpoint(args.checkpoint) if args.checkpoint else None
    bc = mq._bc_recipe()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prefix = args.prefix or f"memory_trace_{env_id}_{args.body}"
    command = " ".join(["python", "recipes/memory_trace.py", *map(shlex.quote, sys.argv[1:] if argv is None else argv)])
    token_names = {v: ma.body_label(v, names) for v in range(-1, len(names) + 1)}

    results, csv_rows = [], []
    for name in wanted:
        cfg, vargs = mq.variant_config(bc, table[name], state)
        reason = mq.skip_reason(cfg, vargs, info)
        if reason:
            results.append(dict(variant=name, skipped=reason))
            print(f"{name}: skipped ({reason})")
            continue
        torch.manual_seed(args.seed)
        policy = make_policy(cfg)
        weights, _ = mq.load_weights(policy, state, args.seed)
        policy.eval()
        stream = ma.MemoryStream(policy, seed=args.seed)
        observe = tracer(stream, body, cfg.policy.insert_robot_label)
        episodes = []
        for j, i in enumerate(tqdm(indices, desc=f"tracing {name}")):
            rec = ma.replay_episode(stream, dataset.episode(i), observer=observe)
            trace = {k: v.reshape(-1) for k, v in rec["observed"].items()}
            pixels = rec["pixels"][:, body - 1]
            trace.update(occluded=pixels < args.min_pixels, seen=(pixels >= args.min_pixels).long().cummax(0).values.bool(),
                         size=rec["size"], subtask_done=rec["subtask_done"])
            episodes.append(trace)
            for t in range(len(pixels)):
                csv_rows.append(dict(variant=name, episode=i, step=t, occluded=bool(trace["occluded"][t]),
                                     **{k: float(trace[k][t]) for k in (*SERIES, *INSERTION, "size")}))
            if j == args.show_episode:
                figure = plots.plot_body_trace(
                    {k: trace[k].numpy() for k in SERIES}, str(out / f"{prefix}_{name}.png"), occluded=trace["occluded"].numpy(),
                    token_names=token_names, events=trace["subtask_done"].nonzero().reshape(-1).tolist(),
                    title=f"{env_id} demonstration {i}: the {args.body}'s memory Gaussians, variant {name} [{weights}]")
        summary = summarize(episodes, names)
        results.append(dict(variant=name, variant_args=table[name], weights=weights, summary=summary, figure=figure,
                            episodes=[{k: v.tolist() for k, v in e.items()} for e in episodes]))
        occ = summary["occluded"]
        print(f"{name} [{weights}], occluded steps: held {occ['held_steps']}/{occ['steps']}, lost pruned {occ['lost_pruned']} / "
              f"evicted {occ['lost_evicted']}, centroid to body {occ['to_body_cm_median']} cm / to TCP {occ['to_tcp_cm_median']} cm "
              f"(median), nearer the TCP in {occ['nearer_tcp_steps']} steps, pulled by {occ['top_token_body']}; "
              f"insertion calls (all steps) {summary['insertion']}")

    mq.write_csv(out / f"{prefix}.csv", csv_rows)
    (out / f"{prefix}.json").write_text(json.dumps(ma.json_ready(dict(
        env_id=env_id, demo_dir=args.demo_dir, body=args.body, checkpoint=args.checkpoint, episodes=indices,
        body_names=names, variants_from=source, command=command, results=results)), indent=1))
    print(f"written {out / prefix}.json/.csv/_<variant>.png")
    return results


if __name__ == "__main__":
    main()

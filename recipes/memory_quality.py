"""Memory quality without a policy: replay recorded expert demonstrations through the memory write
stream of each variant and measure where the memory puts each body against the privileged ground truth.

    bash scripts/gm python recipes/memory_quality.py --variants full,fixed_eta \
        --demo-dir data/demos/GM-HiddenBin-v1_three_view_64_k2-3 --episodes 16 \
        --checkpoint runs/bc_curriculum/hb_step_full/checkpoint.pt --also-untrained --out docs/

For every variant and demonstration episode, from an empty memory, each recorded step's
observations go through the frozen encoder, the ``GaussianLabeler`` (ground-truth body of every live
Gaussian, metrics only), the text encoder, the read queries and UMA + the writer, and the write is
committed as in training (every ``policy.write_every`` steps and at the recorded completion events;
tau and the events are the recorded ones: teacher forcing). Nothing is trained and no action is
taken: the expert's recorded episode drives the scene. After each step's write, the position error
of every memory Gaussian is the distance between its mean and where its body's current pose puts it
(``gm_rl.memory_analysis.position_errors``: zero at insertion, it measures what the updates did).

(step, body) pairs are split (``gm_rl.memory_analysis``): *occluded* (no pixel of the body in any
recorded view's privileged segmentation: no camera sees it, e.g. HiddenBin's cube under a closed
lid), else *moved* (more than 2 cm from its first-step position: carried by the expert, or placed
by the task like HiddenBin's lids), else *static*; the background is its own column. The table's
mean averages per-body errors over the pairs in which the memory holds at least one Gaussian of
the body (n); bodies the memory lost (pruned, or never inserted) do not count: *coverage* is the
share of the (step, body) pairs whose body some view had shown by that step in which the memory
holds at least one Gaussian of it. A body's error averages all its Gaussians, stale and freshly
re-inserted ones alike (a fresh one is exact: its label is taken where it is inserted).

Variants: the names of ``gm_rl.ablation.VARIANTS`` (lists of ``recipes/bc_curriculum.py``
arguments; a built-in ``full`` / ``fixed_eta`` table when that module is absent) or
``--define NAME="--set section.field=value ..."``. With ``--checkpoint`` a variant is the
checkpoint's config plus the variant's ``--set`` overrides and loads the checkpoint's weights (the
table says which modules were left at initialisation); without it, the variant's bc_curriculum
config at its untrained initialisation (seed ``--seed``); ``--also-untrained`` adds both.
Variants without a Gaussian memory (``no_memory``, ``token2d``) or with another camera rig than the
demonstrations are skipped, with the reason in the table.

Outputs in ``--out``: ``<prefix>.md`` (the table), ``<prefix>.csv`` (one row per variant x
category), ``<prefix>_per_body.csv`` (per body x category), ``<prefix>.json`` (everything, with the
eta statistics of the replay).
"""
from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import shlex
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FALLBACK_VARIANTS = {"full": [], "fixed_eta": ["--set", "memory.fixed_eta=0.3"]}
CATEGORIES = ("static", "moved", "occluded", "background")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", default="full,fixed_eta", help="comma list of variant names")
    p.add_argument("--define", action="append", default=[], metavar='NAME="ARGS"',
                   help='a variant from bc_curriculum arguments, e.g. --define eta05="--set memory.fixed_eta=0.5"')
    p.add_argument("--demo-dir", default="data/demos/GM-HiddenBin-v1_three_view_64_k2-3")
    p.add_argument("--episodes", type=int, default=16, help="the first N episodes of the dataset (0: all)")
    p.add_argument("--checkpoint", default=None, help="weights (and base config) for the variants' learned parts")
    p.add_argument("--also-untrained", action="store_true", help="with --checkpoint: also run every variant untrained")
    p.add_argument("--seed", type=int, default=0, help="initialisation and encoder pixel-sampling seed")
    p.add_argument("--min-pixels", type=int, default=1, help="a body with fewer pixels in every view is occluded")
    p.add_argument("--figures", default="", help="comma list of variants whose replay also gets the four memory-behaviour "
                   "figures (recipes/memory_behaviour.py's) of episode --figures-episode")
    p.add_argument("--figures-episode", type=int, default=0)
    p.add_argument("--out", default="docs")
    p.add_argument("--prefix", default=None, help="file name prefix (default: memory_quality_<env>)")
    return p.parse_args(argv)


def _bc_recipe():
    """recipes/bc_curriculum.py as a module (its parse_args and recipe_config define a variant)."""
    spec = importlib.util.spec_from_file_location("_bc_curriculum", ROOT / "recipes" / "bc_curriculum.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def variant_table(defines: list) -> tuple[dict, str]:
    """(name -> bc_curriculum args, source) from ``gm_rl.ablation.VARIANTS`` (or the fallback) and ``--define``."""
    try:
        from gm_rl.ablation import VARIANTS

        table, source = dict(VARIANTS), "gm_rl.ablation.VARIANTS"
    except ImportError:
        table, source = dict(FALLBACK_VARIANTS), "built-in fallback"
    for item in defines:
        name, sep, rest = item.partition("=")
        if not sep or not name:
            raise ValueError(f'--define is NAME="ARGS", got {item!r}')
        table[name.strip()] = shlex.split(rest)
    return table, source


def selected_variants(names: str, table: dict, source: str) -> list:
    """The variants of a comma list ``names``, each checked against ``table`` (from ``source``)."""
    wanted = [v.strip() for v in names.split(",") if v.strip()]
    unknown = [v for v in wanted if v not in table]
    if unknown:
        raise KeyError(f"unknown variant(s) {unknown}; known: {sorted(table)} (from {source}); add one with --define")
    return wanted


def load_weights(policy, checkpoint_state, seed: int):
    """Load a checkpoint's weights into ``policy`` (None: leave it at its initialisation). Returns (a
    label saying which memory modules stayed untrained, the ``load_policy_weights`` report or None)."""
    from gm_rl import memory_analysis as ma

    if checkpoint_state is None:
        return f"untrained init (seed {seed})", None
    loaded = ma.load_policy_weights(policy, checkpoint_state["policy"])
    memory_parts = {"GaussianEncoder", "ReadQueries", "GaussianMemory"}
    fresh = sorted(memory_parts & set(loaded["fresh"]))
    fresh += [f"{m} {', '.join(e)}" for m, e in loaded.get("partial", {}).items() if m in memory_parts]
    label = f"checkpoint (iteration {checkpoint_state.get('iteration')})" + (f", untrained: {'; '.join(fresh)}" if fresh else "")
    return label, loaded


def write_csv(path, rows: list) -> None:
    """``rows`` (dicts with the same keys) as a CSV with a header; an empty file when there are none."""
    with open(path, "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)


def variant_config(bc, variant_args: list, checkpoint_state):
    """(config, bc_curriculum Args) of a variant: the checkpoint's config + its overrides, or the
    recipe's config for those arguments."""
    from gm_rl.config import apply_overrides, config_from_dict

    args = bc.parse_args(variant_args)
    if checkpoint_state is None:
        return bc.recipe_config(args), args
    return apply_overrides(config_from_dict(checkpoint_state["config"]), args.overrides), args


def skip_reason(cfg, args, dataset_info: dict):
    """Why a variant has no Gaussian memory stream to replay on this dataset (None: it has one)."""
    if not cfg.policy.memory:
        return "no memory is written (policy.memory=False): position error undefined"
    if getattr(cfg.policy, "memory_type", "gaussian") != "gaussian":
        return f"no Gaussian memory (policy.memory_type={cfg.policy.memory_type})"
    cams = dataset_info.get("cameras")
    if cams and args.cameras != cams:
        return f"needs {args.cameras} demonstrations (these are {cams})"
    if not cfg.memory.label:
        return "memory.label=False: no ground-truth labels to measure against"
    return None


def run_variant(policy, dataset, indices: list, seed: int, min_pixels: int, progress: bool = True, frames_episode=None):
    """Replay ``indices`` of ``dataset`` through ``policy``'s memory stream; returns
    (error table, per-body sums, eta groups, coverage, steps, seconds, records); the record of
    position ``frames_episode`` in ``indices`` keeps its frames (for figures)."""
    from tqdm import tqdm

    from gm_rl import memory_analysis as ma

    stream = ma.MemoryStream(policy, seed=seed)
    start = time.time()
    records = []
    for j, i in enumerate(tqdm(indices, desc="replaying", disable=not progress)):
        rec = ma.replay_episode(stream, dataset.episode(i), keep_frames=j == frames_episode)
        rec.pop("memories")
        for key in ("eta", "body", "valid", "evidence"):  # keep what the eta summary needs, compactly
            rec[key] = rec[key].contiguous()
        records.append(rec)
    table, per_body = ma.episode_error_tables(records, min_pixels=min_pixels)
    groups = ma.episode_eta_groups(records)
    # coverage: of the (step, body) pairs whose body some view has shown by then, those the memory holds
    seen = [(r["pixels"] >= min_pixels).long().cummax(0).values.bool() for r in records]
    pairs = sum(int(s.sum()) for s in seen)
    held = sum(int(((r["count"][:, 1:] > 0) & s).sum()) for r, s in zip(records, seen))
    coverage = dict(body_steps=pairs, held=held, fraction=held / max(pairs, 1),
                    mean_size=float(sum(r["size"].float().sum() for r in records) / max(sum(r["size"].numel() for r in records), 1)),
                    inserted=int(sum(r["inserted"].sum() for r in records)), pruned=int(sum(r["pruned"].sum() for r in records)))
    steps = sum(r["size"].numel() for r in records)
    return table, per_body, groups, coverage, steps, time.time() - start, records


def _fmt(cell: dict) -> str:
    if not cell or cell.get("n", 0) == 0:
        return "- (0)"
    return f"{cell['mean_cm']:.1f} ({cell['n']})"




def main(argv=None):
    args = parse_args(argv)
    import torch

    from gm_rl import memory_analysis as ma
    from gm_rl.checkpoint import load_checkpoint
    from gm_rl.data import DemoDataset
    from gm_rl.policy import make_policy

    dataset = DemoDataset(args.demo_dir)
    info = dataset.info.get("config", {})
    env_id = info.get("env_id") or dataset.metas[0]["env_id"]
    indices = list(range(len(dataset)))[: args.episodes or None]
    names = _names(env_id, dataset)
    table, source = variant_table(args.define)
    wanted = selected_variants(args.variants, table, source)
    state = load_checkpoint(args.checkpoint) if args.checkpoint else None
    runs = [(v, state) for v in wanted]
    if state is not None and args.also_untrained:
        runs += [(v, None) for v in wanted]
    bc = _bc_recipe()
    steps_total = sum(dataset.metas[i]["length"] for i in indices)
    print(f"{dataset}: replaying {len(indices)} episodes ({steps_total} steps) of {env_id}; variants from {source}")

    results = []
    for name, ckpt in runs:
        row = dict(variant=name, variant_args=table[name])
        try:
            cfg, vargs = variant_config(bc, table[name], ckpt)
        except (KeyError, ValueError) as err:
            row.update(weights="-", skipped=f"config: {err}")
            results.append(row)
            print(f"{name}: skipped ({row['skipped']})")
            continue
        reason = skip_reason(cfg, vargs, info)
        if reason:
            row.update(weights="-", skipped=reason)
            results.append(row)
            print(f"{name}: skipped ({reason})")
            continue
        torch.manual_seed(args.seed)
        try:
            policy = make_policy(cfg)
        except (KeyError, ValueError) as err:
            row.update(weights="-", skipped=f"make_policy: {err}")
            results.append(row)
            continue
        weights, loaded = load_weights(policy, ckpt, args.seed)
        if loaded is not None:
            row["weights_report"] = loaded
        policy.eval()
        row["weights"] = weights
        row["config"] = dict(memory={k: getattr(cfg.memory, k) for k in vars(cfg.memory)}, write_every=cfg.policy.write_every)
        print(f"{name} [{weights}]: replaying")
        figures = name in [f.strip() for f in args.figures.split(",")]
        err_table, per_body, groups, coverage, steps, seconds, records = run_variant(
            policy, dataset, indices, args.seed, args.min_pixels, frames_episode=args.figures_episode if figures else None)
        if figures:
            from gm_rl import plots

            tag = "checkpoint" if ckpt is not None else "untrained"
            row["figures"] = plots.behaviour_figures(
                records, names, out=args.out, prefix=f"{args.prefix or f'memory_quality_{env_id}'}_{name}_{tag}",
                title=f"{env_id} expert demonstrations, memory of variant {name} [{weights}]", capacity=cfg.memory.capacity,
                show=args.figures_episode, note=f"{len(records)} replayed demonstrations (the expert acts); every live slot at every step")
        del records
        row.update(table=err_table, coverage=coverage, steps=steps, seconds=seconds,
                   eta={g: ma.summarize(v) for g, v in groups.items()}, eta_ratio=ma.eta_ratio(groups),
                   per_body={names[k]: {c: dict(mean_cm=float(per_body[k, j, 0] / per_body[k, j, 1]) if per_body[k, j, 1] else None,
                                                n=int(per_body[k, j, 1])) for j, c in enumerate(ma.CATEGORY_NAMES)}
                             for k in range(per_body.shape[0])})
        print(f"{name} [{weights}]: " + ", ".join(f"{c} {_fmt(err_table[c])}" for c in CATEGORIES)
              + f"; coverage {100 * coverage['fraction']:.0f}%; {seconds:.0f} s")
        results.append(row)

    _write(args, env_id, indices, steps_total, results, names, source)
    return results


def _names(env_id: str, dataset) -> list:
    """Body names of the dataset's task (a state-only env, no rendering), else body_1..K."""
    k = int(dataset.episode(0).get(("privileged", "object_pose")).shape[-2])
    try:
        from gm_rl.envs import make_env

        kwargs = {"num_subtasks": 2} if env_id.startswith("GM-") else {}
        env = make_env(env_id, cameras="none", **kwargs)
        from gm_rl.memory_analysis import body_names

        names = body_names(env)
        env.close()
        if len(names) == k:
            return names
    except Exception as err:  # noqa: BLE001  names are cosmetic
        print(f"body names unavailable ({err}); using body_1..{k}")
    return [f"body_{i + 1}" for i in range(k)]


def _write(args, env_id, indices, steps_total, results, names, source):
    from gm_rl import memory_analysis as ma

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prefix = args.prefix or f"memory_quality_{env_id}"
    command = " ".join(["python", "recipes/memory_quality.py", *map(shlex.quote, sys.argv[1:])])
    lines = [
        f"Memory position error (cm) replaying {len(indices)} expert demonstrations ({steps_total} steps) of "
        f"{env_id} from `{args.demo_dir}`; mean over (step, body) pairs whose body the memory holds, (n) = pairs. "
        f"Variants from {source}.",
        "",
        "| variant | weights | static | moved | occluded | (occluded, moved) | background | coverage | live Gaussians | eta manip. / bg. |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    csv_rows, body_rows = [], []
    for r in results:
        if r.get("skipped"):
            lines.append(f"| {r['variant']} | {r['weights']} | skipped: {r['skipped']} | | | | | | | |")
            continue
        t, cov, eta = r["table"], r["coverage"], r["eta"]
        ratio = f"{eta['manipulated']['mean']:.2g} / {eta['background']['mean']:.2g}" if eta["background"]["n"] else "-"
        lines.append(f"| {r['variant']} | {r['weights']} | {_fmt(t['static'])} | {_fmt(t['moved'])} | {_fmt(t['occluded'])} | "
                     f"{_fmt(t['occluded_moved'])} | {_fmt(t['background'])} | {100 * cov['fraction']:.0f}% | "
                     f"{cov['mean_size']:.0f} | {ratio} |")
        for cat in (*CATEGORIES, "occluded_moved", "occluded_static"):
            c = t[cat]
            csv_rows.append(dict(variant=r["variant"], weights=r["weights"], category=cat, mean_cm=c["mean_cm"],
                                 per_gaussian_cm=c["per_gaussian_cm"], n=c["n"], gaussians=c["gaussians"]))
        for body, cats in r["per_body"].items():
            for cat, c in cats.items():
                body_rows.append(dict(variant=r["variant"], weights=r["weights"], body=body, category=cat,
                                      mean_cm=c["mean_cm"], n=c["n"]))
    lines += ["", f"Command: `{command}`", ""]
    (out / f"{prefix}.md").write_text("\n".join(lines))
    for path, rows in ((out / f"{prefix}.csv", csv_rows), (out / f"{prefix}_per_body.csv", body_rows)):
        write_csv(path, rows)
    (out / f"{prefix}.json").write_text(json.dumps(ma.json_ready(dict(
        env_id=env_id, demo_dir=args.demo_dir, episodes=len(indices), steps=steps_total, min_pixels=args.min_pixels,
        body_names=names, variants_from=source, command=command, results=results)), indent=1))
    print("\n".join(lines))
    print(f"written {out / prefix}.md/.csv/_per_body.csv/.json")


if __name__ == "__main__":
    main()

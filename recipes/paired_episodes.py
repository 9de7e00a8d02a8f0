"""Two ablation variants on the same evaluation episodes: which episodes each of them solved.

    bash scripts/gm python recipes/paired_episodes.py full learned_write_coverage --tasks GM-HiddenBin-v1 \
        --horizons 2,3,5 --seeds 0,1

Every cell of ``recipes/ablation.py`` is evaluated on the same seeds (``recipes/evaluate.py``'s
default, 10000 on), so episode i of one variant and episode i of another start from the same scene.
Counting the episodes both variants solved, only A, only B and neither, per task x horizon x seed,
separates a real difference from scene luck: two rates of 76% and 74% may share 35 successes or
only 25. McNemar's exact test gives the chance of a split of the discordant episodes at least this
uneven if neither variant were better (pooled over seeds too, as the seeds' episodes are
independent).

A cell's episodes come from its ``eval.json`` where that holds the episode list (a bc_curriculum
cell), else from its ``chain.json`` evaluations (a ``chain`` cell): ``evaluate.py``'s file beside the
evaluated checkpoint, with the evaluation's overrides. Nothing here imports torch or the simulator.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root: gm_rl
sys.path.insert(0, str(Path(__file__).resolve().parent))  # evaluate.py's file names

from evaluate import default_out  # noqa: E402

from gm_rl import ablation as ab  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("a", help="variant A (gm_rl.ablation.VARIANTS)")
    p.add_argument("b", help="variant B")
    p.add_argument("--tasks", default="GM-HiddenBin-v1")
    p.add_argument("--horizons", default="2,3,5")
    p.add_argument("--seeds", default="0,1", help="training seeds (cells)")
    p.add_argument("--out-dir", default="runs/ablation/chain", help="ablation.py's --out (its cells' folders)")
    p.add_argument("--markdown", default=None, help="also write the table to this file")
    args = p.parse_args(argv)
    ab.select_variants(f"{args.a},{args.b}")  # unknown names: a KeyError naming the known ones
    return args


def cell_episodes(run_dir, task: str, horizon: int) -> list[bool] | None:
    """One success flag per evaluation episode of the cell in ``run_dir`` at ``horizon`` sub-tasks, in
    seed order (None: not evaluated there, or the records are gone)."""
    run_dir = Path(run_dir)
    entry = (ab.read_eval(run_dir) or {}).get(ab.eval_key(task, horizon)) or {}
    if isinstance(entry.get("episodes"), list):
        return [bool(e["success"]) for e in entry["episodes"]]
    evals = [ev for ev in (ab.read_json(run_dir / "chain.json") or {}).get("evals", [])
             if int(ev.get("num_subtasks", -1)) == int(horizon)]
    # the policy as trained: its memory on where it has one (a chain may also evaluate it with the memory
    # off), and a memory-free policy's only evaluation
    for ev in sorted(evals, key=lambda ev: not ev.get("memory", True)):
        record = ab.read_json(default_out(ev["checkpoint"], task, horizon, ev.get("overrides", [])))
        if record and isinstance(record.get("episodes"), list):
            return [bool(e["success"]) for e in record["episodes"]]
    return None


def pair_rows(args) -> tuple[list[dict], list[str]]:
    """(one row per task x horizon x seed both cells have, then one pooled over seeds per task x
    horizon with seed "all"; the cells missing)."""
    rows, missing = [], []
    for task in ab.parse_list(args.tasks):
        for h in ab.parse_list(args.horizons, int):
            found = []
            for seed in ab.parse_list(args.seeds, int):
                flags = {}
                for v in (args.a, args.b):
                    flags[v] = cell_episodes(Path(args.out_dir) / ab.cell_run_name(v, task, seed), task, h)
                    if flags[v] is None:
                        missing.append(f"{v} {task} k={h} s{seed}")
                if None not in flags.values():
                    found.append(dict(task=task, horizon=h, seed=seed, **ab.paired_counts(flags[args.a], flags[args.b])))
            rows += found
            if len(found) > 1:
                rows.append(dict(task=task, horizon=h, seed="all",
                                 **{k: sum(r[k] for r in found) for k in ("both", "only_a", "only_b", "neither")}))
    return rows, missing


def markdown(args, rows: list[dict], missing: list[str]) -> str:
    a, b = f"`{args.a}`", f"`{args.b}`"
    lines = [f"Paired evaluation episodes (the same seeds): {a} (A) against {b} (B); success in episodes; "
             "p: McNemar's exact two-sided test on the discordant episodes.", "",
             "| task | k | seed | both | only A | only B | neither | A - B (points) | p |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        n = r["both"] + r["only_a"] + r["only_b"] + r["neither"]
        delta = 100 * (r["only_a"] - r["only_b"]) / n if n else 0.0
        seed = "**all**" if r["seed"] == "all" else r["seed"]
        lines.append(f"| {r['task']} | {r['horizon']} | {seed} | {r['both']} | {r['only_a']} | {r['only_b']} | "
                     f"{r['neither']} | {delta:+.0f} | {ab.mcnemar_exact(r['only_a'], r['only_b']):.2g} |")
    if missing:
        lines += ["", "Not evaluated (left out): " + ", ".join(missing) + "."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> str:
    args = parse_args(argv)
    rows, missing = pair_rows(args)
    if not rows:
        raise SystemExit(f"paired_episodes: no cell pair with episode records under {args.out_dir} "
                         f"(missing: {', '.join(missing)})")
    text = markdown(args, rows, missing)
    print(text, end="")
    if args.markdown:
        path = Path(args.markdown)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)  # atomic: a reader never sees half a table
    return text


if __name__ == "__main__":
    main()

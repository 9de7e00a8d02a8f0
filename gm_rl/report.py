"""Run reports of the BC recipe: metrics CSV, wandb (offline), markdown with PNG plots.

``write_report`` makes ``learning_curves.png`` (loss terms per iteration), ``success.png`` (success
per task and number of sub-tasks), ``eta.png`` (mean eta per step of the first evaluation
episodes) and ``memory_size.png`` (live memory slots with inserts and prunes per step).
"""
from __future__ import annotations

import csv
import os
from pathlib import Path

LOSS_KEYS = ("loss", "action", "complete", "temporal", "update", "target", "prior", "insert", "exist", "propose")
# (histories from before a term existed lack it: it plots and prints as nan)


def write_csv(path, rows: list) -> None:
    """All rows (dicts) to ``path`` atomically; columns are the union of their keys in first-seen
    order (a run resumed by a newer recipe may log more fields), blank where a row lacks one."""
    if not rows:
        return
    fields = list(dict.fromkeys(k for row in rows for k in row))
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def open_wandb(run: Path, args, cfg):
    """An offline wandb run in ``run/wandb`` (None if wandb cannot start)."""
    from dataclasses import asdict

    from gm_rl.config import as_dict

    try:
        import wandb

        return wandb.init(project="gm-rl", name=run.name, dir=str(run), mode=os.environ.get("WANDB_MODE", "offline"),
                          config={"args": asdict(args), "config": as_dict(cfg)}, reinit="finish_previous")
    except Exception as err:  # a logger must never stop training
        print(f"wandb disabled: {err}")
        return None


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_learning_curves(history: list, path: Path) -> Path:
    plt = _figure()
    fig, axes = plt.subplots(1, len(LOSS_KEYS), figsize=(3.2 * len(LOSS_KEYS), 2.8))
    its = [r["iteration"] for r in history]
    for ax, key in zip(axes, LOSS_KEYS):
        values = [r.get(key, float("nan")) for r in history]
        ax.plot(its, values, lw=0.8)
        ax.set_title(key)
        ax.set_xlabel("iteration")
        if any(v > 0 for v in values):  # a term that is zero throughout (e.g. memory terms in single steps) stays linear
            ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_success(results: dict, path: Path) -> Path:
    plt = _figure()
    by_task: dict = {}
    for name, out in results.items():
        task, k = name.rsplit("/", 1)
        by_task.setdefault(task, []).append((int(k), out["success_rate"]))
    fig, ax = plt.subplots(figsize=(4.5, 3))
    width = 0.8 / max(len(by_task), 1)
    for j, (task, cells) in enumerate(sorted(by_task.items())):
        cells.sort()
        ax.bar([i + j * width for i in range(len(cells))], [100 * s for _, s in cells], width, label=task)
        ax.set_xticks(range(len(cells)), [str(k) for k, _ in cells])
    ax.set_xlabel("sub-tasks per episode")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trace(results: dict, key: str, ylabel: str, path: Path, episodes: int = 3) -> Path:
    """Per-step ``trace[key]`` of the first ``episodes`` evaluation episodes of each cell."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(5.5, 3))
    for name, out in results.items():
        trace = out["trace"]
        for e in range(episodes):
            ys = [v for v, ep in zip(trace[key], trace["episode"]) if ep == e]
            if ys:
                ax.plot(ys, lw=0.9, label=f"{name} ep{e}")
    if key == "memory_size":
        for name, out in list(results.items())[:1]:
            trace = out["trace"]
            ins = [v for v, ep in zip(trace["inserted"], trace["episode"]) if ep == 0]
            pr = [v for v, ep in zip(trace["pruned"], trace["episode"]) if ep == 0]
            ax2 = ax.twinx()
            ax2.bar(range(len(ins)), ins, color="tab:green", alpha=0.3, label="inserted")
            ax2.bar(range(len(pr)), [-p for p in pr], color="tab:red", alpha=0.3, label="pruned")
            ax2.set_ylabel("inserted / -pruned per step")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(run: Path, args, cfg, history: list, results: dict, train_minutes: float, total_minutes: float,
                 demos_used: int | None = None) -> Path:
    """``report.md`` with the command, budget, results table and plots; returns its path."""
    plots = []
    if history:
        plots.append(plot_learning_curves(history, run / "learning_curves.png"))
    if results:
        plots.append(plot_success(results, run / "success.png"))
        plots.append(plot_trace(results, "eta", "mean eta over live slots", run / "eta.png"))
        plots.append(plot_trace(results, "memory_size", "live memory slots", run / "memory_size.png"))
    lines = [
        f"# BC curriculum run `{run.name}`", "",
        f"Preset `{cfg.name}`, memory {'on' if cfg.policy.memory else 'off'}, tasks `{args.env_ids}`, "
        f"{args.cameras} {args.image_size}px, {demos_used if demos_used is not None else args.demos} demonstrations "
        f"(seed indices < {args.demos}, sub-tasks {args.demo_subtasks}), "
        f"{getattr(args, 'pretrain_iterations', 0)} single-step iterations x {getattr(args, 'pretrain_batch', 0)} steps, then "
        f"{args.iterations} iterations x {args.batch_episodes} episodes, curriculum `{args.curriculum}`.", "",
        f"Wall time of this invocation (a resumed run counts from its restart): {train_minutes:.1f} min to the "
        f"end of training, {total_minutes:.1f} min in all.", "",
        "| task | sub-tasks | success | episodes |", "|---|---|---|---|",
    ]
    for name, out in results.items():
        task, k = name.rsplit("/", 1)
        lines.append(f"| {task} | {k} | {100 * out['success_rate']:.0f}% | {len(out['episodes'])} |")
    if history:
        last = history[-1]
        lines += ["", "Final losses: " + ", ".join(f"{k} {last.get(k, float('nan')):.4f}" for k in LOSS_KEYS), ""]
    lines += [f"![{p.stem}]({p.name})" for p in plots]
    path = run / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path

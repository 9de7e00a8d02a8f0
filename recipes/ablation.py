"""The ablation grid of the paper's Table "Ablation study" (tab:ablation), resumable, with its tables.

    bash scripts/gm python recipes/ablation.py --budget smoke --variants full,no_memory \
        --tasks GM-HiddenBin-v1 --horizons 2 --seeds 0 --no-collect --demos 16 --demo-subtasks 2,3
    bash scripts/gm python recipes/ablation.py --budget cpu --write-results      # the whole grid (days on 2 cores)
    bash scripts/gm python recipes/ablation.py --budget cpu --dry-run            # the cells and their state
    bash scripts/gm python recipes/ablation.py --budget cpu --report-only --write-results  # tables of what finished
    bash scripts/gm python recipes/ablation.py --budget chain --variants full,unified --tasks GM-PutBack-v1 \
        --horizons 2,3 --seeds 0 --demo-dir data/demos_funnel                    # issue 5's chain per cell

Budget ``chain``: a cell is one ``recipes/chain.py`` run instead, the chain that met issue 5's
targets, with the task's measured profile (``CHAIN_TASKS``; HiddenBin and PutBack only) and the
variant's ``--set`` overrides after it. Its ``full`` is that profile, which already holds the
decoupled readout and the geometric write: ``decoupled`` shares its run, and the paper's UMA
(``unified``) and learned write (``learned_write``; ``learned_write_coverage`` with the coverage
insertion score, ``learned_write_carve`` with carving too; refused with PutBack's ghost bank) are rows of
their own. A learned write gets its writer fitted alone (chain.py's stage 3b), and the eta ladder
(``fixed_eta`` .. ``soft_existence``) runs on it; a gate passed through to the geometric write is
refused (it would train the same policy again). ``token2d`` keeps the pointer over the frame's
object tokens, which read the 2D bank instead of the 3D memory, its read fitted in the memory-cue
passes (refused on PutBack, whose goal pointer points at the 3D memory's ghost bank).
``two_view``'s rig reaches every stage of its chain (its demonstrations are a dataset of their own).
Extra arguments go to chain.py then.

One *cell* = one ``recipes/bc_curriculum.py`` run (called in-process through its ``main(argv)``):
a variant's arguments (``gm_rl.ablation.VARIANTS``: mostly ``--set`` config overrides) x a task x a
training seed, on the budget's arguments plus any extra bc_curriculum arguments given here (they are
passed through: ``--no-collect``, ``--demos``, ``--set ...``, ...).

Horizons. Each cell trains ONCE, with bc_curriculum's sub-task curriculum, and is evaluated at every
horizon of ``--horizons`` (``--eval-subtasks``): the paper trains one model per suite and reports it on
Long-10, the horizon axis then measures how one model's success falls with the number of sub-tasks,
and it costs a third of training one model per horizon. Horizons beyond the longest demonstration
(5 sub-tasks in the ``cpu`` budget) measure extrapolation.

Resumable: a cell whose ``eval.json`` has every horizon (``cell_done``) is never run again; a
half-finished one is started again with the same arguments and resumes from bc_curriculum's
``checkpoint.pt``. Each cell's arguments are kept in ``cell.json``; a cell already run with other
arguments is refused (use another ``--out``), except for more horizons: a finished cell asked for a
horizon it lacks is evaluated again (its training is done, so bc_curriculum only evaluates).
Variants whose resolved config and arguments are identical (``capacity_1024`` and ``full``) share
one run. Before anything trains, every selected variant's overrides are resolved with
bc_curriculum's ``recipe_config`` (and ``gm_rl.config.check_variants``): an override naming a config
field that does not exist, or a value a switch does not take, stops the grid with the variant and
field named; with ``--no-collect`` every cell's dataset must exist.

Outputs, rewritten after every finished cell and at the end: ``<out>/results.csv`` (one row per
variant x task x horizon x seed), ``<out>/summary.csv`` (mean and std over seeds), ``<out>/table.md``
(the paper-style table; it states its budget), ``<out>/success_by_horizon.png`` (success against the
number of sub-tasks, one panel per task, one line per variant, 95% Wilson intervals of the pooled
episodes). ``--write-results`` also replaces the block between ``<!-- ablation:begin -->`` and
``<!-- ablation:end -->`` in docs/RESULTS.md, and copies the figure beside it (``FIGURE``), linked
from the block. It first updates the committed record beside it, ``docs/ablation_results.csv``
(``RECORD``: one row per budget x variant x task x horizon x seed that ever finished), with this
machine's results and makes the block, figure included, from the record's rows of the budget: a
grid run on a fresh machine, where earlier cells' run folders are gone, keeps their rows (the block
names them), and a cell finished here replaces its recorded row. Cells live in
``<out>/<budget>/<variant>__<task>__s<seed>/`` (bc_curriculum's run folder).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import shutil
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from gm_rl import ablation as ab  # noqa: E402  (pure: no torch, no simulator)


# ---- config -------------------------------------------------------------------------------
@dataclass
class Args:
    variants: str = "all"  # comma list of gm_rl.ablation.VARIANTS names (table order is kept)
    tasks: str = "GM-HiddenBin-v1,GM-PutBack-v1,GM-Sequence-v1"
    horizons: str = "2,5,10"  # sub-task counts each cell is evaluated at (one model per cell)
    seeds: str = "0,1,2"  # training seeds (evaluation episodes are the same seeds 10000+ for all)
    budget: str = "cpu"  # a BUDGETS preset
    eval_episodes: int | None = None  # per task and horizon (default: the budget's)
    out: str = "runs/ablation"
    demo_dir: str = "data/demos"  # bc_curriculum --demo-dir
    write_results: bool = False  # replace the ablation block of --results-md
    results_md: str = "docs/RESULTS.md"
    dry_run: bool = False  # print the cells and their state, run nothing
    report_only: bool = False  # write the outputs from the evaluations already finished, run nothing
    bc_args: list = field(default_factory=list)  # passed through to every bc_curriculum run


FIGURE = "ablation_success_by_horizon.png"  # --write-results' copy, beside --results-md
RECORD = "ablation_results.csv"  # --write-results' record of every finished cell (all budgets), beside --results-md

# bc_curriculum arguments of each budget (the cell's own flags come after, so they win).
BUDGETS: dict[str, list[str]] = {
    # exercises the whole pipeline in a few minutes per cell: its numbers mean nothing
    "smoke": ["--demos", "16", "--demo-subtasks", "2,3", "--pretrain-iterations", "2", "--pretrain-batch", "8",
              "--iterations", "2", "--batch-episodes", "2", "--ckpt-every", "1", "--eval-episodes", "1", "--no-wandb"],
    # the CPU budget: demonstrations up to 5 sub-tasks (the datasets data/demos/<task>_three_view_64_k2-3-3-4-5),
    # 1,000 single-step + 40 sequence iterations; about 1 h per cell on one shared core, most of it the
    # evaluation (10 episodes at each of 2, 5 and 10 sub-tasks, up to 40 steps per sub-task)
    "cpu": ["--demos", "50", "--demo-subtasks", "2,3,3,4,5", "--pretrain-iterations", "1000", "--iterations", "40",
            "--eval-episodes", "10"],
    # issue 5's measured budget: each cell is a recipes/chain.py run (CHAIN_TASKS: the task's profile and
    # chain), 50 episodes per horizon with the profile's inference settings; about 1 h per cell on 2 cores
    "chain": ["--eval-episodes", "50", "--no-eval-memory-off"],
}
# The budgets whose cells are recipes/chain.py runs, and its arguments per task: docs/RESULTS.md's
# measured chains (HiddenBin: chain.py's defaults; PutBack: the session-28 command). Extra arguments
# given to this recipe go to chain.py then.
CHAIN_BUDGETS = ("chain",)
CHAIN_TASKS: dict[str, list[str]] = {
    "GM-HiddenBin-v1": ["--profile", "hiddenbin"],
    "GM-PutBack-v1": ["--profile", "putback", "--demos", "240", "--demo-subtasks", "2,3,3", "--dagger-rounds", "1",
                      "--cue-iterations", "0", "--steps-per-subtask", "60"],
}
# The learned write's fields: a variant changing them trains nothing different under the geometric write
LEARNED_WRITE_FIELDS = ("memory.eta_mode", "memory.fixed_eta", "memory.soft_existence", "memory.visibility_aware",
                        "memory.displacement", "memory.insert_score", "memory.visibility_gate",
                        "memory.carve_learned")
# what ends a task's episode early (evaluate.py's "failed early"), for the failure table's reader
FAILURE_NOTE = ("Early: a failure condition of the task ended the episode (`GM-HiddenBin-v1`: the cube put in the "
                "other bin, or a touch on the wrong lid, the guess a policy without memory makes; `GM-PutBack-v1`: a "
                "cube dropped off the table).")
# the variants' flags recipes/chain.py takes as bc_curriculum does (a rig: chain.py passes it to every stage)
CHAIN_VARIANT_FLAGS = ("--set", "--cameras")
CELL_FLAGS = ("--run-name", "--env-ids", "--env-id", "--seed", "--eval-subtasks", "--out", "--chain-dir",
              "--profile")  # set per cell by this recipe


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                allow_abbrev=False, epilog="Other arguments are passed to recipes/bc_curriculum.py.")
    d = Args()
    p.add_argument("--variants", default=d.variants, help=f"comma list of {', '.join(ab.VARIANTS)} (default: all)")
    p.add_argument("--tasks", default=d.tasks)
    p.add_argument("--horizons", default=d.horizons)
    p.add_argument("--seeds", default=d.seeds)
    p.add_argument("--budget", default=d.budget, choices=sorted(BUDGETS))
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--out", default=d.out)
    p.add_argument("--demo-dir", default=d.demo_dir)
    p.add_argument("--write-results", action=argparse.BooleanOptionalAction, default=d.write_results)
    p.add_argument("--results-md", default=d.results_md)
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--report-only", action="store_true",
                   help="write the tables and the figure (and with --write-results the block) from what has finished; "
                        "train and evaluate nothing (e.g. while a cell is still running elsewhere)")
    known, extra = p.parse_known_args(argv)
    for flag in CELL_FLAGS:
        if any(a == flag or a.startswith(flag + "=") for a in extra):
            p.error(f"{flag} is set per cell by this recipe; use --tasks / --seeds / --horizons / --out"
                    " (a chain cell's --profile is its task's, CHAIN_TASKS)")
    if known.eval_episodes is not None and known.eval_episodes < 1:
        p.error("--eval-episodes must be >= 1 (a cell is finished when it has a success rate per horizon)")
    return Args(**vars(known), bc_args=extra)


def load_bc():
    """recipes/bc_curriculum.py as a module (once per process)."""
    if "bc_curriculum" in sys.modules:
        return sys.modules["bc_curriculum"]
    spec = importlib.util.spec_from_file_location("bc_curriculum", Path(__file__).with_name("bc_curriculum.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def load_chain():
    """recipes/chain.py as a module (once per process)."""
    if "chain" not in sys.modules:
        sys.path.insert(0, str(Path(__file__).parent))  # chain.py imports its sibling recipes
    import chain

    return chain


def bc_train_cell(argv: list[str]):
    """The cell runner of the bc_curriculum budgets: one bc_curriculum run, in this process."""
    return load_bc().main(argv)


def chain_train_cell(argv: list[str]):
    """The cell runner of ``CHAIN_BUDGETS``: one recipes/chain.py run, in this process."""
    return load_chain().main(argv)


# ---- the grid -----------------------------------------------------------------------------
def cell_argv(args: Args, variant: str, task: str, seed: int, run_name: str, horizons) -> list[str]:
    """A cell's arguments: budget, pass-through, variant, then the cell's own flags (for bc_curriculum,
    or for recipes/chain.py under ``CHAIN_BUDGETS``, which starts with the task's ``CHAIN_TASKS``)."""
    chain = args.budget in CHAIN_BUDGETS
    if chain:
        if task not in CHAIN_TASKS:
            raise SystemExit(f"ablation: --budget {args.budget} has no measured chain for {task}; "
                             f"expected tasks among {sorted(CHAIN_TASKS)} (recipes/ablation.py CHAIN_TASKS)")
        flags = [a for a in ab.VARIANTS[variant][::2] if a not in CHAIN_VARIANT_FLAGS]
        if flags:
            raise SystemExit(f"ablation: variant {variant!r} needs bc_curriculum's {flags}, which recipes/chain.py "
                             f"does not take; --budget {args.budget} runs variants of {list(CHAIN_VARIANT_FLAGS)} only")
    root = Path(args.out) / args.budget
    argv = [*(CHAIN_TASKS[task] if chain else []), *BUDGETS[args.budget], *args.bc_args, *ab.VARIANTS[variant],
            "--demo-dir", args.demo_dir]
    if args.eval_episodes is not None:
        argv += ["--eval-episodes", str(args.eval_episodes)]
    argv += ["--run-name", run_name, "--env-id" if chain else "--env-ids", task, "--seed", str(seed),
             "--eval-subtasks", ",".join(str(h) for h in horizons)]
    # a chain cell's folder is chain.py's record (chain.json, eval.json); its training runs go below it
    return argv + (["--chain-dir", str(root), "--out", str(root / "runs")] if chain else ["--out", str(root)])


def resolve_cell(argv: list[str], chain: bool, bc):
    """(parsed arguments, resolved Config) of a cell, checked: every override names a field, every
    switch has an allowed value; for a chain cell also: the policy builds, a ghost-bank profile keeps
    the geometric write, and no variant changes a learned write's gate the geometric write does not
    use. Raises KeyError / ValueError."""
    from gm_rl import config as config_module
    from gm_rl.ghost_replay import check_ghost_config
    from gm_rl.policy import make_policy

    if not chain:
        parsed = bc.parse_args(argv)
        cfg = bc.recipe_config(parsed)
        config_module.check_variants(cfg)
        return parsed, cfg
    parsed = load_chain().parse_args(argv)
    cfg = load_chain().model_config(parsed)
    make_policy(cfg)  # the profile's heads against the variant (e.g. token2d refuses the 3D memory's own cues); 1 s
    if cfg.policy.pointer_ghosts:
        check_ghost_config(cfg)
    if cfg.memory.write_rule == "geometric":
        moot = [o for o in parsed.overrides if o.split("=")[0] in LEARNED_WRITE_FIELDS]
        if moot:
            raise ValueError(f"{moot} set the learned write, which profile {parsed.profile!r}'s geometric write does not "
                             "use; add --set memory.write_rule=learned to the variant (not with the ghost bank: PutBack)")
    return parsed, cfg


def _training_args(argv: list[str]) -> list[str]:
    """A cell's arguments less its horizons: another horizon set re-evaluates the same trained model
    (bc_curriculum resumes from its finished checkpoint and evaluates every horizon again)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--eval-subtasks":
            skip = True
        elif not a.startswith("--eval-subtasks="):
            out.append(a)
    return out


def plan(args: Args, bc=None) -> list[dict]:
    """The grid's cells with their run folder and arguments (bc_curriculum's, or chain.py's under
    ``CHAIN_BUDGETS``), checked before anything runs: every variant's overrides resolve on every task
    (``resolve_cell``), datasets exist under --no-collect, and no existing cell was run with other
    arguments. Raises SystemExit naming what is wrong."""
    bc = bc or load_bc()
    from gm_rl.config import as_dict

    chain = args.budget in CHAIN_BUDGETS
    variants = ab.select_variants(args.variants)
    tasks, seeds = ab.parse_list(args.tasks), ab.parse_list(args.seeds, int)
    horizons = ab.parse_list(args.horizons, int)
    if not (variants and tasks and seeds and horizons):
        raise SystemExit("ablation: --variants, --tasks, --seeds and --horizons must each name at least one")
    grid = ab.cells(variants, tasks, horizons, seeds)

    errors, shared, canonical = [], {}, {}
    for v, task in ((v, t) for v in variants for t in tasks):  # 1. every override resolves; identical variants share a run
        try:
            parsed, cfg = resolve_cell(cell_argv(args, v, task, seeds[0], "probe", horizons), chain, bc)
        except KeyError as err:
            errors.append(f"variant {v!r} ({' '.join(ab.VARIANTS[v]) or 'no overrides'}): {err.args[0] if err.args else err}"
                          " (the field does not exist in gm_rl/config.py yet)")
            continue
        except (ValueError, SystemExit) as err:
            errors.append(f"variant {v!r} ({' '.join(ab.VARIANTS[v])}) on {task}: bad arguments or value: {err}")
            continue
        key = {k: val for k, val in asdict(parsed).items() if k not in ("run_name", "overrides")}
        fingerprint = json.dumps([key, as_dict(cfg)], sort_keys=True, default=str)
        shared[v, task] = canonical.setdefault(fingerprint, v)
    if errors:
        raise SystemExit("ablation: stopped before any training; these variants do not resolve:\n  "
                         + "\n  ".join(errors))

    for c in grid:  # 2. run folders and arguments
        c["run_variant"] = shared[c["variant"], c["task"]]
        c["run_name"] = ab.cell_run_name(c["run_variant"], c["task"], c["seed"])
        c["run_dir"] = str(Path(args.out) / args.budget / c["run_name"])
        c["argv"] = cell_argv(args, c["run_variant"], c["task"], c["seed"], c["run_name"], c["horizons"])
        parsed = None if chain else bc.parse_args(c["argv"])  # 3. datasets (a chain collects its own)
        if parsed is not None and not parsed.collect:
            root = bc.dataset_root(parsed, c["task"])
            if not (root / "dataset.json").exists():
                errors.append(f"variant {c['variant']!r}, {c['task']}: --no-collect but no dataset at {root}")
        info = Path(c["run_dir"]) / "cell.json"  # 4. same arguments as before (horizons may grow)
        if info.exists():
            before = json.loads(info.read_text()).get("argv")
            if _training_args(before or []) != _training_args(c["argv"]):
                errors.append(f"{c['run_dir']} was run with other arguments:\n    before: {shlex.join(before or [])}"
                              f"\n    now:    {shlex.join(c['argv'])}\n    (use another --out, or delete the folder)")
    if errors:
        raise SystemExit("ablation: stopped before any training:\n  " + "\n  ".join(dict.fromkeys(errors)))
    return grid


def run_wall_min(run_dir) -> float | None:
    """Minutes of wall time a run has taken (its chain.json's stages and evaluations, also those run
    outside this grid, or its cell.json sessions); None if neither exists."""
    info, chain = Path(run_dir) / "cell.json", Path(run_dir) / "chain.json"
    if chain.exists():
        return sum(json.loads(chain.read_text()).get("seconds", {}).values()) / 60
    if info.exists():
        return sum(s.get("wall_s") or 0.0 for s in json.loads(info.read_text()).get("sessions", [])) / 60
    return None


def record_rows(args: Args, grid: list[dict]) -> list[dict]:
    """This machine's finished horizons as rows of the results record (``ab.RECORD_FIELDS``)."""
    rows, stamp = [], time.strftime("%Y-%m-%d")
    for c in grid:
        wall = run_wall_min(c["run_dir"])
        for r in ab.cell_results(c, c["run_dir"]):
            rows.append(dict(budget=args.budget, variant=r["variant"], run=c["run_variant"], task=r["task"],
                             horizon=r["horizon"], seed=r["seed"], success=r["success"],
                             successes=round(r["success"] * r["episodes"]), episodes=r["episodes"],
                             wall_min=None if wall is None else round(wall, 1), written=stamp,
                             failed_early=r["failed_early"], timed_out=r["timed_out"]))
    return rows


def budget_line(args: Args, grid: list[dict], bc=None, carried=(), tasks=None) -> str:
    """What the table's numbers were trained and evaluated with (from the resolved arguments), and
    how much of it finished: the grid's cells on this machine, and the record's ``carried`` rows
    (runs on another machine). ``tasks``: the table's tasks (default: the grid's)."""
    bc = bc or load_bc()
    done = sum(ab.cell_done(c["run_dir"], c["keys"]) for c in grid)
    runs = {c["run_dir"] for c in grid if Path(c["run_dir"]).exists()}  # the grid's runs started on this machine
    wall = sum(run_wall_min(r) or 0.0 for r in runs)
    warning = " — **a smoke budget: these numbers mean nothing, it only exercises the pipeline**" \
        if args.budget == "smoke" else ""
    seeds = sorted({c["seed"] for c in grid} | {int(r["seed"]) for r in carried})
    tail = (f"mean ± std (population) over training seeds {seeds}; success in %; Δ = mean difference to `no_memory` "
            f"in points (Δ <task>: over that task's horizons). Cells finished on this machine: {done}/{len(grid)} "
            f"({len(runs)} runs, {wall:.1f} min of cell wall time).")
    if carried:
        cells = sorted({(r["variant"], r["task"], int(r["seed"])) for r in carried})
        names = ", ".join(f"`{v}` {ab._short(t)} s{s}" for v, t, s in cells)
        tail += (f" Kept from the record `{RECORD}` (cells outside this grid, or run on another machine): {len(carried)} rows of "
                 f"{len(cells)} cells ({names}).")
    if args.budget in CHAIN_BUDGETS:
        return chain_budget_line(args, grid, tasks) + " " + tail
    a = bc.parse_args(grid[0]["argv"])
    extra = f"; extra bc_curriculum arguments `{shlex.join(args.bc_args)}`" if args.bc_args else ""
    return (f"Budget `{args.budget}`{warning}: preset `{a.preset}`, {a.image_size}x{a.image_size} images, "
            f"{a.demos} demonstrations per task (sub-tasks {a.demo_subtasks}), {a.pretrain_iterations} single-step "
            f"iterations (batch {a.pretrain_batch}) then {a.iterations} sequence iterations (batch {a.batch_episodes} "
            f"episodes, curriculum `{a.curriculum}`); one model per variant x task x seed, evaluated at every horizon "
            f"k on {a.eval_episodes} episode(s) per task and k (seeds {a.eval_seed}+, at most {a.steps_per_subtask} "
            f"steps per sub-task){extra}; " + tail)


def chain_budget_line(args: Args, grid: list[dict], tasks=None) -> str:
    """The chain budget's description, one clause per task (its profile and chain differ); a task
    the grid does not run (a recorded one) is described by its ``full`` cell's arguments."""
    chain, parts = load_chain(), []
    from evaluate import SEED  # chain.py evaluates on evaluate.py's default seeds (load_chain put recipes/ on the path)
    for task in tasks or dict.fromkeys(c["task"] for c in grid):
        argv = next((c["argv"] for c in grid if c["task"] == task), None) \
            or cell_argv(args, "full", task, 0, "probe", grid[0]["horizons"])
        a = chain.parse_args(argv)
        parts.append(f"`{task}`: profile `{a.profile}`, {a.demos} demonstrations (sub-tasks {a.demo_subtasks}), "
                     f"{a.bc_iterations} single steps, {a.dagger_rounds} DAgger round(s) of {a.dagger_episodes} rollouts "
                     f"and {a.dagger_iterations} steps, {a.cue_iterations} memory-cue passes, {a.colour_iterations} "
                     f"colour-match steps; {a.eval_episodes} evaluation episodes per k (seeds {SEED}+, at most "
                     f"{a.steps_per_subtask} steps per sub-task) with the profile's inference settings")
    extra = f"; extra chain.py arguments `{shlex.join(args.bc_args)}`" if args.bc_args else ""
    return (f"Budget `{args.budget}`: each cell is one `recipes/chain.py` run, issue 5's measured chain. "
            + "; ".join(parts) + f"{extra}. `full` is the task's profile itself (`gm_rl/profiles.py`: the decoupled "
            "readout and the geometric write), so `decoupled` shares its run, and `unified` / `learned_write` are the "
            "paper's choices put back one at a time (a learned write's writer is fitted alone, chain.py's stage 3b, "
            "and the eta ladder runs on it); `token2d`'s object tokens read a 2D token bank instead of the 3D memory, "
            "its read fitted in the memory-cue passes. One model per variant x task x seed, evaluated at every horizon k;")


def write_outputs(args: Args, grid: list[dict], failed=(), command: str | None = None, bc=None) -> str:
    """results.csv, summary.csv and table.md under --out from every finished horizon of the grid;
    returns the table. With --write-results the table, the figure and the RESULTS.md block are made
    from the record beside --results-md (``RECORD``) updated with this machine's results, which is
    written back: rows of the budget from runs on earlier machines stay in the table."""
    local = record_rows(args, grid)
    results, carried = local, []
    record_path = Path(args.results_md).with_name(RECORD)
    if args.write_results:
        record = ab.merge_record(ab.read_record(record_path), local)
        results = [r for r in record if r["budget"] == args.budget]
        here = {ab.record_key(r) for r in local}
        carried = [r for r in results if ab.record_key(r) not in here]
    out = Path(args.out)
    rows = ab.summarise(results)
    tasks = list(dict.fromkeys([*(c["task"] for c in grid), *(r["task"] for r in results)]))
    grid_tasks = {c["task"] for c in grid}
    columns = [(t, h) for t in tasks for h in sorted({*(grid[0]["horizons"] if t in grid_tasks else []),
                                                      *(int(r["horizon"]) for r in results if r["task"] == t)})]
    shown = {c["variant"] for c in grid} | {r["variant"] for r in results}
    variants = [v for v in ab.VARIANTS if v in shown]
    table = ab.markdown_table(rows, columns=columns, budget=budget_line(args, grid, bc, carried, tasks),
                              failed=sorted({(c["variant"], c["task"]) for c in failed}), variants=variants)
    ends = ab.failure_table(rows, columns=columns, variants=variants)
    if ends:
        table += f"\nHow the failed episodes ended, early / at the step limit (episodes, summed over seeds). {FAILURE_NOTE}\n\n{ends}"
    from gm_rl.plots import plot_success_by_horizon  # (matplotlib: only once there is something to draw)

    out.mkdir(parents=True, exist_ok=True)
    figure = None
    if local:
        runs = {(c["run_variant"], c["task"], c["seed"]): c["run_dir"] for c in grid}
        ab.write_csv(out / "results.csv", [{**r, "run_dir": runs[r["run"], r["task"], r["seed"]]} for r in local])
        ab.write_csv(out / "summary.csv", ab.summarise(local))
    if results:
        labels, same = ab.row_labels(), {}  # one line for variants that share one run on every task
        for r in results:
            same.setdefault(r["variant"], set()).add(r["run"])
        same = {v: r.pop() for v, r in same.items() if len(r) == 1 and r != {v}}
        for v, r in same.items():
            labels[r] = f"{labels.get(r, r)} = {v} (one run)"
        figure = plot_success_by_horizon([r for r in rows if r["variant"] not in same], str(out / "success_by_horizon.png"),
                                         labels=labels, title=f"recipes/ablation.py --budget {args.budget}")
    (out / "table.md").write_text(table)
    if args.write_results:
        md = Path(args.results_md)
        ab.write_csv(record_path, record)
        stamp = time.strftime("%Y-%m-%d %H:%M")
        block = f"{table}\n_Written {stamp} by `{command or 'bash scripts/gm python recipes/ablation.py'}`._"
        if figure:  # beside the results file, so the block links it by name
            shutil.copyfile(figure, md.with_name(FIGURE))
            block += f"\n\n![success by number of sub-tasks, one line per variant]({FIGURE})"
        block += f"\n\nEvery finished cell, one row per variant x task x horizon x seed: [`{RECORD}`]({RECORD})."
        md.write_text(ab.replace_block(md.read_text(), block))
    return table


def run_grid(args: Args, train_cell=bc_train_cell, bc=None, command: str | None = None, progress: bool = True):
    """Run every unfinished cell (``train_cell(argv)``; a test may inject its own), writing the
    outputs after each; returns (summary rows, failed cells). Exceptions of one cell are printed and
    the grid goes on; KeyboardInterrupt (a kill) stops it after writing the outputs."""
    from tqdm import tqdm

    bc = bc or load_bc()
    grid = plan(args, bc)
    units = {}
    for c in grid:  # one run per folder (variants sharing a run: the first in table order runs it)
        units.setdefault(c["run_dir"], c)
    units = list(units.values())
    if args.dry_run:
        for c in units:
            started = "chain.json" if args.budget in CHAIN_BUDGETS else "checkpoint.pt"  # what a killed cell leaves
            state = "done" if ab.cell_done(c["run_dir"], c["keys"]) else \
                "resumes" if (Path(c["run_dir"]) / started).exists() else "todo"
            also = [g["variant"] for g in grid if g["run_dir"] == c["run_dir"] and g["variant"] != c["run_variant"]]
            print(f"{state:8s} {c['run_dir']}" + (f" (also {', '.join(also)})" if also else ""))
            print(f"         {'chain' if args.budget in CHAIN_BUDGETS else 'bc_curriculum'}.py {shlex.join(c['argv'])}")
        return [], []
    failed = []
    bar = tqdm([] if args.report_only else units, desc="ablation", unit="cell", disable=not progress)
    try:
        for c in bar:
            bar.set_postfix_str(c["run_name"])
            if ab.cell_done(c["run_dir"], c["keys"]):
                continue
            run_dir = Path(c["run_dir"])
            run_dir.mkdir(parents=True, exist_ok=True)
            info_path = run_dir / "cell.json"
            info = json.loads(info_path.read_text()) if info_path.exists() else {"sessions": []}
            info["argv"] = c["argv"]  # plan() checked that only the horizons may differ
            session = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "wall_s": None, "status": "running"}
            info["sessions"].append(session)
            info_path.write_text(json.dumps(info, indent=1))
            t0 = time.time()
            try:
                train_cell(list(c["argv"]))
                session["status"] = "done" if ab.cell_done(run_dir, c["keys"]) else "incomplete"
            except Exception:  # one broken cell does not stop the grid
                traceback.print_exc()
                session["status"] = "failed"
            finally:  # a kill (KeyboardInterrupt) leaves "interrupted"; the next start resumes the cell
                session["status"] = "interrupted" if session["status"] == "running" else session["status"]
                session["wall_s"] = round(time.time() - t0, 1)
                info_path.write_text(json.dumps(info, indent=1))
            if session["status"] != "done":
                failed += [g for g in grid if g["run_dir"] == c["run_dir"]]
            write_outputs(args, grid, failed, command, bc)
    finally:
        bar.close()
        table = write_outputs(args, grid, failed, command, bc)
    print(table)
    return ab.summarise([r for c in grid for r in ab.cell_results(c, c["run_dir"])]), failed


def main(argv=None, train_cell=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if train_cell is None:
        train_cell = chain_train_cell if args.budget in CHAIN_BUDGETS else bc_train_cell
    command = "bash scripts/gm python recipes/ablation.py " + shlex.join(argv)
    rows, failed = run_grid(args, train_cell, command=command)
    if failed:
        names = sorted({c["run_name"] for c in failed})
        raise SystemExit(f"ablation: {len(names)} run(s) failed or did not finish: {', '.join(names)}")
    return rows


if __name__ == "__main__":
    main()

"""The ablation grid of the paper's Table "Ablation study" (``tab:ablation``), as pure functions.

A *variant* is a list of ``recipes/bc_curriculum.py`` arguments (mostly ``--set`` config
overrides); a *cell* is one bc_curriculum run: variant x task x seed, trained once with the
curriculum and evaluated at every horizon (number of sub-tasks) of the grid. ``recipes/ablation.py``
runs the cells; this module names them, decides whether one is finished, and turns their
``eval.json`` files into the paper-style table. Nothing here imports torch or the simulator.
"""
from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

# name -> bc_curriculum arguments, in the paper's table order (tab:ablation; the 2D-token rows are
# the "2D vs 3D memory" rows of its LIBERO / VLABench tables). ``full`` is the recipe's default:
# MLP-modulated eta, soft existence, visibility-aware existence (DESIGN section 5), UMA, 3 views.
# Capacities: the paper's 4K..64K (default 32K) scaled to the tiny recipe's default of 1024.
CAPACITIES = (128, 256, 512, 1024, 2048)
DEFAULT_CAPACITY = 1024

LEARNED = ["--set", "memory.write_rule=learned"]
COVERAGE = [*LEARNED, "--set", "memory.insert_score=coverage", "--set", "policy.insert_weight=gaussian"]
TOKEN2D = ["--set", "policy.memory_type=token2d", "--set", "policy.pointer_goal_memory=False",
           "--set", "policy.lambda_goal_memory_colour=0.0"]
VARIANTS: dict[str, list[str]] = {
    "no_memory": ["--set", "policy.memory=False"],
    # the 2D token bank in place of the Gaussian memory; the pointer's cues that read the 3D memory
    # itself are off (their defaults, named so that a profile that sets them, ``chain``'s, drops them)
    "token2d": TOKEN2D,
    "token2d_merge": [*TOKEN2D, "--set", "memory.token_consolidation=merge"],
    # the "Passive -> active" rows are a cumulative ladder of the learned write's gate: soft existence is
    # off until its own row. The learned write is the config's default and named anyway, so that a budget
    # whose profile writes geometrically (``chain``) runs the ladder on it; its top there is ``learned_write``
    "fixed_eta": [*LEARNED, "--set", "memory.fixed_eta=0.3", "--set", "memory.soft_existence=False"],
    "learned_eta": [*LEARNED, "--set", "memory.eta_mode=evidence", "--set", "memory.soft_existence=False"],
    "mlp_eta": [*LEARNED, "--set", "memory.eta_mode=mlp", "--set", "memory.soft_existence=False"],
    "soft_existence": [*LEARNED, "--set", "memory.eta_mode=mlp", "--set", "memory.soft_existence=True",
                       "--set", "memory.visibility_aware=False"],
    "full": [],
    "decoupled": ["--set", "uma.readout=decoupled"],
    # the same as ``full`` on the default config (so they share its run there); the contrasts of the
    # ``chain`` budget, whose ``full`` is a measured profile with the decoupled readout and the geometric write
    "unified": ["--set", "uma.readout=unified"],
    "learned_write": LEARNED,
    # beyond the paper (session 41's probe s41_scw): the insertion scores a token by the share of its live
    # Gaussians the memory already holds (ops.token_coverage) instead of its matched attention mass, which is
    # about 1 for every token once the memory holds anything; L_insert of stage 3b weighs tokens by their Gaussians
    "learned_write_coverage": COVERAGE,
    # and its existence also fades what a view contradicts, the geometric write's carving (session 42: the stale
    # copy of a moved body goes, so the hidden cube's copies are not handed to the gripper's token)
    "learned_write_carve": [*COVERAGE, "--set", "memory.carve_learned=True"],
    "two_view": ["--cameras", "two_view"],
    **{f"capacity_{n}": ["--set", f"memory.capacity={n}"] for n in CAPACITIES},
}

# The table's layout: (group title or None, [(variant, row label)]), the paper's rows; the reference
# row (``full``) is repeated in each group as the paper does.
LAYOUT: list[tuple[str | None, list[tuple[str, str]]]] = [
    (None, [("no_memory", "no memory (same backbone and heads)")]),
    ("2D vs 3D memory", [("token2d", "2D token memory"), ("token2d_merge", "2D token memory, merged tokens"),
                         ("full", "3D Gaussian memory (full)")]),
    ("Passive → active memory", [
        ("fixed_eta", "+ 3D Gaussian memory (fixed η = 0.3)"),
        ("learned_eta", "+ learned η (active update gate)"),
        ("mlp_eta", "+ MLP-modulated η (full active gate)"),
        ("soft_existence", "+ soft existence management"),
        ("learned_write", "+ visibility-aware existence (the paper's learned write)"),
        ("full", "+ visibility-aware existence (full, default)"),
    ]),
    ("Unified vs decoupled read/write", [("decoupled", "decoupled (separate match + readout)"),
                                         ("unified", "UMA (unified read/write)"),
                                         ("full", "full (the budget's reference)")]),
    ("Learned vs geometric write", [("learned_write", "the paper's learned write stream"),
                                    ("learned_write_coverage", "learned write, coverage insertion score (beyond the paper)"),
                                    ("learned_write_carve", "+ free-space carving of existence (beyond the paper)"),
                                    ("full", "full (the budget's reference)")]),
    ("View count", [("two_view", "2 views"), ("full", "3 views (full, default)")]),
    ("Memory capacity", [(f"capacity_{n}", f"{n} Gaussians" + (" (default)" if n == DEFAULT_CAPACITY else ""))
                         for n in CAPACITIES]),
]

SEP = "__"  # run names: <variant>__<task>__s<seed>


def parse_list(text: str, cast=str) -> list:
    """``"a,b,,c"`` -> ``[cast(a), cast(b), cast(c)]``."""
    return [cast(part.strip()) for part in str(text).split(",") if part.strip()]


def select_variants(spec: str | None) -> list[str]:
    """Variant names from a comma list (``None``/``"all"``: every variant, in table order);
    the result follows the table order whatever the order asked for."""
    if spec is None or spec.strip() in ("", "all"):
        return list(VARIANTS)
    asked = parse_list(spec)
    unknown = [v for v in asked if v not in VARIANTS]
    if unknown:
        raise KeyError(f"unknown ablation variant(s) {unknown}; expected some of {list(VARIANTS)}")
    return [v for v in VARIANTS if v in asked]


def cell_run_name(variant: str, task: str, seed: int) -> str:
    """The bc_curriculum ``--run-name`` of a cell (one run serves all horizons)."""
    return f"{variant}{SEP}{task}{SEP}s{int(seed)}"


def eval_key(task: str, horizon: int) -> str:
    """bc_curriculum's ``eval.json`` key: ``"<env_id>/<num_subtasks>"``."""
    return f"{task}/{int(horizon)}"


def cells(variants, tasks, horizons, seeds) -> list[dict]:
    """One spec per variant x task x seed (variant-major, in the order given): a cell trains once and
    is evaluated at every horizon. Keys: variant, task, seed, horizons, run_name, keys (eval.json)."""
    horizons = tuple(sorted({int(h) for h in horizons}))
    if not horizons:
        raise ValueError("an ablation grid needs at least one horizon")
    out = []
    for variant in variants:
        for task in tasks:
            for seed in seeds:
                out.append(dict(variant=variant, task=task, seed=int(seed), horizons=horizons,
                                run_name=cell_run_name(variant, task, seed),
                                keys=[eval_key(task, h) for h in horizons]))
    return out


def read_json(path) -> dict | None:
    """A JSON file's content (None when missing or unreadable, e.g. half-written)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def read_eval(run_dir) -> dict | None:
    """A run's ``eval.json`` (None when missing or unreadable)."""
    return read_json(Path(run_dir) / "eval.json")


def cell_done(run_dir, keys) -> bool:
    """True when the run's ``eval.json`` exists and has a success rate for every key."""
    results = read_eval(run_dir)
    if not isinstance(results, dict):
        return False
    return all(isinstance(results.get(k), dict) and "success_rate" in results[k] for k in keys)


def cell_results(cell: dict, run_dir) -> list[dict]:
    """Long-format rows (one per horizon) of a finished cell: variant, task, horizon, seed,
    success (0..1), episodes, and how the failed episodes ended where eval.json says
    (``recipes/evaluate.py``'s outcomes; else None): failed_early (a failure condition of the task
    ended the episode, e.g. HiddenBin's touch on the wrong lid) and timed_out (the step limit).
    Horizons missing from eval.json are left out."""
    results = read_eval(run_dir) or {}
    rows = []
    for h, key in zip(cell["horizons"], cell["keys"]):
        if key in results and "success_rate" in results[key]:
            episodes = results[key].get("episodes", [])  # bc_curriculum: the list; recipes/chain.py: a count
            ends = results[key].get("outcomes") or {}
            rows.append(dict(variant=cell["variant"], task=cell["task"], horizon=int(h), seed=int(cell["seed"]),
                             success=float(results[key]["success_rate"]),
                             episodes=episodes if isinstance(episodes, int) else len(episodes),
                             failed_early=ends.get("failed early"), timed_out=ends.get("timed out")))
    return rows


def _mean_std(values: list[float]) -> tuple[float, float]:
    mean = sum(values) / len(values)
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))  # population std over seeds


def summarise(results: list[dict]) -> list[dict]:
    """Mean and std (population, over seeds) of the success rate per variant x task x horizon.

    ``results``: long-format rows (``cell_results``). Returns rows with variant, task, horizon,
    mean, std (0..1), seeds (the count), episodes and successes (totals), and failed_early /
    timed_out summed over the ``ended_seeds`` seeds whose rows say how their failures ended, in
    first-seen order of (variant, task, horizon)."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["variant"], r["task"], int(r["horizon"])), []).append(r)
    rows = []
    for (variant, task, horizon), rs in groups.items():
        mean, std = _mean_std([float(r["success"]) for r in rs])
        ended = [r for r in rs if r.get("failed_early") is not None and r.get("timed_out") is not None]
        rows.append(dict(variant=variant, task=task, horizon=horizon, mean=mean, std=std, seeds=len(rs),
                         episodes=sum(int(r.get("episodes", 0)) for r in rs),
                         successes=sum(round(float(r["success"]) * int(r.get("episodes", 0))) for r in rs),
                         ended_seeds=len(ended), failed_early=sum(int(r["failed_early"]) for r in ended),
                         timed_out=sum(int(r["timed_out"]) for r in ended)))
    return rows


def paired_counts(a: list[bool], b: list[bool]) -> dict:
    """Two variants' outcomes on the same evaluation episodes (the same seeds, in order): how many both
    solved, only ``a``, only ``b``, neither. a, b: one bool per episode, of equal length."""
    if len(a) != len(b):
        raise ValueError(f"paired_counts: the two variants have {len(a)} and {len(b)} episodes; a pair needs the same "
                         "evaluation episodes (the same seeds and count)")
    pairs = list(zip(map(bool, a), map(bool, b)))
    return dict(both=pairs.count((True, True)), only_a=pairs.count((True, False)),
                only_b=pairs.count((False, True)), neither=pairs.count((False, False)))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """McNemar's exact two-sided p-value: under "neither variant is better" each discordant episode
    (solved by one of the two only) is a fair coin, so min(only_a, only_b) is Binomial(n, 1/2) with
    n = only_a + only_b. 1.0 when no episode is discordant."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"mcnemar_exact: expected counts >= 0, got {only_a}, {only_b}")
    n, k = only_a + only_b, min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (0..1) of a success rate from ``successes`` of ``n`` episodes
    (default z: 95%). Unlike the normal approximation it stays inside [0, 1] and is not empty
    at 0 or n successes, the common case here (e.g. a memory-off policy at 0/50)."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: expected 0 <= successes <= n and n > 0, got {successes} of {n}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def row_labels() -> dict[str, str]:
    """variant -> its first row label in ``LAYOUT`` (e.g. for a plot's legend)."""
    labels: dict[str, str] = {}
    for _, entries in LAYOUT:
        for v, label in entries:
            labels.setdefault(v, label)
    return {**labels, "full": "full model"}  # the reference row: each group labels it its own way


def _short(task: str) -> str:
    return task.removeprefix("GM-").removesuffix("-v1")


def markdown_table(rows: list[dict], *, columns=None, budget: str | None = None, failed=(), variants=None) -> str:
    """The paper's table in markdown: rows = variants (grouped and labelled as in tab:ablation),
    columns = task / horizon, cells "mean ± std" success in % over seeds (a single seed: the value
    and "(1 seed)"), "–" where no result exists yet, "failed" for cells in ``failed``
    ((variant, task) pairs); the Δ column is the mean over columns of the difference to
    ``no_memory`` in points (as the paper's Δ), where both have every column. With several tasks
    each task also gets its own Δ (over its horizons), so a variant run on one task only still
    shows its memory benefit there.

    ``columns``: [(task, horizon), ...] (default: those in ``rows``, sorted by task then horizon);
    ``budget``: a line printed above the table (what the numbers were trained and evaluated with);
    ``variants``: the rows to show, with or without results (default: those in ``rows``)."""
    by = {(r["variant"], r["task"], int(r["horizon"])): r for r in rows}
    if columns is None:
        tasks = list(dict.fromkeys(r["task"] for r in rows))
        columns = [(t, h) for t in tasks for h in sorted({int(r["horizon"]) for r in rows if r["task"] == t})]
    columns = [(t, int(h)) for t, h in columns]
    failed = {tuple(f) for f in failed}
    present = list(dict.fromkeys([*(variants or []), *(r["variant"] for r in rows), *(v for v, _ in failed)]))

    def cell(variant, task, h):
        r = by.get((variant, task, h))
        if r is None:
            return "failed" if (variant, task) in failed else "–"
        if r["seeds"] == 1:
            return f"{100 * r['mean']:.1f} (1 seed)"
        return f"{100 * r['mean']:.1f} ± {100 * r['std']:.1f}"

    def delta(variant, cols):
        if variant == "no_memory":
            return "–"
        pairs = [(by.get((variant, t, h)), by.get(("no_memory", t, h))) for t, h in cols]
        if not pairs or any(a is None or b is None for a, b in pairs):
            return "–"
        d = 100 * sum(a["mean"] - b["mean"] for a, b in pairs) / len(pairs)
        return f"{d:+.1f}"

    tasks = list(dict.fromkeys(t for t, _ in columns))
    deltas = [[c for c in columns if c[0] == t] for t in tasks] if len(tasks) > 1 else []
    deltas.append(columns)

    def values(v):
        return [*(cell(v, t, h) for t, h in columns), *(delta(v, cols) for cols in deltas)]

    header = ["configuration", *[f"{_short(t)} k={h}" for t, h in columns],
              *[f"Δ {_short(t)}" for t in tasks if len(tasks) > 1], "Δ"]
    lines = [f"| {' | '.join(header)} |", "|" + "---|" * len(header)]
    empty = [""] * (len(header) - 1)
    groups = []  # the layout's groups that show something beyond the reference row
    for title, entries in LAYOUT:
        entries = [(v, label) for v, label in entries if v in present]
        if entries and (title is None or any(v != "full" for v, _ in entries)):
            groups.append((title, entries))
    if "full" in present and not any(v == "full" for _, entries in groups for v, _ in entries):
        groups.insert(1 if groups and groups[0][0] is None else 0, (None, [("full", "full model (default)")]))
    laid_out = {v for _, entries in groups for v, _ in entries}
    for title, entries in groups:
        if title is not None:
            lines.append(f"| *{title}* | {' | '.join(empty)} |")
        for v, label in entries:
            name = f"{'&nbsp;&nbsp;' if title else ''}{label} (`{v}`)"
            lines.append(f"| {name} | {' | '.join(values(v))} |")
    for v in present:  # variants outside the paper's layout
        if v not in laid_out:
            lines.append(f"| `{v}` | {' | '.join(values(v))} |")
    table = "\n".join(lines)
    return f"{budget}\n\n{table}\n" if budget else table + "\n"


def failure_table(rows: list[dict], *, columns, variants) -> str:
    """How the failed episodes ended, in markdown: rows = ``variants`` that have any such count,
    columns = ``columns`` [(task, horizon)], cells "early / timed out" (episodes, summed over the seeds
    that recorded them; "(n of m seeds)" when fewer seeds did than have a success rate), "–" where
    none did. ``rows``: ``summarise``'s. Where a failure condition needs the memory (HiddenBin's
    wrong lid), its share says what the success rate alone does not."""
    by = {(r["variant"], r["task"], int(r["horizon"])): r for r in rows}
    shown = [v for v in variants if any(by.get((v, t, h), {}).get("ended_seeds") for t, h in columns)]
    if not shown:
        return ""

    def cell(v, t, h):
        r = by.get((v, t, h))
        if not r or not r.get("ended_seeds"):
            return "–"
        part = f" ({r['ended_seeds']} of {r['seeds']} seeds)" if r["ended_seeds"] < r["seeds"] else ""
        return f"{r['failed_early']} / {r['timed_out']}{part}"

    header = ["configuration", *[f"{_short(t)} k={h}" for t, h in columns]]
    lines = [f"| {' | '.join(header)} |", "|" + "---|" * len(header)]
    lines += [f"| `{v}` | {' | '.join(cell(v, t, h) for t, h in columns)} |" for v in shown]
    return "\n".join(lines) + "\n"


def write_csv(path, rows: list[dict]) -> None:
    """Rows (dicts; the union of their keys, first-seen order) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = list(dict.fromkeys(k for r in rows for k in r))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


# The committed record of finished cells (docs/ablation_results.csv): runs live on one machine, the
# record travels with the repository, so a table written on a fresh machine keeps the earlier cells.
RECORD_FIELDS = ("budget", "variant", "run", "task", "horizon", "seed", "success", "successes", "episodes",
                 "wall_min", "written", "failed_early", "timed_out")
OPTIONAL_FIELDS = ("wall_min", "failed_early", "timed_out")  # empty in rows recorded before they existed
INT_FIELDS = ("horizon", "seed", "successes", "episodes", "failed_early", "timed_out")
FLOAT_FIELDS = ("success", "wall_min")


def read_record(path) -> list[dict]:
    """The rows of a results record (``RECORD_FIELDS``; ``[]`` if the file does not exist), typed:
    horizon, seed, successes, episodes, failed_early, timed_out int; success, wall_min float (each
    of ``OPTIONAL_FIELDS`` may be None), in ``RECORD_FIELDS`` order.
    Raises ValueError naming the file, the row and the missing field or the bad value."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    with open(path, newline="") as f:
        for i, raw in enumerate(csv.DictReader(f), start=2):  # line 1 is the header
            missing = [k for k in RECORD_FIELDS if k not in OPTIONAL_FIELDS and not raw.get(k)]
            if missing:
                raise ValueError(f"{path}, line {i}: missing {missing} (expected the fields {list(RECORD_FIELDS)})")
            row = {k: raw.get(k) or None for k in RECORD_FIELDS}  # RECORD_FIELDS order; "" -> None
            row.update({k: v for k, v in raw.items() if k not in RECORD_FIELDS})  # columns beyond them are kept
            try:
                for fields, kind in ((INT_FIELDS, int), (FLOAT_FIELDS, float)):
                    row.update({k: kind(row[k]) for k in fields if row[k] is not None})
            except ValueError as err:
                raise ValueError(f"{path}, line {i}: {err} ({', '.join(INT_FIELDS)} are integers; success in 0..1)") from None
            if not 0.0 <= row["success"] <= 1.0:
                raise ValueError(f"{path}, line {i}: success={row['success']}, expected a rate in 0..1")
            rows.append(row)
    return rows


def record_key(r: dict) -> tuple:
    """What identifies a record row: budget, variant, task, horizon, seed."""
    return r["budget"], r["variant"], r["task"], int(r["horizon"]), int(r["seed"])


def merge_record(record: list[dict], results: list[dict]) -> list[dict]:
    """The record updated with this machine's ``results`` (rows with every ``RECORD_FIELDS`` key):
    a result replaces the recorded row of the same budget, variant, task, horizon and seed; recorded
    rows this machine has no result for are kept (their runs were on another machine); a result equal
    to its recorded row (success and episodes) keeps the row's ``written`` date. Order: the record's
    rows first (replaced in place), then new ones; fields in ``RECORD_FIELDS`` order."""
    new = {record_key(r): {k: r.get(k) for k in RECORD_FIELDS} for r in results}

    def updated(old: dict) -> dict:
        r = new.pop(record_key(old), None)
        if r is None:
            return old
        same = math.isclose(float(r["success"]), float(old["success"])) and int(r["episodes"]) == int(old["episodes"])
        return {**r, "written": old["written"]} if same else r

    merged = [updated(r) for r in record]
    return merged + list(new.values())


BEGIN, END = "<!-- ablation:begin -->", "<!-- ablation:end -->"


def replace_block(text: str, block: str, begin: str = BEGIN, end: str = END) -> str:
    """``text`` with everything between the ``begin`` and ``end`` markers replaced by ``block``
    (the markers stay; the rest of the text is untouched). Raises ValueError unless each marker
    occurs exactly once, ``begin`` first."""
    if text.count(begin) != 1 or text.count(end) != 1:
        raise ValueError(f"expected exactly one {begin!r} and one {end!r} marker")
    head, rest = text.split(begin)
    if end not in rest:
        raise ValueError(f"{end!r} comes before {begin!r}")
    _, tail = rest.split(end)
    return f"{head}{begin}\n{block.strip()}\n{end}{tail}"

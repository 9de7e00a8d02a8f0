"""The ablation grid (gm_rl.ablation, recipes/ablation.py): pure functions on synthetic results,
the grid's resumability with an injected fake cell runner, and one real end-to-end smoke grid."""
import importlib.util
import json
import sys
from pathlib import Path

import pytest

from gm_rl import ablation as ab

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "ablation.py"
HB = "GM-HiddenBin-v1"


def load_recipe():
    spec = importlib.util.spec_from_file_location("ablation_recipe", RECIPE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


# ---- pure functions ---------------------------------------------------------------------------
def test_variants_names_order_and_overrides():
    names = list(ab.VARIANTS)
    assert names[:14] == ["no_memory", "token2d", "token2d_merge", "fixed_eta", "learned_eta", "mlp_eta",
                          "soft_existence", "full", "decoupled", "unified", "learned_write", "learned_write_coverage",
                          "learned_write_carve", "two_view"]
    assert names[14:] == [f"capacity_{n}" for n in (128, 256, 512, 1024, 2048)]
    assert ab.VARIANTS["full"] == []
    assert ab.VARIANTS["two_view"] == ["--cameras", "two_view"]
    assert ab.VARIANTS["capacity_512"] == ["--set", "memory.capacity=512"]
    for args in ab.VARIANTS.values():  # "--set" always followed by section.field=value
        for flag, value in zip(args[::2], args[1::2]):
            assert flag.startswith("--") and (flag != "--set" or ("=" in value and "." in value.split("=")[0]))
    assert ab.select_variants("full,no_memory") == ["no_memory", "full"]  # table order
    assert ab.select_variants("all") == names
    with pytest.raises(KeyError, match="nope"):
        ab.select_variants("full,nope")


def test_cells_one_per_variant_task_seed_with_every_horizon():
    grid = ab.cells(["no_memory", "full"], [HB, "GM-PutBack-v1"], [10, 2, 5], [0, 1])
    assert len(grid) == 2 * 2 * 2
    c = grid[0]
    assert (c["variant"], c["task"], c["seed"], c["horizons"]) == ("no_memory", HB, 0, (2, 5, 10))
    assert c["run_name"] == ab.cell_run_name("no_memory", HB, 0) == "no_memory__GM-HiddenBin-v1__s0"
    assert c["keys"] == [f"{HB}/2", f"{HB}/5", f"{HB}/10"]
    assert len({g["run_name"] for g in grid}) == len(grid)
    with pytest.raises(ValueError):
        ab.cells(["full"], [HB], [], [0])


def test_cell_done(tmp_path):
    keys = [f"{HB}/2", f"{HB}/5"]
    assert not ab.cell_done(tmp_path, keys)  # no eval.json
    (tmp_path / "eval.json").write_text("{ half written")
    assert not ab.cell_done(tmp_path, keys)
    (tmp_path / "eval.json").write_text(json.dumps({f"{HB}/2": {"success_rate": 0.5, "episodes": []}}))
    assert not ab.cell_done(tmp_path, keys)  # a horizon missing
    assert ab.cell_done(tmp_path, keys[:1])
    (tmp_path / "eval.json").write_text(json.dumps({k: {"success_rate": 0.0} for k in keys}))
    assert ab.cell_done(tmp_path, keys)


def _rows():
    out = []
    for variant, base in (("no_memory", 0.2), ("full", 0.6), ("fixed_eta", 0.4)):
        for seed, jitter in enumerate((-0.1, 0.0, 0.1)):
            for h, drop in ((2, 0.0), (5, 0.2)):
                out.append(dict(variant=variant, task=HB, horizon=h, seed=seed, success=base + jitter - drop, episodes=10))
    return out


def test_summarise_mean_std_over_seeds():
    rows = ab.summarise(_rows())
    assert len(rows) == 3 * 2
    full2 = next(r for r in rows if r["variant"] == "full" and r["horizon"] == 2)
    assert full2["mean"] == pytest.approx(0.6)
    assert full2["std"] == pytest.approx((2 * 0.1 ** 2 / 3) ** 0.5)  # population std of -0.1, 0, 0.1
    assert (full2["seeds"], full2["episodes"], full2["successes"]) == (3, 30, 5 + 6 + 7)


def test_failure_counts_are_read_summed_over_the_seeds_that_recorded_them_and_tabled(tmp_path):
    cell = ab.cells(["no_memory"], [HB], [2, 3], [1])[0]
    (tmp_path / "eval.json").write_text(json.dumps({  # recipes/chain.py's eval.json: evaluate.py's outcomes
        f"{HB}/2": {"success_rate": 0.92, "episodes": 50, "outcomes": {"succeeded": 46, "failed early": 3, "timed out": 1}},
        f"{HB}/3": {"success_rate": 0.46, "episodes": 50}}))  # a run from before outcomes were kept
    two, three = ab.cell_results(cell, tmp_path)
    assert (two["failed_early"], two["timed_out"]) == (3, 1) and three["failed_early"] is None
    seed0 = dict(two, seed=0, success=0.64, failed_early=4, timed_out=14)
    rows = ab.summarise([two, seed0, three, dict(three, seed=0)])
    r2, r3 = rows
    assert (r2["ended_seeds"], r2["failed_early"], r2["timed_out"]) == (2, 7, 15) and r3["ended_seeds"] == 0
    table = ab.failure_table(rows, columns=[(HB, 2), (HB, 3)], variants=["no_memory", "full"])
    assert table.splitlines()[0] == "| configuration | HiddenBin k=2 | HiddenBin k=3 |"
    assert table.splitlines()[2] == "| `no_memory` | 7 / 15 | – |"  # `full` has no counts: no row
    assert len(table.splitlines()) == 3
    one = ab.summarise([two, dict(seed0, failed_early=None, timed_out=None)])
    assert "3 / 1 (1 of 2 seeds)" in ab.failure_table(one, columns=[(HB, 2)], variants=["no_memory"])
    assert ab.failure_table(ab.summarise([three]), columns=[(HB, 3)], variants=["no_memory"]) == ""


def test_wilson_interval():
    lo, hi = ab.wilson_interval(0, 50)
    assert lo == 0.0 and hi == pytest.approx(0.0713, abs=1e-4)  # not empty at 0 successes
    lo, hi = ab.wilson_interval(47, 50)
    assert (lo, hi) == (pytest.approx(0.8378, abs=1e-4), pytest.approx(0.9794, abs=1e-4))
    assert ab.wilson_interval(3, 50)[0] == pytest.approx(1 - hi) and ab.wilson_interval(3, 50)[1] == pytest.approx(1 - lo)
    for bad in ((1, 0), (-1, 10), (11, 10)):
        with pytest.raises(ValueError, match="successes <= n"):
            ab.wilson_interval(*bad)


def test_success_by_horizon_plot(tmp_path):
    from gm_rl.plots import plot_success_by_horizon

    rows = ab.summarise(_rows())
    path = plot_success_by_horizon(rows, str(tmp_path / "s.png"), labels=ab.row_labels(), title="t")
    assert Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert ab.row_labels()["no_memory"].startswith("no memory")
    with pytest.raises(ValueError, match="no rows"):
        plot_success_by_horizon([], str(tmp_path / "e.png"))


def test_success_by_horizon_styles_one_colour_and_legend_entry_per_variant():
    """A task listing the variants in another order (or lacking one) keeps each variant's colour;
    the legend names the seed range where tasks differ (the figure once swapped colours between panels)."""
    from gm_rl.plots import success_by_horizon_styles

    rows = [dict(variant="no_memory", task="GM-PutBack-v1", seeds=1), dict(variant="full", task="GM-PutBack-v1", seeds=2),
            dict(variant="unified", task="GM-PutBack-v1", seeds=2), dict(variant="full", task=HB, seeds=1),
            dict(variant="no_memory", task=HB, seeds=1)]
    styles = success_by_horizon_styles(rows, labels={"full": "full model"})
    assert styles == {"no_memory": ("C0", "no_memory (1 seed)"), "full": ("C1", "full model (1-2 seeds)"),
                      "unified": ("C2", "unified (2 seeds)")}


def test_markdown_table_paper_format():
    rows = ab.summarise(_rows())
    table = ab.markdown_table(rows, budget="Budget `cpu`: ...")
    lines = table.splitlines()
    assert lines[0] == "Budget `cpu`: ..."
    assert lines[2] == "| configuration | HiddenBin k=2 | HiddenBin k=5 | Δ |"
    body = "\n".join(lines[4:])
    nomem = next(l for l in lines if l.startswith("| no memory"))
    assert "20.0 ± 8.2" in nomem and nomem.endswith("| – |")
    fixed = next(l for l in lines if "`fixed_eta`" in l)
    assert "fixed η = 0.3" in fixed and "40.0 ± 8.2" in fixed and "20.0 ± 8.2" in fixed and fixed.endswith("| +20.0 |")
    # table order: no memory, then the passive -> active group ending with the full model
    order = [v for v in ("no_memory", "fixed_eta", "full") if f"`{v}`" in body]
    assert order == ["no_memory", "fixed_eta", "full"]
    assert body.index("*Passive → active memory*") < body.index("`fixed_eta`")
    assert "Memory capacity" not in body  # groups without results are left out
    full = [l for l in lines if "`full`" in l]
    assert len(full) == 1 and full[0].endswith("| +40.0 |")

    one_seed = ab.summarise([r for r in _rows() if r["seed"] == 0])
    t = ab.markdown_table(one_seed, columns=[(HB, 2), (HB, 10)], variants=["no_memory", "full", "capacity_256"],
                          failed=[("capacity_256", HB)])
    assert "10.0 (1 seed)" in t and "| – |" in t
    cap = next(l for l in t.splitlines() if "`capacity_256`" in l)
    assert cap.count("failed") == 2
    only_full = ab.markdown_table([r for r in rows if r["variant"] == "full"])
    assert "`full`" in only_full  # the reference row alone still shows


def test_markdown_table_per_task_delta_with_several_tasks():
    """Two tasks: each gets its own Δ column beside the overall one, so a variant run on one task only
    (``fixed_eta`` below) still shows its benefit there while its overall Δ stays "–"."""
    rows = _rows() + [{**r, "task": "GM-PutBack-v1", "success": r["success"] / 2}
                      for r in _rows() if r["variant"] != "fixed_eta"]
    lines = ab.markdown_table(ab.summarise(rows)).splitlines()
    assert lines[0] == ("| configuration | HiddenBin k=2 | HiddenBin k=5 | PutBack k=2 | PutBack k=5 "
                        "| Δ HiddenBin | Δ PutBack | Δ |")
    assert lines[1].count("---|") == 8
    full = next(l for l in lines if "`full`" in l)
    assert full.endswith("| +40.0 | +20.0 | +30.0 |")
    fixed = next(l for l in lines if "`fixed_eta`" in l)
    assert fixed.endswith("| – | – | +20.0 | – | – |")
    title = next(l for l in lines if l.startswith("| *"))
    assert title.count("|") == lines[0].count("|")  # the group title row spans every column


def test_write_csv_and_results_block(tmp_path):
    ab.write_csv(tmp_path / "r.csv", [dict(a=1, b=2), dict(a=3, c=4)])
    assert (tmp_path / "r.csv").read_text().splitlines() == ["a,b,c", "1,2,", "3,,4"]
    text = "# Results\n\nbefore\n\n## Ablations (issue 6)\n\ncmd\n\n<!-- ablation:begin -->\nold\n<!-- ablation:end -->\nafter\n"
    new = ab.replace_block(text, "| t |\n")
    assert new == text.replace("old", "| t |")
    assert ab.replace_block(new, "again") == text.replace("old", "again")
    with pytest.raises(ValueError):
        ab.replace_block("no markers", "x")
    with pytest.raises(ValueError):
        ab.replace_block(f"{ab.END} {ab.BEGIN}", "x")


def _record_row(variant, horizon, success, episodes=10, written="2026-01-01", **kw):
    return dict(dict(budget="smoke", variant=variant, run=variant, task=HB, horizon=horizon, seed=0, success=success,
                     successes=round(success * episodes), episodes=episodes, wall_min=None, written=written,
                     failed_early=None, timed_out=None), **kw)


def test_results_record_roundtrip_merge_and_errors(tmp_path):
    path = tmp_path / "rec.csv"
    assert ab.read_record(path) == []
    old = [_record_row("full", 2, 0.5), _record_row("full", 5, 0.2), _record_row("full", 2, 0.9, budget="cpu")]
    ab.write_csv(path, old)
    assert ab.read_record(path) == old  # typed back: ints, floats, a blank wall time and failure counts as None
    ended = [_record_row("full", 3, 0.4, failed_early=4, timed_out=2, wall_min=61.5)]
    ab.write_csv(tmp_path / "ended.csv", ended)
    assert ab.read_record(tmp_path / "ended.csv") == ended
    before = tmp_path / "before.csv"  # a record written before the failure counts existed
    before.write_text("budget,variant,run,task,horizon,seed,success,successes,episodes,wall_min,written\n"
                      f"smoke,full,full,{HB},2,0,0.5,5,10,,2026-01-01\n")
    assert ab.read_record(before) == old[:1]
    merged = ab.merge_record(ab.read_record(path), [_record_row("full", 2, 0.5, written="2026-02-02"),
                                                   _record_row("full", 5, 0.4, written="2026-02-02"),
                                                   _record_row("no_memory", 2, 0.1, written="2026-02-02")])
    assert [(r["budget"], r["variant"], r["horizon"], r["success"], r["written"]) for r in merged] == [
        ("smoke", "full", 2, 0.5, "2026-01-01"),  # the same result keeps its date
        ("smoke", "full", 5, 0.4, "2026-02-02"),  # a new result replaces it
        ("cpu", "full", 2, 0.9, "2026-01-01"),  # another budget's row is untouched
        ("smoke", "no_memory", 2, 0.1, "2026-02-02")]
    (tmp_path / "bad.csv").write_text(path.read_text().replace("0.2", "1.5"))
    with pytest.raises(ValueError, match="line 3: success=1.5"):
        ab.read_record(tmp_path / "bad.csv")
    (tmp_path / "bad.csv").write_text(path.read_text().replace(",5,0,", ",five,0,"))
    with pytest.raises(ValueError, match="line 3:.*five"):
        ab.read_record(tmp_path / "bad.csv")
    (tmp_path / "bad.csv").write_text(path.read_text().replace("smoke,full,full", "smoke,,full", 1))
    with pytest.raises(ValueError, match=r"line 2: missing \['variant'\]"):
        ab.read_record(tmp_path / "bad.csv")


# ---- the grid with a fake cell runner -------------------------------------------------------
class FakeTrainer:
    """Stands in for bc_curriculum.main: writes checkpoint.pt, then eval.json; can be 'killed'."""

    def __init__(self, bc, kill_at=None):
        self.bc, self.kill_at, self.calls, self.resumed = bc, kill_at, [], []

    def __call__(self, argv):
        a = self.bc.parse_args(argv)
        run = Path(a.out) / a.run_name
        run.mkdir(parents=True, exist_ok=True)
        self.calls.append(a.run_name)
        if (run / "checkpoint.pt").exists():
            self.resumed.append(a.run_name)
        (run / "checkpoint.pt").write_text("ckpt")
        if len(self.calls) == self.kill_at:
            raise KeyboardInterrupt  # killed mid-cell, after its checkpoint
        results = {f"{a.env_ids}/{k}": {"success_rate": (a.seed + k) % 3 / 2, "episodes": [{}] * a.eval_episodes}
                   for k in map(int, a.eval_subtasks.split(","))}
        (run / "eval.json").write_text(json.dumps(results))
        return results


def _argv(tmp_path, *extra):
    return ["--budget", "smoke", "--variants", "no_memory,fixed_eta,full", "--tasks", HB, "--horizons", "2,5",
            "--seeds", "0,1", "--out", str(tmp_path / "abl"), "--demo-dir", str(tmp_path / "demos"), *extra]


def test_killed_grid_resumes_without_recomputing_finished_cells(tmp_path):
    recipe = load_recipe()
    bc = recipe.load_bc()
    fake = FakeTrainer(bc, kill_at=3)
    with pytest.raises(KeyboardInterrupt):
        recipe.main(_argv(tmp_path), train_cell=fake)
    first = list(fake.calls)
    assert len(first) == 3
    out = tmp_path / "abl"
    assert (out / "table.md").exists() and len((out / "results.csv").read_text().splitlines()) == 1 + 2 * 2

    report = FakeTrainer(bc)  # the outputs of what finished, nothing run (the killed cell stays as it is)
    recipe.main(_argv(tmp_path, "--report-only"), train_cell=report)
    assert report.calls == [] and "Cells finished on this machine: 2/6" in (out / "table.md").read_text()

    fake2 = FakeTrainer(bc)
    rows = recipe.main(_argv(tmp_path), train_cell=fake2)
    assert fake2.calls[0] == first[2] and fake2.resumed == [first[2]]  # the killed cell resumes
    assert not set(fake2.calls) & set(first[:2])  # finished cells are not recomputed
    assert len(fake2.calls) == 3 * 2 - 2
    assert len(rows) == 3 * 2  # variant x horizon
    info = json.loads((out / "smoke" / first[2] / "cell.json").read_text())
    assert [s["status"] for s in info["sessions"]] == ["interrupted", "done"]

    fake3 = FakeTrainer(bc)
    recipe.main(_argv(tmp_path), train_cell=fake3)
    assert fake3.calls == []  # everything done
    table = (out / "table.md").read_text()
    assert table.startswith("Budget `smoke`") and "mean nothing" in table and "Cells finished on this machine: 6/6" in table
    assert "HiddenBin k=5" in table and "`fixed_eta`" in table
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert csv_lines[0].startswith("budget,variant,run,task,horizon,seed,success") and len(csv_lines) == 1 + 3 * 2 * 2
    import csv
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert all(Path(r["run_dir"]).name == ab.cell_run_name(r["run"], r["task"], int(r["seed"])) for r in rows)


def test_more_horizons_later_reevaluates_and_other_arguments_are_refused(tmp_path):
    recipe = load_recipe()
    bc = recipe.load_bc()
    recipe.main(_argv(tmp_path, "--seeds", "0", "--variants", "full"), train_cell=FakeTrainer(bc))
    fake = FakeTrainer(bc)  # a horizon the cell lacks: the same run again (it resumes, then evaluates)
    recipe.main(_argv(tmp_path, "--seeds", "0", "--variants", "full", "--horizons", "2,5,10"), train_cell=fake)
    assert fake.resumed == [ab.cell_run_name("full", HB, 0)]
    fake = FakeTrainer(bc)
    recipe.main(_argv(tmp_path, "--seeds", "0", "--variants", "full", "--horizons", "5"), train_cell=fake)
    assert fake.calls == []  # a subset of what it has
    with pytest.raises(SystemExit, match="other arguments"):  # another training budget in the same folder
        recipe.main(_argv(tmp_path, "--seeds", "0", "--variants", "full", "--iterations", "3"), train_cell=fake)
    assert fake.calls == []


def test_variants_with_the_same_config_share_one_run(tmp_path):
    recipe = load_recipe()
    bc = recipe.load_bc()
    fake = FakeTrainer(bc)
    recipe.main(_argv(tmp_path, "--variants", "full,capacity_1024,capacity_512", "--seeds", "0"), train_cell=fake)
    assert sorted(fake.calls) == sorted([ab.cell_run_name("full", HB, 0), ab.cell_run_name("capacity_512", HB, 0)])
    table = (tmp_path / "abl" / "table.md").read_text()
    cap = next(l for l in table.splitlines() if "`capacity_1024`" in l)
    full = next(l for l in table.splitlines() if "`full`" in l)
    assert cap.split("|")[2:4] == full.split("|")[2:4]


def test_unknown_override_stops_before_training(tmp_path, monkeypatch):
    recipe = load_recipe()
    monkeypatch.setitem(ab.VARIANTS, "bogus", ["--set", "memory.no_such_field=1"])
    fake = FakeTrainer(recipe.load_bc())
    with pytest.raises(SystemExit, match=r"(?s)variant 'bogus'.*memory\.no_such_field"):
        recipe.main(_argv(tmp_path, "--variants", "full,bogus"), train_cell=fake)
    assert fake.calls == []
    monkeypatch.setitem(ab.VARIANTS, "bogus", ["--set", "memory.eta_mode=typo"])
    with pytest.raises(SystemExit, match=r"(?s)variant 'bogus'.*eta_mode"):
        recipe.main(_argv(tmp_path, "--variants", "bogus"), train_cell=fake)
    with pytest.raises(SystemExit, match="no dataset"):  # --no-collect needs the demonstrations
        recipe.main(_argv(tmp_path, "--no-collect"), train_cell=fake)
    assert fake.calls == []
    with pytest.raises(SystemExit):
        recipe.parse_args(["--seed", "3"])  # set per cell


def test_failed_cell_does_not_stop_the_grid(tmp_path):
    recipe = load_recipe()
    bc = recipe.load_bc()
    fake = FakeTrainer(bc)

    def flaky(argv):
        if "no_memory" in bc.parse_args(argv).run_name:
            raise RuntimeError("boom")
        return fake(argv)

    with pytest.raises(SystemExit, match="failed"):
        recipe.main(_argv(tmp_path, "--seeds", "0"), train_cell=flaky)
    assert len(fake.calls) == 2
    row = next(l for l in (tmp_path / "abl" / "table.md").read_text().splitlines() if l.startswith("| no memory"))
    assert "failed" in row


def test_write_results_replaces_only_the_block(tmp_path):
    recipe = load_recipe()
    md = tmp_path / "RESULTS.md"
    md.write_text(f"# R\n\nkeep\n\n## Ablations (issue 6)\n\n{ab.BEGIN}\nNot run yet.\n{ab.END}\n")
    recipe.main(_argv(tmp_path, "--seeds", "0", "--write-results", "--results-md", str(md)),
                train_cell=FakeTrainer(recipe.load_bc()))
    text = md.read_text()
    assert text.startswith("# R\n\nkeep\n\n## Ablations (issue 6)\n\n" + ab.BEGIN)
    assert "Not run yet" not in text and "Budget `smoke`" in text and "recipes/ablation.py" in text
    assert text.endswith(ab.END + "\n")
    assert f"]({recipe.FIGURE})" in text and (tmp_path / recipe.FIGURE).read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "abl" / "success_by_horizon.png").exists()


def test_write_results_keeps_the_record_of_runs_on_another_machine(tmp_path):
    """A grid on a fresh machine (earlier run folders gone) keeps the recorded rows in the block and the
    figure, and replaces a recorded row with the result finished here."""
    recipe = load_recipe()
    md = tmp_path / "RESULTS.md"
    md.write_text(f"# R\n\n{ab.BEGIN}\nNot run yet.\n{ab.END}\n")
    other_seed = [_record_row("token2d", h, 0.3, seed=7) for h in (2, 5)]  # a variant and seed not in this grid
    stale = _record_row("full", 2, 0.99)  # this grid's own cell: the new result must win
    ab.write_csv(tmp_path / recipe.RECORD, [*other_seed, stale, _record_row("full", 2, 0.5, budget="cpu")])
    recipe.main(_argv(tmp_path, "--variants", "full", "--seeds", "0", "--write-results", "--results-md", str(md)),
                train_cell=FakeTrainer(recipe.load_bc()))
    record = ab.read_record(tmp_path / recipe.RECORD)
    smoke = {(r["variant"], r["seed"], r["horizon"]): r["success"] for r in record if r["budget"] == "smoke"}
    assert smoke == {("token2d", 7, 2): 0.3, ("token2d", 7, 5): 0.3, ("full", 0, 2): 1.0, ("full", 0, 5): 1.0}
    assert [r["success"] for r in record if r["budget"] == "cpu"] == [0.5]
    assert all(r["run"] == "full" and r["wall_min"] is not None for r in record if r["variant"] == "full"
               and r["budget"] == "smoke")
    text = md.read_text()
    token_row = next(line for line in text.splitlines() if "(`token2d`)" in line)
    assert "30.0 (1 seed)" in token_row
    assert "training seeds [0, 7]" in text and "2 rows of 1 cells (`token2d` HiddenBin s7)" in text
    assert f"[`{recipe.RECORD}`]({recipe.RECORD})" in text and "99.0" not in text
    recipe.main(_argv(tmp_path, "--variants", "full", "--seeds", "0", "--report-only", "--write-results",
                      "--results-md", str(md)), train_cell=FakeTrainer(recipe.load_bc()))
    assert ab.read_record(tmp_path / recipe.RECORD) == record  # nothing new: the record and its dates stay


# ---- the chain budget: cells are recipes/chain.py runs ------------------------------------------
PB = "GM-PutBack-v1"


def _chain_argv(tmp_path, *extra):
    return ["--budget", "chain", "--variants", "full,decoupled,unified", "--tasks", PB, "--horizons", "2,3",
            "--seeds", "0", "--out", str(tmp_path / "abl"), "--demo-dir", str(tmp_path / "demos"), *extra]


class FakeChain:
    """Stands in for chain.main: writes chain.py's eval.json (episodes as a count) with chain.eval_summary."""

    def __init__(self, chain):
        self.chain, self.calls = chain, []

    def __call__(self, argv):
        a = self.chain.parse_args(argv)
        home = Path(a.chain_dir) / a.run_name
        home.mkdir(parents=True, exist_ok=True)
        self.calls.append(a)
        on = ["policy.pointer_filter=0.8"]
        record = dict(evals=[dict(num_subtasks=int(k), overrides=on, sha256="x", success_rate=0.5 + 0.1 * int(k),
                                  episodes=a.eval_episodes, outcomes={"failed early": int(k), "timed out": 1})
                             for k in a.eval_subtasks.split(",")])
        (home / "eval.json").write_text(json.dumps(self.chain.eval_summary(a.env_id, record, "x", on)))
        (home / "chain.json").write_text(json.dumps(dict(record, seconds={"2 behaviour cloning": 600.0})))


def test_chain_budget_cells_are_chains_with_the_profile_and_share_identical_runs(tmp_path):
    recipe = load_recipe()
    fake = FakeChain(recipe.load_chain())
    rows = recipe.main(_chain_argv(tmp_path), train_cell=fake)
    # the profile already has the decoupled readout: `decoupled` is `full`'s run, `unified` its own
    assert sorted(a.run_name for a in fake.calls) == sorted(ab.cell_run_name(v, PB, 0) for v in ("full", "unified"))
    a = next(a for a in fake.calls if a.run_name.startswith("unified"))
    assert (a.profile, a.demos, a.demo_subtasks, a.dagger_rounds, a.cue_iterations, a.steps_per_subtask) == \
        ("putback", 240, "2,3,3", 1, 0, 60)
    assert a.overrides == ["uma.readout=unified"] and (a.eval_episodes, a.eval_memory_off, a.seed) == (50, False, 0)
    assert Path(a.chain_dir) == tmp_path / "abl" / "chain" and Path(a.out) == tmp_path / "abl" / "chain" / "runs"
    by = {(r["variant"], r["horizon"]): r for r in rows}
    assert by["decoupled", 3]["mean"] == by["full", 3]["mean"] == pytest.approx(0.8)
    assert by["unified", 2]["episodes"] == 50  # chain.py's count of episodes, read as such
    table = (tmp_path / "abl" / "table.md").read_text()
    assert table.startswith("Budget `chain`") and "profile `putback`" in table and "PutBack k=3" in table
    assert "`unified`" in table and "Cells finished on this machine: 3/3 (2 runs, 20.0 min" in table  # chain.json's minutes
    assert "How the failed episodes ended" in table and "| `unified` | 2 / 1 | 3 / 1 |" in table  # evaluate.py's outcomes
    fake.calls.clear()
    recipe.main(_chain_argv(tmp_path), train_cell=fake)
    assert fake.calls == []  # finished cells are never recomputed


@pytest.mark.parametrize("variant, match", [
    ("token2d", "ghost bank"),  # PutBack's goal pointer points at the 3D memory's ghost bank
    ("learned_write", "geometric"),  # PutBack's ghost bank is replayed through the geometric write
    ("fixed_eta", "geometric"),  # so is every rung of the eta ladder, which names the learned write
    ("learned_write_coverage", "geometric"),
    ("learned_write_carve", "geometric"),
])
def test_chain_budget_refuses_variants_it_cannot_run_before_training(tmp_path, variant, match):
    recipe = load_recipe()
    fake = FakeChain(recipe.load_chain())
    with pytest.raises(SystemExit, match=match):
        recipe.main(_chain_argv(tmp_path, "--variants", f"full,{variant}"), train_cell=fake)
    assert fake.calls == []


def test_chain_budget_runs_two_views_as_a_chain_of_its_own_and_refuses_flags_chain_py_lacks(tmp_path, monkeypatch):
    recipe = load_recipe()
    fake = FakeChain(recipe.load_chain())
    recipe.main(_chain_argv(tmp_path, "--variants", "full,two_view", "--tasks", HB), train_cell=fake)
    by = {a.run_name.split(ab.SEP)[0]: a for a in fake.calls}
    assert set(by) == {"full", "two_view"}  # another rig: another run (its demonstrations too)
    assert by["two_view"].cameras == "two_view" and by["full"].cameras == "three_view"
    monkeypatch.setitem(ab.VARIANTS, "long_bc", ["--pretrain-iterations", "9"])
    with pytest.raises(SystemExit, match="--pretrain-iterations"):  # a bc_curriculum flag chain.py does not take
        recipe.main(_chain_argv(tmp_path, "--variants", "full,long_bc", "--tasks", HB), train_cell=fake)


def test_chain_budget_runs_the_eta_ladder_and_the_2d_memory_on_hiddenbin_and_refuses_a_gate_the_geometric_write_ignores(tmp_path):
    recipe = load_recipe()
    fake = FakeChain(recipe.load_chain())
    argv = _chain_argv(tmp_path, "--variants", "fixed_eta,learned_write,learned_write_coverage,token2d",
                         "--tasks", HB)
    recipe.main(argv, train_cell=fake)
    by = {a.run_name.split(ab.SEP)[0]: a for a in fake.calls}
    assert by["token2d"].overrides == ["policy.memory_type=token2d", "policy.pointer_goal_memory=False",
                                       "policy.lambda_goal_memory_colour=0.0"]  # the 3D memory's own cue off
    assert by["fixed_eta"].overrides == ["memory.write_rule=learned", "memory.fixed_eta=0.3", "memory.soft_existence=False"]
    assert by["learned_write"].overrides == ["memory.write_rule=learned"] and by["fixed_eta"].profile == "hiddenbin"
    assert by["learned_write_coverage"].overrides == ["memory.write_rule=learned", "memory.insert_score=coverage",
                                                      "policy.insert_weight=gaussian"]
    fake.calls.clear()
    with pytest.raises(SystemExit, match="does not use"):  # a gate passed through to the profile's geometric write
        recipe.main(_chain_argv(tmp_path, "--variants", "full", "--tasks", HB, "--set", "memory.fixed_eta=0.3"),
                    train_cell=fake)
    assert fake.calls == []


def test_chain_budget_refuses_a_task_without_a_measured_chain(tmp_path, capsys):
    recipe = load_recipe()
    with pytest.raises(SystemExit, match="GM-Sequence-v1"):
        recipe.main(_chain_argv(tmp_path, "--tasks", "GM-Sequence-v1"), train_cell=FakeChain(recipe.load_chain()))
    with pytest.raises(SystemExit):
        recipe.parse_args(["--budget", "chain", "--profile", "putback"])  # set per cell
    assert "--profile is set per cell" in capsys.readouterr().err


def test_chain_eval_summary_keeps_the_current_checkpoints_memory_on_rows():
    recipe = load_recipe()
    chain = recipe.load_chain()
    on = ["policy.pointer_filter=0.8"]
    record = dict(evals=[dict(num_subtasks=2, overrides=on, sha256="old", success_rate=0.1, episodes=5),
                         dict(num_subtasks=2, overrides=on, sha256="new", success_rate=0.9, episodes=50,
                              outcomes={"succeeded": 45, "failed early": 2, "timed out": 3}),
                         dict(num_subtasks=2, overrides=on + ["policy.memory=False"], sha256="new", success_rate=0.0,
                              episodes=50)])
    out = chain.eval_summary(PB, record, "new", on)
    assert list(out) == [f"{PB}/2"] and out[f"{PB}/2"]["success_rate"] == 0.9 and out[f"{PB}/2"]["episodes"] == 50
    assert ab.cell_results(dict(variant="full", task=PB, seed=0, horizons=(2,), keys=[f"{PB}/2"]), _write(out)) == \
        [dict(variant="full", task=PB, horizon=2, seed=0, success=0.9, episodes=50, failed_early=2, timed_out=3)]


def _write(results) -> Path:
    import tempfile

    run = Path(tempfile.mkdtemp())
    (run / "eval.json").write_text(json.dumps(results))
    return run


# ---- the real thing -------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.sim
def test_smoke_grid_end_to_end(tmp_path):
    """full and no_memory on GM-HiddenBin-v1, horizon 2, seed 0: 2 collected demonstrations, the smoke
    budget, one evaluation episode (as tests/test_bc_recipe.py); a second call runs nothing."""
    recipe = load_recipe()
    argv = ["--budget", "smoke", "--variants", "full,no_memory", "--tasks", HB, "--horizons", "2", "--seeds", "0",
            "--out", str(tmp_path / "abl"), "--demo-dir", str(tmp_path / "demos"),
            "--demos", "2", "--demo-subtasks", "2", "--demo-workers", "0", "--image-size", "32", "--cameras", "two_view",
            "--pretrain-iterations", "1", "--pretrain-batch", "4", "--iterations", "1", "--steps-per-subtask", "4",
            "--set", "memory.capacity=256", "--set", "encoder.live_gaussians=128"]
    calls = []

    def train(cell_argv):
        calls.append(cell_argv)
        return recipe.bc_train_cell(cell_argv)

    rows = recipe.main(argv, train_cell=train)
    assert len(calls) == 2 and {(r["variant"], r["horizon"], r["seeds"]) for r in rows} == {("full", 2, 1), ("no_memory", 2, 1)}
    for v in ("full", "no_memory"):
        run = tmp_path / "abl" / "smoke" / ab.cell_run_name(v, HB, 0)
        assert ab.cell_done(run, [f"{HB}/2"]) and (run / "checkpoint.pt").exists()
    assert json.loads((tmp_path / "abl" / "smoke" / ab.cell_run_name("no_memory", HB, 0) / "config.json").read_text()
                      )["config"]["policy"]["memory"] is False
    table = (tmp_path / "abl" / "table.md").read_text()
    assert "Budget `smoke`" in table and "`no_memory`" in table and "`full`" in table
    recipe.main(argv, train_cell=train)
    assert len(calls) == 2  # finished: nothing recomputed


# ---- paired episodes (recipes/paired_episodes.py) -----------------------------------------------
def test_paired_counts_and_mcnemar():
    assert ab.paired_counts([1, 1, 0, 0, 1], [1, 0, 1, 0, 0]) == dict(both=1, only_a=2, only_b=1, neither=1)
    with pytest.raises(ValueError, match="same evaluation episodes"):
        ab.paired_counts([True], [True, False])
    assert ab.mcnemar_exact(0, 0) == 1.0 and ab.mcnemar_exact(3, 3) == 1.0
    assert ab.mcnemar_exact(5, 1) == pytest.approx(2 * 7 / 64) and ab.mcnemar_exact(1, 5) == ab.mcnemar_exact(5, 1)
    assert ab.mcnemar_exact(10, 0) == pytest.approx(2 / 1024)
    with pytest.raises(ValueError, match=">= 0"):
        ab.mcnemar_exact(-1, 2)


def test_paired_episodes_reads_chain_and_bc_cells(tmp_path):
    spec = importlib.util.spec_from_file_location("paired_episodes", Path(RECIPE).parent / "paired_episodes.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    task = "GM-HiddenBin-v1"
    a = [True] * 8 + [False] * 2
    b = [True] * 5 + [False] * 5
    # a chain cell: chain.json names the checkpoint, evaluate.py's file beside it holds the episodes
    cell = tmp_path / ab.cell_run_name("full", task, 0)
    ckpt = tmp_path / "runs" / "full_colour" / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True)
    cell.mkdir()
    overrides = ["policy.pointer_filter=0.8"]
    off = tmp_path / "runs" / "full_off" / "checkpoint.pt"
    off.parent.mkdir(parents=True)
    (cell / "chain.json").write_text(json.dumps({"evals": [  # the memory-off evaluation is not the variant's
        {"num_subtasks": 3, "overrides": overrides, "memory": False, "checkpoint": str(off)},
        {"num_subtasks": 3, "overrides": overrides, "memory": True, "checkpoint": str(ckpt)}]}))
    recipe.default_out(str(ckpt), task, 3, overrides).write_text(json.dumps({"episodes": [{"success": s} for s in a]}))
    recipe.default_out(str(off), task, 3, overrides).write_text(json.dumps({"episodes": [{"success": False}] * 10}))
    # a bc_curriculum cell: its eval.json holds the episode list
    other = tmp_path / ab.cell_run_name("no_memory", task, 0)
    other.mkdir()
    (other / "eval.json").write_text(json.dumps({f"{task}/3": {"success_rate": 0.5, "episodes": [{"success": s} for s in b]}}))
    out = tmp_path / "pairs.md"
    text = recipe.main(["full", "no_memory", "--tasks", task, "--horizons", "3,5", "--seeds", "0",
                        "--out-dir", str(tmp_path), "--markdown", str(out)])
    assert f"| {task} | 3 | 0 | 5 | 3 | 0 | 2 | +30 | 0.25 |" in text and out.read_text() == text
    assert "full GM-HiddenBin-v1 k=5 s0" in text  # not evaluated there: named, left out
    # a memory-free policy's chain evaluates it with the memory off only: that is its evaluation
    (cell / "chain.json").write_text(json.dumps({"evals": [
        {"num_subtasks": 3, "overrides": overrides, "memory": False, "checkpoint": str(off)}]}))
    assert recipe.cell_episodes(cell, task, 3) == [False] * 10
    with pytest.raises(SystemExit, match="no cell pair"):
        recipe.main(["full", "no_memory", "--seeds", "1", "--out-dir", str(tmp_path)])
    with pytest.raises(KeyError, match="unknown ablation variant"):
        recipe.main(["full", "no_such", "--out-dir", str(tmp_path)])

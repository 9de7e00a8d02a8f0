"""From nothing to an evaluated policy in one resumable command: the issue-5 budget as a recipe.

    bash scripts/gm python recipes/chain.py                                  # GM-HiddenBin-v1, profile hiddenbin
    bash scripts/gm python recipes/chain.py --run-name hb_chain_b --dagger-rounds 4 --eval-episodes 30

Top to bottom, each stage resumable (a finished stage is skipped, a killed one resumes):
(1) collect ``--demos`` scripted-expert demonstrations (``gm_rl.data.collect_demos``) with the
    ``--cameras`` rig, which every later stage keeps (a checkpoint records it);
(2) behaviour cloning from scratch: ``--bc-iterations`` single steps (``recipes/bc_curriculum.py``,
    run ``<run-name>_bc``);
(3) ``--dagger-rounds`` DAgger rounds on it (``recipes/dagger.py``, runs ``<run-name>_dag_r<i>``):
    rollouts at ``--dagger-subtasks`` relabelled by the expert, then ``--dagger-iterations`` single
    steps on the demonstrations plus every round;
(3b) with a learned write (``memory.write_rule=learned``, not the profiles' geometric one), the write
    stream's ``writer.`` parameters fitted alone on ``--write-demos`` demonstrations in
    ``--write-iterations`` sequence passes with the memory losses only (``recipes/memory_fit.py``,
    run ``<run-name>_write``; session 15's ``hb_s15_writer``: behaviour cloning's single steps read an
    empty memory, so nothing else trains the writer, and fitting the shared tokenizer or UMA with
    it broke the read stream);
(4) the memory cue's gate, fitted alone in ``--cue-iterations`` sequence passes with the memory
    threaded through whole episodes (run ``<run-name>_cue``; session 17: the gate is trained only
    by the goal's loss in sequence mode); with a 2D token memory (``policy.memory_type=token2d``)
    the same passes fit its read instead (``sequence_fit``);
(5) the object pointer's colour match, fitted alone in ``--colour-iterations`` single steps (run
    ``<run-name>_colour``, ``policy.pointer_object_colour``; session 21: the object pointer chose a
    cube of another colour, once the marker's, in all 5 failed validation episodes traced);
(6) evaluation with a TorchRL ``Collector`` on ``--eval-episodes`` fresh seeds per sub-task count,
    and with the memory off at the largest count (issue 5's contrast). The profile's inference
    settings (``gm_rl.profiles.INFERENCE``, e.g. ``policy.pointer_filter=0.8``), then ``--eval-set``'s,
    apply to these only.
Each stage caches its episodes' frozen-encoder outputs (and ghost banks) in ``--cache-dir``, so a
later stage, or a rerun, reads the same demonstrations back instead of computing them again
(``gm_rl.data.episode_cache``; about 7 min per PutBack stage on 2 cores, 2.7 GB of disk for its 240
demonstrations).
The wall time of each stage lands in ``runs/chain/<run-name>/chain.json`` (summed over restarts;
evaluations listed apart, as issue 5's budget counts training only), with ``chain.md``, a table
of the stages and the success rates, and ``eval.json``: the final checkpoint's memory-on success
per ``"<env-id>/<sub-tasks>"`` in ``recipes/bc_curriculum.py``'s format, rewritten after each
evaluation, which ``recipes/ablation.py --budget chain`` reads (a finished cell once it has every
sub-task count). Every training stage gets ``--profile``'s overrides
(``gm_rl/profiles.py``) and ``--set``'s after them.

A rerun with a larger budget continues the chain: ``--dagger-rounds 4`` after 3 trains round 3
only. A finished memory-cue run that started from another checkpoint or other rounds is moved
aside to ``<run>.superseded-<i>`` (nothing is deleted) and fitted again, as is the colour run after
it (matched to the cue checkpoint's sha256, since the path stays); their minutes leave the total,
and an evaluation counts as done only for the checkpoint's current bytes (its sha256).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path


# ---- config: the budget of docs/RESULTS.md's chain -----------------------------------------
@dataclass
class Args:
    run_name: str = "hb_chain"
    env_id: str = "GM-HiddenBin-v1"
    profile: str = "hiddenbin"
    seed: int = 0  # every training stage's seed (batch choice, diffusion noise, the encoder's pixel sampling)
    demos: int = 240
    demo_subtasks: str = "2,3,3,4,5"
    demo_workers: int = 2
    cameras: str = "three_view"  # camera rig (envs/rigs.py) of the demonstrations and training; rollouts and evaluations take the checkpoint's
    bc_iterations: int = 1500  # single steps from scratch
    bc_lr: float = 1e-3
    dagger_rounds: int = 3
    dagger_episodes: int = 24  # rollouts per round
    dagger_subtasks: str = "2,3"  # cycled over a round's rollouts
    dagger_beta: float = 0.5  # round r executes the expert's action with probability beta * decay^r
    dagger_beta_decay: float = 0.5
    dagger_iterations: int = 800  # single steps per round, on the demonstrations plus every round
    dagger_lr: float = 3e-4
    dagger_workers: int = 2  # rollouts in parallel worker processes
    write_iterations: int = 100  # sequence passes fitting the learned write's writer alone (a geometric write: none)
    write_demos: int = 48  # its demonstrations (seed indices 0..N-1)
    cue_iterations: int = 20  # sequence passes fitting the memory cue's gate alone (0: skip)
    colour_iterations: int = 400  # single steps fitting the object pointer's colour match alone (0: skip)
    eval_episodes: int = 100  # per sub-task count (0: no evaluation)
    eval_subtasks: str = "3,2"  # in this order; 3 is the task's default
    eval_memory_off: bool = True  # also evaluate the largest count with the memory off (right after it)
    eval_workers: int = 2  # envs in worker processes (a MultiSyncCollector; 0: in this process)
    eval_overrides: list = field(default_factory=list)  # --eval-set section.field=value: the evaluations' only (e.g. an inference threshold)
    steps_per_subtask: int = 50
    wandb: bool = False  # metrics.csv always; --wandb adds the training recipe's offline wandb runs
    demo_dir: str = "data/demos"
    dagger_dir: str = "data/dagger"
    cache_dir: str = "data/cache"  # the stages' cached encoder outputs and ghost banks, computed once (gm_rl.data.episode_cache; "": each stage recomputes)
    out: str = "runs/bc_curriculum"
    chain_dir: str = "runs/chain"
    overrides: list = field(default_factory=list)  # --set section.field=value, after the profile's


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, value in asdict(Args()).items():
        flag = "--" + name.replace("_", "-")
        if name in ("overrides", "eval_overrides"):
            flag = "--set" if name == "overrides" else "--eval-set"
            p.add_argument(flag, dest=name, action="append", default=[], metavar="SECTION.FIELD=VALUE")
        elif isinstance(value, bool):
            p.add_argument(flag, default=value, action=argparse.BooleanOptionalAction)
        else:
            p.add_argument(flag, type=type(value), default=value)
    return Args(**vars(p.parse_args(argv)))


# stage 3b's losses beyond memory_fit's own L_insert: the existence BCE (session 15's hb_s15_writer)
WRITE_FIT = ["policy.lambda_exist=1.0"]


def fits_write(config) -> bool:
    """Whether ``config``'s policy has a learned write for stage 3b to fit: a Gaussian memory that is
    written (``policy.memory``) by the learned write stream, not the profiles' geometric rule."""
    return bool(config.policy.memory) and config.policy.memory_type == "gaussian" and config.memory.write_rule == "learned"


def model_config(args: Args):
    """The Config every training stage of the chain ``args`` builds: recipes/bc_curriculum.py's, with
    the profile's overrides and then ``--set``'s."""
    sys.path.insert(0, str(Path(__file__).parent))
    import bc_curriculum

    return bc_curriculum.recipe_config(bc_curriculum.parse_args(
        ["--profile", args.profile, *[x for o in args.overrides for x in ("--set", o)]]))


def sequence_fit(config) -> tuple[str, list]:
    """Stage 4's name and what it trains (``recipes/bc_curriculum.py``'s ``--train-only`` / ``--lr-mult``):
    the pointer's memory cue gate, or with a 2D token memory (``policy.memory_type="token2d"``, whose
    bank single steps never write, as the Gaussian memory's cue reads nothing there) the whole
    ``TokenMemory``: the layers by which the bank is read, trained in the same passes."""
    if config.policy.memory_type != "token2d":
        return "4 memory cue", ["--train-only", "goal_memory_gate", "--lr-mult", "goal_memory_gate=5"]
    from gm_rl.modules.token_memory import TokenMemory
    from gm_rl.policy import make_policy

    index = next(i for i, m in enumerate(make_policy(config).module) if isinstance(m, TokenMemory))
    return "4 memory read", ["--train-only", f"module.{index}."]


def write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")  # atomic: a kill never leaves half a record
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def superseded(run: Path, wanted: dict) -> bool:
    """Move training run ``run`` aside when its recorded arguments (config.json) differ from
    ``wanted`` (e.g. ``init_from``): a finished run from another start must not be reused."""
    config = run / "config.json"
    if not config.exists():
        return False
    had = json.loads(config.read_text())["args"]
    changed = {k: (had.get(k), v) for k, v in wanted.items() if had.get(k) != v}
    if not changed:
        return False
    move_aside(run, f"started from other inputs {changed} (recorded, wanted)")
    return True


def move_aside(run: Path, why: str) -> Path:
    """Rename training run ``run`` to the first free ``<run>.superseded-<i>`` (nothing is deleted)."""
    i = 0
    while run.with_name(f"{run.name}.superseded-{i}").exists():
        i += 1
    aside = run.with_name(f"{run.name}.superseded-{i}")
    os.replace(run, aside)
    print(f"{run} {why}: moved to {aside}")
    return aside


def chain_table(args: Args, record: dict, sha: str = "", argv=None) -> str:
    """chain.md: the stages' minutes, then one row per evaluation of the final checkpoint (bytes
    ``sha``; evaluations of superseded checkpoints stay in chain.json only), then the command:
    chain.py with ``argv``, the arguments this chain was run with (default: the command line's;
    a chain run in-process, e.g. by recipes/ablation.py, passes its own)."""
    lines = [f"# Chain `{args.run_name}` on `{args.env_id}`", "", "| stage | minutes |", "|---|---|"]
    lines += [f"| {stage} | {sec / 60:.1f} |" for stage, sec in record["seconds"].items()]
    lines += [f"| **training total** | **{record['training_minutes']:.1f}** |", "",
              "| sub-tasks | memory | evaluation overrides | success | episodes | failed early | timed out |",
              "|---|---|---|---|---|---|---|"]
    rows = [row for row in record["evals"] if not sha or row.get("sha256") == sha]
    for row in rows:
        ends = row.get("outcomes", {})
        sets = " ".join(f"`{o}`" for o in row["overrides"] if o != "policy.memory=False") or "-"
        lines.append(f"| {row['num_subtasks']} | {'on' if row['memory'] else 'off'} | {sets} | {100 * row['success_rate']:.0f}% "
                     f"| {row['episodes']} | {ends.get('failed early', '')} | {ends.get('timed out', '')} |")
    earlier = len(record["evals"]) - len(rows)
    lines += ["", f"({earlier} evaluations of superseded checkpoints: chain.json)"] if earlier else []
    return "\n".join(lines + ["", "Command: `bash scripts/gm python recipes/chain.py "
                              + shlex.join(sys.argv[1:] if argv is None else argv) + "`", ""])


def eval_summary(env_id: str, record: dict, sha: str, overrides: list) -> dict:
    """``{"<env_id>/<k>": {success_rate, episodes (a count), outcomes, sha256}}``: the evaluations of
    checkpoint bytes ``sha`` with exactly ``overrides`` (the memory-on ones), the latest per k."""
    out = {}
    for row in record["evals"]:
        if row.get("sha256") == sha and row["overrides"] == overrides:
            out[f"{env_id}/{row['num_subtasks']}"] = dict(success_rate=row["success_rate"], episodes=row["episodes"],
                                                          outcomes=row.get("outcomes", {}), sha256=sha)
    return out


def main(argv=None):
    args = parse_args(argv)
    sys.path.insert(0, str(Path(__file__).parent))
    import bc_curriculum
    import dagger
    import evaluate
    import memory_fit
    from gm_rl.checkpoint import sha256_file
    from gm_rl.data import collect_demos
    from gm_rl.envs.rigs import check_rig
    from gm_rl.profiles import profile_inference, profile_overrides

    profile_overrides(args.profile)  # an unknown profile or rig fails before any work
    check_rig(args.cameras)
    home = Path(args.chain_dir) / args.run_name
    home.mkdir(parents=True, exist_ok=True)
    path = home / "chain.json"
    record = json.loads(path.read_text()) if path.exists() else dict(seconds={}, evals=[])
    record["args"] = asdict(args)

    def timed(stage, fn):
        start = time.time()
        result = fn()
        record["seconds"][stage] = record["seconds"].get(stage, 0.0) + time.time() - start
        record["training_minutes"] = sum(s for k, s in record["seconds"].items() if not k.startswith("eval")) / 60
        write_json(path, record)
        return result

    def started_from(name: str, stage: str, key: str, start: str) -> None:
        """Match training run ``name`` to the bytes (sha256 ``start``) of the checkpoint it starts from,
        recorded under ``key``: an earlier stage refitted at the same path moves it aside. Recorded
        before the run starts, so a killed run resumes only from these bytes."""
        if record.get(key) not in (None, start) and (run / name).exists():
            move_aside(run / name, "started from another checkpoint at the same path (its sha256 changed)")
            record["seconds"].pop(stage, None)
        record[key] = start
        write_json(path, record)

    # the training recipe's flags: the model (dagger.py passes these on to its training runs) and the data
    sets = [x for o in args.overrides for x in ("--set", o)]
    model = ["--profile", args.profile, "--cameras", args.cameras, "--relabel", "--wandb" if args.wandb else "--no-wandb",
             "--seed", str(args.seed), "--cache-dir", args.cache_dir, *sets]
    data = ["--env-ids", args.env_id, "--no-collect", "--demos", str(args.demos), "--demo-subtasks", args.demo_subtasks,
            "--demo-dir", args.demo_dir, "--out", args.out, "--eval-episodes", "0", *model]
    run = Path(args.out)

    # ---- 1. demonstrations -------------------------------------------------------------------
    layout = bc_curriculum.parse_args(["--demos", str(args.demos), "--demo-subtasks", args.demo_subtasks,
                                       "--demo-dir", args.demo_dir, "--cameras", args.cameras])
    root = bc_curriculum.dataset_root(layout, args.env_id)  # the training recipe's dataset path
    timed("1 demonstrations", lambda: collect_demos(root, args.env_id, args.demos,
                                                    num_subtasks=[int(k) for k in args.demo_subtasks.split(",")],
                                                    cameras=layout.cameras, image_size=layout.image_size,
                                                    workers=args.demo_workers))

    # ---- 2. behaviour cloning from scratch -------------------------------------------------
    bc = f"{args.run_name}_bc"
    if not dagger.run_finished(run / bc, args.bc_iterations):  # (a finished run would still re-cache its data)
        timed("2 behaviour cloning", lambda: bc_curriculum.main([
            "--run-name", bc, *data, "--pretrain-iterations", str(args.bc_iterations), "--iterations", "0",
            "--lr", str(args.bc_lr), "--lr-schedule", "cosine", "--ckpt-every", "100"]))
    policy = str(run / bc / "checkpoint.pt")

    # ---- 3. DAgger rounds ------------------------------------------------------------------
    if args.dagger_rounds > 0:
        last = run / f"{args.run_name}_dag_r{args.dagger_rounds - 1}"
        if not dagger.run_finished(last, args.dagger_iterations):
            timed("3 dagger", lambda: dagger.main([
                "--init", policy, "--run-name", f"{args.run_name}_dag", "--env-id", args.env_id,
                "--rounds", str(args.dagger_rounds), "--episodes-per-round", str(args.dagger_episodes),
                "--num-subtasks", args.dagger_subtasks, "--steps-per-subtask", str(args.steps_per_subtask),
                "--workers", str(args.dagger_workers),
                "--beta", str(args.dagger_beta), "--beta-decay", str(args.dagger_beta_decay),
                "--demos", str(args.demos), "--demo-subtasks", args.demo_subtasks, "--demo-dir", args.demo_dir,
                "--data-dir", args.dagger_dir, "--out", args.out,
                "--pretrain-iterations", str(args.dagger_iterations), "--iterations", "0", "--eval-episodes", "0",
                "--", *model, "--lr", str(args.dagger_lr), "--lr-schedule", "cosine"]))
        policy = str(last / "checkpoint.pt")
        rounds = ",".join(str(Path(args.dagger_dir) / f"{args.run_name}_dag" / f"round_{r}")
                          for r in range(args.dagger_rounds))
    else:
        rounds = ""

    # ---- 3b. a learned write's writer, on the memory losses alone ---------------------------
    config = model_config(args)
    if args.write_iterations > 0 and fits_write(config):
        write = f"{args.run_name}_write"
        if superseded(run / write, dict(init_from=policy)):
            record["seconds"].pop("3b write stream", None)
        if not dagger.run_finished(run / write, args.write_iterations):
            timed("3b write stream", lambda: memory_fit.main([
                "--run-name", write, "--env-id", args.env_id, "--demo-dir", str(root), "--demos", str(args.write_demos),
                "--demo-subtasks", args.demo_subtasks, "--demo-workers", str(args.demo_workers),
                "--cameras", layout.cameras, "--image-size", str(layout.image_size),
                "--iterations", str(args.write_iterations), "--ckpt-every", "10", "--init-from", policy,
                "--train-only", "writer.", "--seed", str(args.seed), "--out", args.out, "--cache-dir", args.cache_dir,
                *[x for o in [*profile_overrides(args.profile), *WRITE_FIT, *args.overrides] for x in ("--set", o)]]))
        policy = str(run / write / "checkpoint.pt")

    # ---- 4. the memory cue's gate (a 2D token memory: its read), in sequence mode -------------
    if args.cue_iterations > 0:
        cue, (stage, fit) = f"{args.run_name}_cue", sequence_fit(config)
        if superseded(run / cue, dict(init_from=policy, extra_data=rounds)):
            record["seconds"].pop(stage, None)
        started_from(cue, stage, "cue_from", sha256_file(policy))  # a refitted write keeps its path
        if not dagger.run_finished(run / cue, args.cue_iterations):
            timed(stage, lambda: bc_curriculum.main([
                "--run-name", cue, *data, "--init-from", policy, "--extra-data", rounds, "--pretrain-iterations", "0",
                "--iterations", str(args.cue_iterations), "--curriculum", "10:1.0", "--lr", "3e-4", "--ckpt-every", "5",
                *fit]))
        policy = str(run / cue / "checkpoint.pt")

    # ---- 5. the object pointer's colour match, on single steps --------------------------------
    if args.colour_iterations > 0:
        colour = f"{args.run_name}_colour"
        started_from(colour, "5 object colour", "colour_from", sha256_file(policy))  # a refitted cue keeps its path
        if not dagger.run_finished(run / colour, args.colour_iterations):
            timed("5 object colour", lambda: bc_curriculum.main([
                "--run-name", colour, *data, "--init-from", policy, "--extra-data", rounds,
                "--pretrain-iterations", str(args.colour_iterations), "--iterations", "0", "--lr", "2e-3",
                "--lr-schedule", "cosine", "--ckpt-every", "100", "--train-only", "object_colour",
                "--set", "policy.pointer_object_colour=True"]))
        policy = str(run / colour / "checkpoint.pt")

    # ---- 6. evaluation ---------------------------------------------------------------------
    sha = sha256_file(policy)
    ks = [int(k) for k in args.eval_subtasks.split(",")] if args.eval_episodes > 0 else []
    on = profile_inference(args.profile) + list(args.eval_overrides)
    off = [on + ["policy.memory=False"]] if args.eval_memory_off else []
    cells = [(k, sets) for k in ks for sets in [on] + (off if k == max(ks) else [])]  # memory off right after on
    for k, sets in cells:
        done = [e for e in record["evals"] if e["num_subtasks"] == k and e["overrides"] == sets
                and e["episodes"] == args.eval_episodes and e.get("sha256") == sha]
        if done:
            continue
        label = f"eval {k}{' memory off' if 'policy.memory=False' in sets else ''}{''.join(' ' + o for o in on)} x{args.eval_episodes}"
        out = timed(label, lambda: evaluate.main([
            policy, "--env-id", args.env_id, "--num-subtasks", str(k), "--episodes", str(args.eval_episodes),
            "--steps-per-subtask", str(args.steps_per_subtask), "--workers", str(args.eval_workers),
            *[x for s in sets for x in ("--set", s)]]))
        record["evals"].append(dict(num_subtasks=k, overrides=sets, memory=out["memory"], checkpoint=policy, sha256=sha,
                                    success_rate=out["success_rate"], episodes=len(out["episodes"]),
                                    outcomes=out["outcomes"]))
        write_json(path, record)
        write_json(home / "eval.json", eval_summary(args.env_id, record, sha, on))  # a killed chain keeps what it measured
    write_json(home / "eval.json", eval_summary(args.env_id, record, sha, on))
    (home / "chain.md").write_text(chain_table(args, record, sha, argv))
    print((home / "chain.md").read_text())
    return record


if __name__ == "__main__":
    main()

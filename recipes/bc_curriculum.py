"""Behaviour cloning of the GaussMemory policy with a sub-task curriculum (the main job).

    bash scripts/gm python recipes/bc_curriculum.py                      # default: tiny, CPU, < 20 min
    bash scripts/gm python recipes/bc_curriculum.py --run-name hb_full --demos 240 \
        --demo-subtasks 2,3,3,4,5 --iterations 1500 --eval-episodes 100 --eval-subtasks 3
    bash scripts/gm python recipes/bc_curriculum.py --run-name hb_nomem --set policy.memory=False ...
    bash scripts/gm torchrun --nproc_per_node=2 recipes/bc_curriculum.py --no-collect ...   # data-parallel

Top to bottom: (1) collect scripted-expert demonstrations if the dataset lacks them (resumable);
(2) build the policy (``gm_rl.policy.make_policy``) and cache the frozen encoder's outputs per
demonstration step; (3) train: phase 1, ``--pretrain-iterations`` optimiser steps on shuffled single
steps with an empty memory (``SequenceBC.single_step``: cheap, decorrelated batches; for the
memory-off model this is the whole of its training, as its memory is never written), then phase 2,
``--iterations`` passes in sequence mode (``SequenceBC.step``: whole episodes with the memory
threaded through time, truncated BPTT) with a curriculum over ``num_subtasks`` (stage i samples
episodes with at most ``curriculum[i]`` sub-tasks for its share of the phase-2 iterations;
``metrics.csv`` marks phase-1 rows with stage 0);
(4) evaluate with a TorchRL ``Collector`` on fresh seeds; (5) write ``report.md`` and PNG plots.
Everything lands in ``runs/bc_curriculum/<run-name>/``: ``config.json``, ``metrics.csv``, wandb's
offline run, ``checkpoint.pt`` (atomic, with a sha256; a killed run resumes from it when started
again with the same command), ``eval.json``, ``report.md``, ``*.png``.

Under ``torchrun`` (``WORLD_SIZE`` > 1) the run is data-parallel: gloo on CPU, NCCL with
``--device cuda``; ``--batch-episodes`` is the global batch, split over the ranks (``gm_rl.bc``); rank 0
alone collects demonstrations, writes files and evaluates. Multi-node: the same command on every
node with ``--nnodes=N --node-rank=i --rdzv-backend=c10d --rdzv-endpoint=HOST:PORT``.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path


# ---- config -------------------------------------------------------------------------------
@dataclass
class Args:
    run_name: str = "default"
    env_ids: str = "GM-HiddenBin-v1"  # comma list: tasks trained together and evaluated one by one
    preset: str = "tiny"
    profile: str = ""  # a named set of --set overrides applied before yours (gm_rl/profiles.py, e.g. "hiddenbin")
    cameras: str = "three_view"
    image_size: int = 64
    demos: int = 16  # demonstrations per task (seed indices 0..demos-1)
    demo_subtasks: str = "2,3"  # num_subtasks cycled over demonstrations
    demo_dir: str = "data/demos"  # dataset per task: <demo_dir>/<env_id>_<cameras>_<size>_k<demo-subtasks>
    demo_workers: int = 2
    collect: bool = True  # False: train on the demonstrations already on disk (e.g. while collection runs)
    extra_data: str = ""  # comma list of more dataset roots trained on in full (e.g. DAgger rounds: recipes/dagger.py)
    cache_dir: str = ""  # keep the cached encoder outputs and ghost banks on disk there, reused while nothing they depend on changes (gm_rl.data.episode_cache; "": recompute)
    relabel: bool = False  # label every training step with the current scripted expert (gm_rl.data.relabel)
    tcp_jitter: float = 0.0  # metres: phase-1 steps get their TCP moved by N(0, s^2) and the expert's label there (gm_rl.data.tcp_jitter)
    tcp_jitter_share: float = 0.5  # the share of each phase-1 batch that --tcp-jitter moves
    init_from: str = ""  # a checkpoint whose policy weights start this run (a resumed run keeps its own)
    init_parts: str = ""  # "CKPT:NAME,...": then the entries whose name contains a NAME from CKPT (gm_rl.policy.load_parts)
    lr_mult: str = ""  # "NAME=MULT,...": parameters whose name contains NAME train at MULT x the lr (e.g. a new head: goal_colour=30)
    train_only: str = ""  # "NAME,...": only parameters whose name contains a NAME train, the rest frozen ("": all)
    pretrain_iterations: int = 200  # phase 1: optimiser steps on shuffled single steps (empty memory)
    pretrain_batch: int = 64  # single steps per phase-1 batch
    curriculum: str = "2:0.4,3:0.3,10:0.3"  # stage = max sub-tasks : share of the phase-2 iterations
    iterations: int = 40  # phase 2: optimisation passes over a batch of whole episodes
    batch_episodes: int = 4
    tbptt: int = 8
    lr: float = 1e-3
    lr_schedule: str = "constant"  # constant | cosine (down to 5% of --lr at the last iteration, both phases together)
    weight_decay: float = 1e-4
    seed: int = 0
    device: str = "cpu"  # training device ("cuda": one GPU per rank under torchrun); evaluation runs on the CPU
    ckpt_every: int = 10
    eval_episodes: int = 4  # per task and sub-task count (0: no evaluation)
    eval_subtasks: str = "2,3"
    eval_seed: int = 10_000  # evaluation seeds are disjoint from the demonstrations'
    steps_per_subtask: int = 40  # evaluation step limit = steps_per_subtask * num_subtasks (the expert needs ~21-31)
    wandb: bool = True  # offline mode (no server)
    out: str = "runs/bc_curriculum"
    overrides: list = field(default_factory=list)  # --set section.field=value (gm_rl.config)


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, value in asdict(Args()).items():
        flag = "--" + name.replace("_", "-")
        if name == "overrides":
            p.add_argument("--set", dest=name, action="append", default=[], metavar="SECTION.FIELD=VALUE",
                           help="config override, e.g. --set policy.memory=False --set memory.capacity=2048")
        elif isinstance(value, bool):
            p.add_argument(flag, default=value, action=argparse.BooleanOptionalAction)
        else:
            p.add_argument(flag, type=type(value), default=value)
    return Args(**vars(p.parse_args(argv)))


def recipe_config(args: Args):
    """The model config: the preset, the recipe's defaults for the tiny CPU run, ``--profile``, then ``--set``."""
    from gm_rl.config import apply_overrides, get_config
    from gm_rl.profiles import profile_overrides

    cfg = get_config(args.preset)
    if args.preset == "tiny":
        # CPU budget: a smaller memory and live set than the tiny preset's, enough for these scenes,
        # and the visibility-aware existence so occluded objects (the cube under a lid) persist.
        # 16 object tokens: a HiddenBin frame holds 14 segments (table, robot, 2 bins, 2 lids, 4 cubes,
        # 4 markers); with 12 the two smallest, often the cube the instruction names, were dropped.
        cfg = cfg.replace(**{"memory.capacity": 1024, "encoder.live_gaussians": 512, "memory.visibility_aware": True,
                             "encoder.max_objects": 16})
    return apply_overrides(cfg, profile_overrides(args.profile) + args.overrides)


def curriculum_stage(curriculum: str, iteration: int, total: int) -> int:
    """Max sub-tasks allowed at ``iteration`` of ``total`` under ``"k1:share1,k2:share2,..."``.

    Stages are shares of ``total``: resuming with a larger ``--iterations`` stretches them (a run
    extended from 240 to 480 iterations goes back to an earlier stage for a while)."""
    stages = [(int(k), float(s)) for k, s in (part.split(":") for part in curriculum.split(","))]
    norm = sum(s for _, s in stages)
    edge = 0.0
    for k, share in stages:
        edge += share / norm * total
        if iteration < edge:
            return k
    return stages[-1][0]


def dataset_root(args: Args, env_id: str) -> Path:
    """<demo_dir>/<env_id>_<cameras>_<size>_k<schedule>: runs with different schedules never share one."""
    return Path(args.demo_dir) / f"{env_id}_{args.cameras}_{args.image_size}_k{args.demo_subtasks.replace(',', '-')}"


def init_distributed(device: str):
    """(rank, world size, device) under torchrun (creates the process group: NCCL for CUDA training,
    gloo on the CPU), else (0, 1, device)."""
    import torch
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    if device.startswith("cuda"):
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return dist.get_rank(), world, device


def param_groups(policy, lr_mult: str) -> list:
    """The optimiser's parameter groups: one per ``--lr-mult`` entry ("NAME=MULT"), holding the
    trainable parameters whose name contains NAME (the first entry that matches wins), plus the rest
    at 1x; each group carries its ``lr_mult``. Why: a sub-module added to a trained policy (e.g.
    ``TargetPointer.goal_colour``) starts at zero, and at the fine-tune's lr it barely moved in 500
    steps (docs/RESULTS.md, session 13); a higher lr for new heads is the usual fine-tuning practice."""
    rules = []
    for item in [x for x in lr_mult.split(",") if x]:
        name, _, mult = item.partition("=")
        try:
            rules.append((name, float(mult)))
        except ValueError:
            raise ValueError(f"--lr-mult entries are NAME=MULT with a number MULT, got {item!r}") from None
    groups = {mult: [] for _, mult in rules}
    groups.setdefault(1.0, [])
    matched = {name: 0 for name, _ in rules}
    for pname, param in policy.named_parameters():
        if not param.requires_grad:
            continue
        rule = next(((n, m) for n, m in rules if n in pname), None)
        if rule:
            matched[rule[0]] += 1
        groups[rule[1] if rule else 1.0].append(param)
    missing = [n for n, c in matched.items() if c == 0]
    if missing:
        raise ValueError(f"--lr-mult: no trainable parameter name contains {missing}")
    return [dict(params=ps, lr_mult=m) for m, ps in groups.items() if ps]


def freeze_except(policy, names: str) -> int:
    """Freeze every trainable parameter whose name contains none of the comma-separated ``names``;
    returns how many stay trainable ("" freezes nothing). Why: heads added to a trained policy (a
    colour match, completion cues) can be fitted without moving the weights the actions were tuned
    with (session 14: fine-tuning everything alongside new pointer heads lost put_in_bin)."""
    keep = [n for n in names.split(",") if n]
    if not keep:
        return sum(1 for p in policy.parameters() if p.requires_grad)
    trainable = {n: p for n, p in policy.named_parameters() if p.requires_grad}
    missing = [k for k in keep if not any(k in n for n in trainable)]
    if missing:
        raise ValueError(f"--train-only: no trainable parameter name contains {missing}")
    for n, p in trainable.items():
        p.requires_grad_(any(k in n for k in keep))
    return sum(p.requires_grad for p in trainable.values())


def main(argv=None):
    args = parse_args(argv)
    import torch
    from tqdm import tqdm

    from gm_rl.bc import SequenceBC, cache_dataset, collate, find_encoder, fit_normalizers, learning_rate, sample_steps
    from gm_rl.checkpoint import load_checkpoint, save_checkpoint
    from gm_rl.config import as_dict, config_changes
    from gm_rl.data import DemoDataset, collect_demos
    from gm_rl.data.relabel import expert_for
    from gm_rl.data.tcp_jitter import jitter_tcp
    from gm_rl.policy import init_from_checkpoint, load_parts, make_policy
    from gm_rl import report as reporting

    rank, world, device = init_distributed(args.device)
    lead = rank == 0  # the one process that collects, writes files and evaluates
    for flag, value in (("--batch-episodes", args.batch_episodes), ("--pretrain-batch", args.pretrain_batch)):
        if value % world:
            raise ValueError(f"{flag} {value} is the global batch: it must be a multiple of the world size {world}")
    learning_rate(args.lr, 0, 1, args.lr_schedule)  # an unknown --lr-schedule fails before any caching
    env_ids = [e for e in args.env_ids.split(",") if e]
    if args.tcp_jitter > 0 and len(env_ids) != 1:
        raise ValueError(f"--tcp-jitter labels moved steps with one task's expert; --env-ids {args.env_ids!r} names several")
    run = Path(args.out) / args.run_name
    run.mkdir(parents=True, exist_ok=True)
    cfg = recipe_config(args)
    if lead:
        (run / "config.json").write_text(json.dumps({"args": asdict(args), "config": as_dict(cfg)}, indent=2))
    started = time.time()

    # ---- 1. demonstrations (resumable: only missing seed indices are collected) ------------
    datasets = {}
    for env_id in env_ids:
        if args.collect and lead:
            collect_demos(dataset_root(args, env_id), env_id, args.demos, num_subtasks=[int(k) for k in args.demo_subtasks.split(",")],
                          cameras=args.cameras, image_size=args.image_size, workers=args.demo_workers)
    if world > 1:
        torch.distributed.barrier()  # the other ranks wait for rank 0's collection
    for env_id in env_ids:
        datasets[env_id] = DemoDataset(dataset_root(args, env_id))
        if lead:
            print(f"{env_id}: {datasets[env_id]}")

    # ---- 2. policy + cached frozen-encoder outputs -----------------------------------------
    torch.manual_seed(args.seed)
    policy = make_policy(cfg)
    # the frozen encoder's pixel sampling is seeded, so the cache (and a resumed run) is reproducible
    encoder = find_encoder(policy)
    if encoder is not None:
        encoder.generator = torch.Generator().manual_seed(args.seed)
    episodes, subtasks = [], []
    for env_id, ds in datasets.items():
        idx = [i for i in range(len(ds)) if ds.metas[i]["seed"] < args.demos]  # the first --demos seeds
        episodes += cache_dataset(ds, policy, idx, progress=lead, relabel=args.relabel, expert_inputs=args.tcp_jitter > 0,
                                  cache_dir=args.cache_dir or None)
        subtasks += [ds.metas[i]["num_subtasks"] for i in idx]
    for root in [r for r in args.extra_data.split(",") if r]:
        ds = DemoDataset(root)
        if lead:
            print(f"extra data {root}: {ds}")
        episodes += cache_dataset(ds, policy, progress=lead, relabel=args.relabel, expert_inputs=args.tcp_jitter > 0,
                                  cache_dir=args.cache_dir or None)
        subtasks += [m["num_subtasks"] for m in ds.metas]
    jitter_expert = expert_for(datasets[env_ids[0]]) if args.tcp_jitter > 0 else None
    fit_normalizers(policy, episodes)  # a resumed run overwrites these with the checkpoint's (same data: same values)
    policy.to(device)
    freeze_except(policy, args.train_only)
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(param_groups(policy, args.lr_mult), lr=args.lr, weight_decay=args.weight_decay)
    trainer = SequenceBC(policy, optimizer, tbptt=args.tbptt)
    print(f"policy: {sum(p.numel() for p in params):,} trainable parameters; {len(episodes)} episodes, "
          f"{sum(e.shape[0] for e in episodes)} steps")

    # ---- 3. training with the curriculum (resumes from checkpoint.pt) ----------------------
    ckpt_path = str(run / "checkpoint.pt")
    history, start_iter = [], 0
    if args.init_from and not os.path.exists(ckpt_path):
        # modules the checkpoint predates (e.g. an action prior added to a trained policy) keep their init
        fresh = init_from_checkpoint(policy, args.init_from)
        print(f"initialised from {args.init_from}" + (f" (new modules, not loaded: {fresh})" if fresh else ""))
    if args.init_parts and not os.path.exists(ckpt_path):
        path, _, names = args.init_parts.rpartition(":")
        if not path or not names:
            raise ValueError(f"--init-parts wants CKPT:NAME,..., got {args.init_parts!r}")
        copied = load_parts(policy, path, [n for n in names.split(",") if n])
        print(f"{len(copied)} entries from {path} ({names})")
    if os.path.exists(ckpt_path):
        state = load_checkpoint(ckpt_path, map_location=device)
        changed = config_changes(state.get("config", {}), as_dict(cfg))
        if changed:  # e.g. a run folder from an older version of the recipe's defaults
            raise ValueError(f"{ckpt_path} was trained with another model config ({changed}: checkpoint, now); "
                             f"resume with the same --set overrides, or use another --run-name")
        policy.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        history, start_iter = state["history"], state["iteration"]
        print(f"resumed from {ckpt_path} at iteration {start_iter}")
    logger = reporting.open_wandb(run, args, cfg) if args.wandb and lead else None
    total = args.pretrain_iterations + args.iterations
    bar = tqdm(range(start_iter, total), desc="bc", initial=start_iter, total=total, disable=not lead)
    for it in bar:
        # batch choice and diffusion noise depend only on (seed, iteration): a resumed run repeats them
        iter_seed = args.seed * 1_000_003 + it
        torch.manual_seed(iter_seed)
        lr = learning_rate(args.lr, it, total, args.lr_schedule)
        for group in optimizer.param_groups:
            group["lr"] = lr * group.get("lr_mult", 1.0)  # (a run saved before --lr-mult has one group, no lr_mult)
        policy.train()
        if it < args.pretrain_iterations:  # phase 1: shuffled single steps, empty memory
            stage = 0
            batch = sample_steps(episodes, list(range(len(episodes))), args.pretrain_batch,
                                 torch.Generator().manual_seed(iter_seed))
            if jitter_expert is not None:
                batch = jitter_tcp(batch, jitter_expert, args.tcp_jitter, args.tcp_jitter_share,
                                   torch.Generator().manual_seed(iter_seed + 1))
            losses, steps = trainer.single_step(batch), batch.shape[0]
        else:  # phase 2: whole episodes, the memory threaded through time, with the curriculum
            stage = curriculum_stage(args.curriculum, it - args.pretrain_iterations, args.iterations)
            pool = [i for i, k in enumerate(subtasks) if k <= stage] or list(range(len(episodes)))
            rng = random.Random(iter_seed)
            batch = collate([episodes[i] for i in rng.choices(pool, k=args.batch_episodes)])
            losses, steps = trainer.step(batch), int(batch.get("mask").sum())
        row = dict(iteration=it + 1, stage=stage, steps=steps, lr=lr, **losses)
        history.append(row)
        bar.set_postfix(loss=f"{losses['loss']:.3f}", act=f"{losses['action']:.3f}", k=stage)
        if logger is not None:
            logger.log(row, step=it + 1)
        if lead and ((it + 1) % args.ckpt_every == 0 or it + 1 == total):
            save_checkpoint(dict(policy=policy.state_dict(), optimizer=optimizer.state_dict(), iteration=it + 1,
                                 history=history, config=as_dict(cfg), args=asdict(args)), ckpt_path)
            reporting.write_csv(run / "metrics.csv", history)
    train_minutes = (time.time() - started) / 60
    if world > 1:
        torch.distributed.destroy_process_group()
        if not lead:
            return None

    # ---- 4. evaluation with a TorchRL Collector --------------------------------------------
    from gm_rl.evaluation import eval_env_factory, evaluate

    results = {}
    policy.to("cpu").eval()  # the CPU simulator's observations are CPU tensors
    for env_id in env_ids:
        for k in [int(k) for k in args.eval_subtasks.split(",")] if args.eval_episodes > 0 else []:
            factory = eval_env_factory(env_id, cfg, num_subtasks=k, cameras=args.cameras, image_size=args.image_size,
                                       seed=args.eval_seed, steps_per_subtask=args.steps_per_subtask)
            out = evaluate(policy, factory, args.eval_episodes)
            results[f"{env_id}/{k}"] = out
            print(f"{env_id} with {k} sub-tasks: success {out['success_rate']:.0%} over {len(out['episodes'])} episodes")
            if logger is not None:
                logger.log({f"eval/{env_id}/{k}": out["success_rate"]})
    (run / "eval.json").write_text(json.dumps(results, indent=1))

    # ---- 5. report -------------------------------------------------------------------------
    path = reporting.write_report(run, args, cfg, history, results, train_minutes, (time.time() - started) / 60,
                                  demos_used=len(episodes))
    if logger is not None:
        logger.finish()
    print(f"report: {path}")
    return results


if __name__ == "__main__":
    main()

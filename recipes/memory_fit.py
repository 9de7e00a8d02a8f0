"""Fit the memory write stream alone on expert demonstrations: no action, only the memory losses.

    bash scripts/gm python recipes/memory_fit.py --run-name hb_write_cover \
        --demo-dir data/demos/GM-HiddenBin-v1_three_view_64_k2-3-3-4-5 --demos 48 \
        --val-dir data/demos/hidden_bin_64_heldout_k3 --iterations 150

Why: in behaviour cloning the write stream (UMA's matching, the gate eta, insertion and existence)
is trained through the action loss and the two memory terms together, from a memory that the
single-step phase never wrote. ``docs/MEMORY_BEHAVIOUR.md`` shows what that gave: the insertion head
stopped inserting and eta collapsed to 1e-6. This recipe trains the same modules (``ReadQueries`` and
``GaussianMemory``) with nothing but the paper's memory terms, lambda_u L_update + lambda_t
L_temporal, plus the insertion BCE lambda_insert L_insert (``gm_rl.losses``; beyond the paper, on by
default here; ``--set policy.lambda_exist=1.0`` adds the existence BCE L_exist). Training runs over
whole episodes with the memory threaded through time (``SequenceBC`` with ``memory_only=True``,
truncated BPTT). The expert's recorded episode drives the scene, as in
``recipes/memory_quality.py``. The checkpoint holds a whole policy (its other modules at their
initialisation), so it is what ``recipes/memory_quality.py --checkpoint`` measures and what
``recipes/bc_curriculum.py --init-from`` starts from.

Top to bottom: (1) demonstrations (collected into ``--demo-dir`` if it holds fewer than ``--demos``;
resumable); (2) the policy of ``recipes/bc_curriculum.py``'s config plus ``--set`` overrides, and
the frozen encoder's outputs cached per step; (3) ``--iterations`` optimiser passes over batches of
``--batch-episodes`` whole episodes, with the held-out L_update (cm) of ``--val-dir`` every
``--ckpt-every`` iterations; atomic ``checkpoint.pt`` (a killed run resumes with the same command);
(4) ``metrics.csv`` and ``losses.png`` in ``runs/memory_fit/<run-name>/``.

Stages: ``--init-from CKPT`` starts from another fit's weights, ``--keep-init writer.mlp_eta`` leaves
the named parameters at their fresh initialisation, and ``--train-only writer.mlp_eta`` trains only
those (e.g. the gate on top of a trained matching).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# ---- config -------------------------------------------------------------------------------
DEFAULT_OVERRIDES = ["policy.lambda_insert=1.0"]  # the insertion head needs a label (module docstring)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-name", default="default")
    p.add_argument("--env-id", default="GM-HiddenBin-v1")
    p.add_argument("--demo-dir", default="data/demos/GM-HiddenBin-v1_three_view_64_k2-3-3-4-5")
    p.add_argument("--demos", type=int, default=48, help="train on seed indices 0..N-1 (collected when missing)")
    p.add_argument("--demo-subtasks", default="2,3,3,4,5", help="num_subtasks cycled when collecting")
    p.add_argument("--demo-workers", type=int, default=2)
    p.add_argument("--cameras", default="three_view", help="camera rig of collected demonstrations")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--val-dir", default="", help="a held-out dataset: its L_update (cm) is logged every --ckpt-every")
    p.add_argument("--val-episodes", type=int, default=8)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--batch-episodes", type=int, default=4)
    p.add_argument("--tbptt", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-schedule", default="cosine", help="constant | cosine")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=20)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help=f"config override on top of bc_curriculum's config and {DEFAULT_OVERRIDES}")
    p.add_argument("--init-from", default="", help="start from this checkpoint's weights (a fresh run only)")
    p.add_argument("--keep-init", default="", metavar="NAMES",
                   help="comma-separated parameter-name parts (e.g. writer.mlp_eta) that keep their fresh "
                        "initialisation instead of --init-from's values")
    p.add_argument("--train-only", default="", metavar="NAMES",
                   help="comma-separated parameter-name parts: train only the write-stream parameters whose name "
                        "contains one (default: all of them)")
    p.add_argument("--out", default="runs/memory_fit")
    p.add_argument("--cache-dir", default="", help="keep the cached encoder outputs on disk there, reused while nothing "
                   "they depend on changes (gm_rl.data.episode_cache; default: recompute)")
    return p.parse_args(argv)


def model_config(overrides: list):
    """bc_curriculum's model config (its tiny-preset defaults) with DEFAULT_OVERRIDES, then ``overrides``."""
    spec = importlib.util.spec_from_file_location("_bc_curriculum", ROOT / "recipes" / "bc_curriculum.py")
    bc = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bc  # dataclasses look their module up there
    spec.loader.exec_module(bc)
    return bc.recipe_config(bc.parse_args([a for o in DEFAULT_OVERRIDES + overrides for a in ("--set", o)]))


def name_parts(names: str) -> list:
    """"a,b" -> ["a", "b"] (empty: [])."""
    return [n.strip() for n in names.split(",") if n.strip()]


def memory_parameters(policy, only: list = ()):
    """The trainable parameters of the write stream: ReadQueries (UMA self-attends [Q_obs; Q_read])
    and GaussianMemory (tokenizer, UMA, writer); with ``only``, those whose name contains one of its
    parts (e.g. ``["writer.mlp_eta"]``: the gate alone), and the others stop requiring gradients."""
    from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
    from gm_rl.policy import find_module

    named = [(n, p) for cls in (ReadQueries, GaussianMemory) for n, p in find_module(policy, cls).named_parameters()
             if p.requires_grad]
    train = [not only or any(part in n for part in only) for n, _ in named]
    if not any(train):
        raise ValueError(f"--train-only {only} matches no write-stream parameter; names look like "
                         f"{[n for n, _ in named[:3]]} ... {[n for n, _ in named[-3:]]}")
    for (_, p), on in zip(named, train):  # the others get no gradient at all: backward then skips their work
        p.requires_grad_(on)
    return [p for (_, p), on in zip(named, train) if on]


def load_initial_weights(policy, path: str, keep: list) -> int:
    """Load ``path``'s weights into ``policy`` (``gm_rl.policy.init_from_checkpoint``), then put back the
    fresh initialisation of the entries whose name contains a part of ``keep``; returns how many did."""
    from gm_rl.policy import init_from_checkpoint

    fresh = {k: v.clone() for k, v in policy.state_dict().items() if any(part in k for part in keep)}
    if keep and not fresh:
        raise ValueError(f"--keep-init {keep} matches no entry of this policy's state")
    init_from_checkpoint(policy, path)
    policy.load_state_dict(fresh, strict=False)
    return len(fresh)


def main(argv=None):
    args = parse_args(argv)
    import torch
    from tqdm import tqdm

    from gm_rl import report as reporting
    from gm_rl.bc import SequenceBC, cache_dataset, collate, learning_rate
    from gm_rl.checkpoint import load_checkpoint, save_checkpoint
    from gm_rl.config import as_dict, config_changes
    from gm_rl.data import DemoDataset, collect_demos
    from gm_rl.modules.gaussian_encoder import GaussianEncoder
    from gm_rl.policy import find_module, make_policy

    learning_rate(args.lr, 0, 1, args.lr_schedule)  # an unknown schedule fails before any work
    cfg = model_config(args.overrides)
    if not (cfg.policy.memory and cfg.policy.memory_type == "gaussian"):
        raise ValueError("memory_fit trains a Gaussian memory's write stream: needs policy.memory=True and "
                         f"policy.memory_type='gaussian', got memory={cfg.policy.memory}, memory_type={cfg.policy.memory_type!r}")
    run = Path(args.out) / args.run_name
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({"args": vars(args), "config": as_dict(cfg)}, indent=2))
    started = time.time()

    # ---- 1. demonstrations ---------------------------------------------------------------
    collect_demos(args.demo_dir, args.env_id, args.demos, num_subtasks=[int(k) for k in args.demo_subtasks.split(",")],
                  cameras=args.cameras, image_size=args.image_size, workers=args.demo_workers)
    dataset = DemoDataset(args.demo_dir)
    print(f"{args.env_id}: {dataset}")

    # ---- 2. policy + cached frozen-encoder outputs -----------------------------------------
    torch.manual_seed(args.seed)
    policy = make_policy(cfg)
    find_module(policy, GaussianEncoder).generator = torch.Generator().manual_seed(args.seed)
    if args.init_from and not os.path.exists(run / "checkpoint.pt"):
        kept = load_initial_weights(policy, args.init_from, name_parts(args.keep_init))
        print(f"weights from {args.init_from} ({kept} entries kept their initialisation)")
    cache_dir = args.cache_dir or None
    train = cache_dataset(dataset, policy, [i for i in range(len(dataset)) if dataset.metas[i]["seed"] < args.demos],
                          cache_dir=cache_dir)
    val = []
    if args.val_dir:
        val_set = DemoDataset(args.val_dir)
        val = cache_dataset(val_set, policy, range(min(args.val_episodes, len(val_set))), cache_dir=cache_dir)
    params = memory_parameters(policy, name_parts(args.train_only))
    optimizer = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    trainer = SequenceBC(policy, optimizer, tbptt=args.tbptt, memory_only=True)
    print(f"write stream: {sum(p.numel() for p in params):,} trainable parameters; {len(train)} episodes, "
          f"{sum(e.shape[0] for e in train)} steps")

    # ---- 3. training (resumes from checkpoint.pt) ------------------------------------------
    ckpt_path = str(run / "checkpoint.pt")
    history, start = [], 0
    if os.path.exists(ckpt_path):
        state = load_checkpoint(ckpt_path)
        changed = config_changes(state["config"], as_dict(cfg))
        if changed:
            raise ValueError(f"{ckpt_path} was trained with another config ({changed}: checkpoint, now); resume "
                             f"with the same --set overrides or use another --run-name")
        policy.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        history, start = state["history"], state["iteration"]
        print(f"resumed from {ckpt_path} at iteration {start}")

    def held_out_update_cm() -> float:
        return 100 * trainer.evaluate(collate(val))["update"]

    val_cm = held_out_update_cm() if val and start == 0 else None
    bar = tqdm(range(start, args.iterations), desc="memory fit", initial=start, total=args.iterations)
    for it in bar:
        iter_seed = args.seed * 1_000_003 + it  # the batch depends only on (seed, iteration): resumable
        torch.manual_seed(iter_seed)
        lr = learning_rate(args.lr, it, args.iterations, args.lr_schedule)
        for group in optimizer.param_groups:
            group["lr"] = lr
        batch = collate(random.Random(iter_seed).choices(train, k=args.batch_episodes))
        losses = trainer.step(batch)
        row = dict(iteration=it + 1, lr=lr, update_cm=100 * losses["update"], temporal=losses["temporal"],
                   insert=losses["insert"], exist=losses["exist"], propose_cm=100 * losses["propose"],
                   loss=losses["loss"])
        if val_cm is not None:
            row["val_update_cm"], val_cm = val_cm, None
        due = (it + 1) % args.ckpt_every == 0 or it + 1 == args.iterations
        if due and val:
            row["val_update_cm"] = held_out_update_cm()
        history.append(row)
        bar.set_postfix(update_cm=f"{row['update_cm']:.2f}", insert=f"{row['insert']:.3f}",
                        val=f"{row.get('val_update_cm', float('nan')):.2f}")
        if due:
            save_checkpoint(dict(policy=policy.state_dict(), optimizer=optimizer.state_dict(), iteration=it + 1,
                                 history=history, config=as_dict(cfg), args=vars(args)), ckpt_path)
            reporting.write_csv(run / "metrics.csv", history)

    # ---- 4. curves -------------------------------------------------------------------------
    if history:
        plot_losses(history, run / "losses.png")
    print(f"{len(history)} iterations in {(time.time() - started) / 60:.1f} min; {run}/checkpoint.pt, metrics.csv, losses.png")
    return history


def plot_losses(history: list, path: Path) -> Path:
    """The training terms per iteration and the held-out L_update (cm) where measured."""
    from gm_rl.report import _figure

    plt = _figure()
    keys = ("update_cm", "temporal", "insert", "exist", "propose_cm")
    fig, axes = plt.subplots(1, len(keys), figsize=(3.4 * len(keys), 2.8))
    its = [r["iteration"] for r in history]
    for ax, key in zip(axes, keys):
        ax.plot(its, [r.get(key, float("nan")) for r in history], lw=0.8, label="train")
        ax.set_title(key)
        ax.set_xlabel("iteration")
    val = [(r["iteration"], r["val_update_cm"]) for r in history if r.get("val_update_cm") is not None]
    if val:
        axes[0].plot(*zip(*val), "o-", ms=3, label="held-out")
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()

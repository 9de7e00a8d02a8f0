"""How well does a policy fit its BC labels on a dataset's states? Offline, per phase of the task.

    bash scripts/gm python recipes/label_fit.py runs/bc_curriculum/hb_funnel/checkpoint.pt data/dagger/hb_dagger_funnel/round_0

Runs the policy on every step of the dataset as single-step training does (empty memory, teacher-
forced sub-task index; ``--memory``: as sequence-mode training does, the memory written through each
episode), relabelled with the current scripted expert (``--no-relabel``: the stored
labels), and prints the mean absolute error of the action it would execute (the prior's, or the
diffusion head's first chunk step when the policy has no prior) against the label's position
dims, for all steps, the steps with the object grasped, "carry near the goal, above it"
(grasped, first sub-task, the goal 1.5-7 cm away in xy and over 2 cm below the object): the
states where session 6's policies stalled (docs/RESULTS.md), and "hover near the object, above it"
(not grasped, first sub-task, the object within 3 cm in xy and 2-7 cm below the TCP): where session
10's DAgger policies stalled before the grasp. For a policy with a pointer it also
prints the pointer's TCP-to-object and TCP-to-goal errors per sub-task kind (``privileged/subtask_kind``),
and how often each pointer's argmax is its labelled token (``target_slot``, ``goal_slot``): on
held-out episodes that exposed a goal pointer that had memorised the training layouts (session 13). A
closed-loop failure in states the policy fits well points at distribution shift; one in states it
fits badly, at the labels or the model. ``--min-subtasks`` / ``--max-episodes`` pick episodes.
"""
from __future__ import annotations

import argparse

import torch


CARRY, HOVER = "carry near the goal, above it", "hover near the object, above it"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("dataset", help="a DemoDataset root (demonstrations or a DAgger round)")
    p.add_argument("--relabel", default=True, action=argparse.BooleanOptionalAction)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-subtasks", type=int, default=0, help="only episodes with at least this many sub-tasks")
    p.add_argument("--max-episodes", type=int, default=0, help="at most this many episodes (0: all)")
    p.add_argument("--memory", action="store_true", help="thread the memory through each episode as sequence-mode "
                   "training does (SequenceBC.replay) instead of single steps with an empty memory")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config override, e.g. --set memory.capacity=4096")
    return p.parse_args(argv)


def main(args):
    from gm_rl.bc import SequenceBC, cache_dataset
    from gm_rl.data import DemoDataset
    from gm_rl.modules.action_prior import PRIOR
    from gm_rl.modules.gaussian_encoder import GaussianEncoder
    from gm_rl.policy import find_module, load_policy

    torch.manual_seed(args.seed)
    policy, _, _ = load_policy(args.checkpoint, args.overrides)
    find_module(policy, GaussianEncoder).generator = torch.Generator().manual_seed(args.seed)
    dataset = DemoDataset(args.dataset)
    indices = [i for i in range(len(dataset)) if dataset.metas[i]["num_subtasks"] >= args.min_subtasks]
    indices = indices[:args.max_episodes] if args.max_episodes else indices
    cached = cache_dataset(dataset, policy, indices, relabel=args.relabel)
    trainer = SequenceBC(policy, optimizer=None)
    rows = {"predicted": [], "label": [], "grasped": [], CARRY: [], HOVER: [], "pointer": [], "goal": [], "kind": [],
            "object_right": [], "goal_right": []}
    with torch.no_grad():
        for i, episode in zip(indices, cached):
            if args.memory:
                td = torch.cat(trainer.replay(episode.unsqueeze(0)), 0)  # [T]
            else:
                td = trainer._prepare(episode.clone(False).set("step_count", torch.arange(episode.shape[0]).unsqueeze(-1)))
                td.set("memory", trainer.memory.initial_state(td.shape[0]))
                td.set("write_memory", torch.zeros(td.shape[0], 1, dtype=torch.bool))
                td = trainer.forward_step(td)
            if trainer.prior is not None:
                predicted = td.get(PRIOR)[:, :3]
            else:
                predicted = trainer.head(td).get("action")[:, :3]
            offset = episode.get("target_offset")  # [T, 6] true TCP->object, TCP->goal (0.1 m units)
            rel = (offset[:, 3:] - offset[:, :3]) * 0.1  # goal - object, metres
            raw = dataset.episode(i)
            grasped = raw.get(("privileged", "is_grasped")).reshape(-1).bool()
            if ("policy", "target_offset") in td.keys(True):  # the pointer's prediction, 0.1 m units -> cm
                pred = td.get(("policy", "target_offset"))
                rows["pointer"].append((pred[:, :3] - offset[:, :3]).norm(dim=-1) * 10)
                rows["goal"].append((pred[:, 3:] - offset[:, 3:]).norm(dim=-1) * 10)
                rows["kind"].append(raw.get(("privileged", "subtask_kind")).reshape(-1))
                choice = td.get(("policy", "target_attention")).argmax(-1)  # [T,2] the tokens the pointers chose
                for which, key, row in ((0, "target_slot", "object_right"), (1, "goal_slot", "goal_right")):
                    slot = episode.get(key).reshape(-1)  # 1 right, 0 wrong, -1 no label
                    rows[row].append(torch.where(slot >= 0, (choice[:, which] == slot).long(), -1))
            near = rel[:, :2].norm(dim=-1)
            first = episode.get(("task", "subtask")).reshape(-1) == 0
            carry = grasped & first & (near > 0.015) & (near < 0.07) & (rel[:, 2] < -0.02)
            to_obj = offset[:, :3] * 0.1  # object - TCP, metres
            hover = ~grasped & first & (to_obj[:, :2].norm(dim=-1) < 0.03) & (to_obj[:, 2] < -0.02) & (to_obj[:, 2] > -0.07)
            for key, value in (("predicted", predicted), ("label", episode.get("action_chunk")[:, 0, :3]),
                               ("grasped", grasped), (CARRY, carry), (HOVER, hover)):
                rows[key].append(value)
    cat = {k: torch.cat(v) for k, v in rows.items() if v}
    error = (cat["predicted"] - cat["label"]).abs()
    print(f"{args.checkpoint} on {args.dataset} ({'relabelled' if args.relabel else 'stored labels'}), position dims x y z:")
    for name in ("all", "grasped", CARRY, HOVER):
        m = torch.ones_like(cat["grasped"]) if name == "all" else cat[name]
        if not m.any():
            print(f"  {name:32s} no steps")
            continue
        print(f"  {name:32s} steps {int(m.sum()):6d}  mean |error| {error[m].mean(0).numpy().round(3)}  "
              f"label mean {cat['label'][m].mean(0).numpy().round(2)}  predicted mean {cat['predicted'][m].mean(0).numpy().round(2)}")
    if "pointer" in cat:
        for target, name in (("pointer", "object"), ("goal", "goal")):
            print(f"pointer's TCP-to-{name} error (cm) per sub-task kind, all steps / before the grasp / grasped:")
            for kind in cat["kind"].unique().tolist():
                parts = []
                for m in (cat["kind"] == kind, (cat["kind"] == kind) & ~cat["grasped"], (cat["kind"] == kind) & cat["grasped"]):
                    err = cat[target][m]
                    parts.append(f"steps {err.numel():5d} median {err.median().item():5.1f} over 5 cm "
                                 f"{(err > 5).float().mean().item():.2f}" if err.numel() else "no steps")
                print(f"  kind {kind}: " + "  |  ".join(parts))
        print("the pointers' chosen token is the labelled one (target_slot, goal_slot), share of labelled steps per sub-task kind:")
        for kind in cat["kind"].unique().tolist():
            shares = []
            for name in ("object_right", "goal_right"):
                right = cat[name][(cat["kind"] == kind) & (cat[name] >= 0)]
                shares.append(f"{name.split('_')[0]} {right.float().mean().item():.2f} of {right.numel()}" if right.numel() else f"{name.split('_')[0]} no labels")
            print(f"  kind {kind}: " + ", ".join(shares))


if __name__ == "__main__":
    main(parse_args())

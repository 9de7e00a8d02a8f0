"""Where does a closed-loop episode go wrong? One real episode of a policy, with the expert's label
and the pointer's offsets against the truth at every step.

    bash scripts/gm python recipes/rollout_trace.py runs/bc_curriculum/hb_prior/checkpoint.pt --seed 10000

The policy acts; at each step the scripted expert labels the same state (what DAgger would store),
and for a policy with a ``TargetPointer`` its predicted TCP-to-object and TCP-to-goal offsets are
compared with the privileged ones. Prints one line every ``--every`` steps: sub-task (true / the
policy's tau), the policy's and the expert's position action and gripper, the pointer's errors in cm,
and whether the object is grasped. Writes the whole trace to ``--out`` (JSON) and a PNG plot beside it.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from gm_rl.memory_analysis import body_label
from gm_rl.metrics import token_bodies


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--env-id", default="GM-HiddenBin-v1")
    p.add_argument("--num-subtasks", type=int, default=3)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--steps-per-subtask", type=int, default=50)
    p.add_argument("--every", type=int, default=5, help="print every N steps")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--out", default=None, help="trace JSON (default: trace_<seed>.json beside the checkpoint)")
    return p.parse_args(argv)


GHOST = -3  # the "body" of a ghost bank entry among the candidates (TargetPointer(ghosts=True))


def pointed_bodies(attention: torch.Tensor, bodies: torch.Tensor) -> torch.Tensor:
    """Which body each pointer chose: attention [B,P,C] over candidates, bodies [B,C] their
    ``token_bodies`` (then ``GHOST`` for any ghost entries) -> [B,P] int64 (-2 where the chosen token
    holds none)."""
    return bodies.gather(1, attention.argmax(-1))


def trace_episode(policy, env, expert, max_steps: int, every: int = 0) -> list:
    """Run one episode of ``policy`` in ``env``; per step: dict of the policy's and expert's actions,
    the true and predicted offsets (0.1 m units), sub-task, tau, grasp flag, and with a
    ``GaussianLabeler`` in the policy the bodies its pointers chose, the one the label names and the
    body of every valid object token (``tokens``: whether the goal's token was there to choose)."""
    from torchrl.envs.utils import step_mdp

    from gm_rl.modules.gaussian_memory import SUBTASK
    from gm_rl.memory_analysis import body_names
    from gm_rl.modules.target_head import target_body, target_offsets

    names = body_names(env)
    rows = []
    td = env.reset()
    for t in range(max_steps):
        with torch.no_grad():
            td = policy(td)
            label = expert(td.clone(False)).get("action")
        tcp = td.get(("obs", "proprio"))[..., -7:-4].float()
        truth = target_offsets(td.get(("privileged", "target_pose")).float(), td.get(("privileged", "goal_pos")).float(), tcp)
        pred = td.get(("policy", "target_offset"), None)
        row = dict(
            t=t, subtask=int(td.get(("task", "subtask")).reshape(-1)[0]), tau=int(td.get(SUBTASK, td.get(("task", "subtask"))).reshape(-1)[0]),
            action=td.get("action").reshape(-1).tolist(), expert=label.reshape(-1).tolist(),
            grasped=bool(td.get(("privileged", "is_grasped")).reshape(-1)[0]),
            p_complete=float(torch.sigmoid(td.get(("policy", "completion_logit"))).reshape(-1)[0]),
            offset_true=truth.reshape(-1).tolist(),
            offset_pred=None if pred is None else pred.reshape(-1).tolist(),
        )
        if pred is not None and ("live", "label", "body_id") in td.keys(True):
            attention = td.get(("policy", "target_attention"))
            mask = td.get(("objects", "mask"))
            n_o = mask.shape[-1]
            bodies = token_bodies(td.get(("live", "group")), td.get(("live", "label", "body_id")), n_o)
            ghosts = torch.full((bodies.shape[0], attention.shape[-1] - n_o), GHOST, dtype=bodies.dtype)
            chosen = pointed_bodies(attention, torch.cat([bodies, ghosts], 1))[0].tolist()
            named = int(target_body(td.get(("privileged", "object_pose")), td.get(("privileged", "target_pose"))).reshape(-1)[0])
            tokens = bodies[0][mask[0].bool()].tolist()
            row.update(pointed=[body_label(i, names) for i in chosen], named=body_label(named, names),
                       tokens=[body_label(i, names) for i in tokens])
        rows.append(row)
        if every and t % every == 0:
            print(format_row(row))
        td = env.step(td)
        done = bool(td.get(("next", "done")).any())
        if done:
            row["success"] = bool(td.get(("next", "success")).any())
            break
        td = step_mdp(td, keep_other=True)
    return rows


def format_row(r: dict) -> str:
    fmt = lambda v: "[" + " ".join(f"{x:+.2f}" for x in v) + "]"  # noqa: E731
    line = (f"t={r['t']:3d} sub {r['subtask']}/{r['tau']} grasp {int(r['grasped'])} "
            f"pos {fmt(r['action'][:3])} vs {fmt(r['expert'][:3])}  g {r['action'][6]:+.1f}/{r['expert'][6]:+.1f}"
            f"  p_done {r['p_complete']:.2f}")
    if r["offset_pred"] is not None:
        err = torch.tensor(r["offset_pred"]) - torch.tensor(r["offset_true"])
        line += f"  ptr err obj {err[:3].norm() * 10:4.1f} cm goal {err[3:].norm() * 10:4.1f} cm"
    if "pointed" in r:
        line += f"  chose {r['pointed'][0]} (named {r['named']}) / {r['pointed'][1]}"
    return line


def plot_trace(rows: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [r["t"] for r in rows]
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    for i, (ax, name) in enumerate(zip(axes[:3], "xyz")):
        ax.plot(t, [r["action"][i] for r in rows], label="policy")
        ax.plot(t, [r["expert"][i] for r in rows], "--", label="expert label")
        ax.set_ylabel(f"d{name}")
    axes[0].legend(loc="upper right")
    if rows[0]["offset_pred"] is not None:
        err = torch.tensor([r["offset_pred"] for r in rows]) - torch.tensor([r["offset_true"] for r in rows])
        axes[3].plot(t, (err[:, :3].norm(dim=-1) * 10).tolist(), label="pointer: object (cm)")
        axes[3].plot(t, (err[:, 3:].norm(dim=-1) * 10).tolist(), label="pointer: goal (cm)")
    axes[3].plot(t, [10 * r["subtask"] for r in rows], ":", label="10 x sub-task")
    axes[3].legend(loc="upper right")
    axes[3].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    from gm_rl.envs.experts import make_expert
    from gm_rl.evaluation import eval_env_factory
    from gm_rl.memory_analysis import with_labeler
    from gm_rl.policy import load_policy

    policy, cfg, _ = load_policy(args.checkpoint, args.overrides)
    policy = with_labeler(policy)  # (privileged labels for the trace only: the pointers never read them)
    env = eval_env_factory(args.env_id, cfg, num_subtasks=args.num_subtasks, cameras="three_view", image_size=64,
                           seed=args.seed, steps_per_subtask=args.steps_per_subtask)()
    torch.manual_seed(args.seed)
    rows = trace_episode(policy, env, make_expert(env), args.steps_per_subtask * args.num_subtasks, args.every)
    out = Path(args.out) if args.out else Path(args.checkpoint).parent / f"trace_{args.seed}.json"
    out.write_text(json.dumps(rows))
    plot_trace(rows, out.with_suffix(".png"))
    print(f"{len(rows)} steps, last sub-task {rows[-1]['subtask']}; trace {out}, plot {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()

"""Perception ceiling: the scripted expert acting on the encoder's estimate of the object's position.

    bash scripts/gm python recipes/perceived_expert.py runs/bc_curriculum/default/checkpoint.pt --mode sampled --episodes 20

``gm_rl.envs.experts.PerceivedExpert`` replaces the simulator's position of the sub-task's object by
the centroid of its Gaussian token (``--mode sampled``, what the policy's pointer sees), by the
mean of all its pixels (``dense``), or keeps it (``true``). The checkpoint supplies the encoder
(pixel sampling, grouping) and the camera rig it was trained with; nothing is trained. Prints the
success rate and each estimate's error (mean and std per axis, cm) before the grasp, near the object
and while held, and writes them as JSON (``--out``, default beside the checkpoint).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a BC checkpoint: its encoder and camera rig are used")
    p.add_argument("--env-id", default="GM-HiddenBin-v1")
    p.add_argument("--num-subtasks", type=int, default=2)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--steps-per-subtask", type=int, default=50)
    p.add_argument("--mode", default="sampled", choices=["true", "sampled", "dense"])
    p.add_argument("--bias", default="0,0,0", help="cm, x,y,z: subtracted from the estimate before the expert acts")
    p.add_argument("--out", default=None)
    return p.parse_args(argv)


def error_table(errors: dict) -> dict:
    """{estimate: {slice: (n, mean [3] cm, std [3] cm)}} from ``PerceivedExpert.errors``."""
    import torch

    out = {}
    for name, rows in errors.items():
        e = torch.tensor(rows).reshape(-1, 5)
        free, held = e[:, 4] == 0, e[:, 4] == 1
        slices = {"before the grasp": free, "within 5 cm, before the grasp": free & (e[:, 3] < 0.05), "held": held}
        out[name] = {k: (int(m.sum()), (e[m, :3].mean(0) * 100).tolist(), (e[m, :3].std(0) * 100).tolist())
                     for k, m in slices.items() if m.sum() > 1}
    return out


def main(argv=None):
    args = parse_args(argv)
    import torch
    from tqdm import tqdm

    from gm_rl.envs import make_env, make_expert
    from gm_rl.envs.experts.perceived import PerceivedExpert
    from gm_rl.modules.gaussian_encoder import GaussianEncoder
    from gm_rl.policy import find_module, load_policy

    policy, cfg, state = load_policy(args.checkpoint)
    trained = state.get("args", {})
    encoder = find_module(policy, GaussianEncoder)
    encoder.generator = torch.Generator().manual_seed(args.seed)
    bias = [float(x) / 100 for x in args.bias.split(",")]
    if len(bias) != 3:
        raise ValueError(f"--bias takes three numbers (cm) x,y,z, got {args.bias!r}")
    env = make_env(args.env_id, cameras=trained.get("cameras", "three_view"), image_size=trained.get("image_size", 64),
                   num_subtasks=args.num_subtasks, max_episode_steps=args.steps_per_subtask * args.num_subtasks)
    expert = PerceivedExpert(make_expert(env), encoder, args.mode, bias)
    episodes = []
    for i in tqdm(range(args.episodes), desc=f"perceived expert ({args.mode})"):
        env.set_seed(args.seed + i)
        expert.reset()
        with torch.no_grad():
            r = env.rollout(args.steps_per_subtask * args.num_subtasks, expert, break_when_any_done=True)
        episodes.append(dict(seed=args.seed + i, success=bool(r["next", "success"][..., -1, :].all()), length=int(r.shape[-1])))
    env.close()
    rate = sum(e["success"] for e in episodes) / len(episodes)
    out = dict(checkpoint=args.checkpoint, env_id=args.env_id, num_subtasks=args.num_subtasks, mode=args.mode,
               bias_cm=args.bias, success_rate=rate, episodes=episodes, errors_cm=error_table(expert.errors))
    print(f"| {args.env_id} | {args.num_subtasks} | object: {args.mode} (bias {args.bias} cm) | {100 * rate:.0f}% | {len(episodes)} episodes |")
    for name, table in out["errors_cm"].items():
        for where, (n, mean, std) in table.items():
            print(f"  {name:8s} {where:30s} n={n:5d} mean {[round(x, 2) for x in mean]} std {[round(x, 2) for x in std]} cm")
    path = Path(args.out) if args.out else Path(args.checkpoint).parent / f"perceived_{args.env_id}_{args.num_subtasks}_{args.mode}.json"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(out, indent=1))
    os.replace(tmp, path)
    print(f"written {path}")
    return out


if __name__ == "__main__":
    main()

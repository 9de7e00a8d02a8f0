"""Does a policy head for the object its instruction names? Its first action on fresh layouts.

    bash scripts/gm python recipes/grounding_probe.py runs/bc_curriculum/hb_tgt/checkpoint.pt --layouts 12

At an episode's first step the arm is in its rest pose, so the only thing that tells the expert
where to go is the scene plus the instruction (which cube, which bin). The probe resets the real
simulator on the first ``--layouts`` demonstration layouts (seed i with the training run's sub-task
schedule, so the same scenes the policy was trained on) and as many unseen ones (``--fresh-seed``..,
``--num-subtasks``), and compares the policy's first action (one DDIM sample) with the scripted
expert's. It prints the mean absolute error of the position action (x, y, z; units of 0.1 m), how
often the x and y signs agree (0.5 = a coin flip on which side the cube is), and, for policies with
a ``TargetHead``, its error on the TCP-to-object offset in cm and its *sensitivity*: how far (cm)
its predicted offset moves when the named object's Gaussians are moved 10 cm along y after the
encoder (10 = it tracks the object; 0 = it ignores it). Cheap (about a second a layout): run it
before spending an evaluation on a checkpoint.
"""
from __future__ import annotations

import argparse
import json

import torch

from gm_rl.modules.gaussian_encoder import GaussianEncoder


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--env-id", default="GM-HiddenBin-v1")
    p.add_argument("--layouts", type=int, default=12)
    p.add_argument("--num-subtasks", type=int, default=3)
    p.add_argument("--fresh-seed", type=int, default=30_000)
    return p.parse_args(argv)


def sensitivity_cm(policy, td, shift: float = 0.1) -> float:
    """|change| (cm) of the predicted TCP-to-object offset along y when the named object's live
    Gaussians and centroid move ``shift`` metres along y (``td``: a reset step, batch [1])."""
    from gm_rl.modules.gaussian_labeler import GaussianLabeler

    encoder, rest = policy.module[0], list(policy.module[1:])
    with torch.no_grad():
        base = GaussianLabeler()(encoder(td.clone()))
        pose = base.get(("privileged", "object_pose"))[0, :, :3]
        body = int((pose - base.get(("privileged", "target_pose"))[0, :3]).norm(dim=-1).argmin()) + 1  # label 0: ground
        group, labels = base.get(("live", "group"))[0], base.get(("live", "label", "body_id"))[0]
        mine = (labels == body) & (group >= 0)
        if not mine.any():
            return float("nan")  # the object has no token in this frame
        slot = int(torch.mode(group[mine]).values)
        outs = []
        for dy in (0.0, shift):
            t = base.clone()
            mean, centroid = t.get(("live", "mean")).clone(), t.get(("objects", "centroid")).clone()
            mean[0, group == slot, 1] += dy
            centroid[0, slot, 1] += dy
            t.set(("live", "mean"), mean)
            t.set(("objects", "centroid"), centroid)
            for module in rest:
                t = module(t)
            outs.append(t.get(("policy", "target_offset"))[0, 1] * 10)
    return float((outs[1] - outs[0]).abs())


def probe(policy, envs, seeds) -> dict:
    """First-step comparison over ``seeds`` (``envs(seed) -> (env, expert)``): {"mae_xyz",
    "sign_agree_xy", "target_cm"}."""
    errs, agree, target_cm, moved_cm = [], [], [], []
    for seed in seeds:
        env, expert = envs(seed)
        env.set_seed(seed)
        td = env.reset()
        label = expert(td.clone()).get("action").reshape(-1)
        torch.manual_seed(seed)
        with torch.no_grad():
            out = policy(td.clone())
        action = out.get("action").reshape(-1)
        errs.append((action - label).abs()[:3])
        agree.append((action[:2].sign() == label[:2].sign()).float())
        if ("policy", "target_offset") in out.keys(True, True):
            tcp = td.get(("privileged", "tcp_pose")).reshape(-1)[:3]
            truth = (td.get(("privileged", "target_pose")).reshape(-1)[:3] - tcp) * 100
            target_cm.append((out.get(("policy", "target_offset")).reshape(-1)[:3] * 10 - truth).norm())
            if isinstance(policy.module[0], GaussianEncoder):  # (a token2d policy has no Gaussians to move)
                moved_cm.append(sensitivity_cm(policy, td))
    result = dict(mae_xyz=torch.stack(errs).mean(0).tolist(), sign_agree_xy=torch.stack(agree).mean(0).tolist())
    if target_cm:
        result["target_cm"] = float(torch.stack(target_cm).mean())
    if moved_cm:
        result["sensitivity_cm_per_10cm"] = float(torch.tensor(moved_cm).nanmean())
    return result


def main(argv=None):
    args = parse_args(argv)
    from gm_rl.policy import load_policy
    from gm_rl.envs import make_env, make_expert

    from gm_rl.data.demos import schedule

    policy, cfg, state = load_policy(args.checkpoint)
    trained = state.get("args", {})
    demo_ks = [int(k) for k in str(trained.get("demo_subtasks", args.num_subtasks)).split(",")]
    built = {}

    def envs(seed):
        k = args.num_subtasks if seed >= args.fresh_seed else schedule(demo_ks, seed)
        if k not in built:
            env = make_env(args.env_id, cameras=trained.get("cameras", "three_view"),
                           image_size=trained.get("image_size", 64), memory=cfg, num_subtasks=k)
            built[k] = (env, make_expert(env))
        return built[k]

    out = {}
    for name, first in (("demo layouts", 0), ("fresh layouts", args.fresh_seed)):
        out[name] = probe(policy, envs, range(first, first + args.layouts))
        print(f"{name}: {json.dumps(out[name])}")
    for env, _ in built.values():
        env.close()
    return out


if __name__ == "__main__":
    main()

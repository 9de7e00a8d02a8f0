"""Does the memory hold the answer of HiddenBin's last sub-task? A probe of the memory alone, no policy.

    bash scripts/gm python recipes/memory_cue_probe.py data/demos/heldout_hb_k3_s60000 \
        --set memory.write_rule=geometric --set memory.capacity=4096 --sharpness 20

Replays recorded expert episodes of ``GM-HiddenBin-v1`` through a memory write stream (the
variant's bc_curriculum config, ``--set`` overrides, untrained weights unless ``--checkpoint``; as
``recipes/memory_quality.py`` does), and at every ``touch_lid`` step with the lids closed (they are
still open in the first steps after ``put_in_bin``, task revision 3) reads the memory under each lid
with ``target_head.memory_colour_cue``, the soft OR that ``policy.pointer_goal_memory`` adds to the
goal pointer's logits. Here the cue is given what a trained pointer would have to find itself: the
two lids' poses (privileged) and the palette colour of the cube the instruction names. The probe is
right at a step when the cue under the lid of the bin that holds the cube is the higher of the two.
It bounds what the pointer can get from the memory: a memory that lost the cube, or holds copies of
it over the other bin, cannot be read right whatever the head learns.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import memory_quality  # noqa: E402  (the variant configs and weights, shared with this probe)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("demo_dir", help="a GM-HiddenBin-v1 DemoDataset root")
    p.add_argument("--episodes", type=int, default=8, help="the first N episodes (0: all)")
    p.add_argument("--checkpoint", default=None, help="weights and base config of the write stream")
    p.add_argument("--sharpness", type=float, default=None, help="the cue's colour sharpness (default: the head's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from gm_rl import memory_analysis as ma
    from gm_rl.checkpoint import load_checkpoint
    from gm_rl.data import DemoDataset
    from gm_rl.envs.tasks.hidden_bin import KIND_TOUCH_LID, PALETTE
    from gm_rl.modules.target_head import MEMORY_CUE_SHARPNESS, memory_colour_cue
    from gm_rl.policy import make_policy

    dataset = DemoDataset(args.demo_dir)
    state = load_checkpoint(args.checkpoint) if args.checkpoint else None
    cfg, _ = memory_quality.variant_config(memory_quality._bc_recipe(), [a for o in args.overrides for a in ("--set", o)], state)
    torch.manual_seed(args.seed)
    policy = make_policy(cfg)
    if state is not None:
        ma.load_policy_weights(policy, state["policy"])
    stream = ma.MemoryStream(policy.eval(), seed=args.seed)
    sharpness = MEMORY_CUE_SHARPNESS if args.sharpness is None else args.sharpness
    right = total = episodes_right = 0
    indices = list(range(len(dataset)))[: args.episodes or None]
    for i in indices:
        ep = dataset.episode(i)
        touch = ep["privileged", "subtask_kind"].reshape(-1) == KIND_TOUCH_LID
        steps = (touch & ep["privileged", "lids_closed"].reshape(-1).bool()).nonzero().reshape(-1).tolist()
        if not steps:
            raise ValueError(f"{args.demo_dir} episode {i} has no touch_lid step with the lids closed: "
                             "is it a GM-HiddenBin-v1 dataset?")
        rec = ma.replay_episode(stream, ep, render_steps=steps)
        name = re.search(r"holds the (\w+) cube", str(ep["task", "instruction"][steps[0]])).group(1)
        want = torch.tensor(PALETTE[name]).reshape(1, 3)
        holder = int(ep["privileged", "cube_bin"][steps[0]])
        hits = []
        for t in steps:
            memory = rec["memories"][t]
            lids = ep["privileged", "lid_pose"][t, :, :3].reshape(1, 2, 3)
            weight = (memory["existence"] * memory["valid"])[None]
            cue = memory_colour_cue(memory["mean"][None], memory["color"][None], weight, lids, want, sharpness=sharpness)[0]
            hits.append(bool(cue[holder] > cue[1 - holder]))
        right, total, episodes_right = right + sum(hits), total + len(hits), episodes_right + all(hits)
        print(f"episode {i}: {name} cube in the {('left', 'right')[holder]} bin; right on {sum(hits)}/{len(hits)} "
              f"touch steps; cue at the last step: holder {float(cue[holder]):.3f}, other {float(cue[1 - holder]):.3f}")
    print(f"right on {right}/{total} touch steps; every step right in {episodes_right}/{len(indices)} episodes "
          f"(sharpness {sharpness:g})")
    return dict(right=right, total=total, episodes_right=episodes_right, episodes=len(indices))


if __name__ == "__main__":
    main()

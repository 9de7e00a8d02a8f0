"""A picture strip of one expert episode per task: the three views at the start and after every
sub-task completion.

    python recipes/task_strip.py                                     # the three GM- families
    python recipes/task_strip.py --env-ids GM-HiddenBin-v1 --num-subtasks 3 --image-size 128

Each column is a phase (start, then each completed sub-task, captioned with the instruction that
was just completed); each column holds the front, lateral and overhead views top to bottom.
Writes ``--out/<env>.png``.
"""
import argparse
import os
import textwrap

import numpy as np
import torch

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--env-ids", nargs="+", default=["GM-HiddenBin-v1", "GM-PutBack-v1", "GM-Sequence-v1"])
parser.add_argument("--num-subtasks", type=int, default=4)
parser.add_argument("--image-size", type=int, default=128)
parser.add_argument("--seed", type=int, default=1)
parser.add_argument("--out", default="docs/tasks")
args = parser.parse_args()

from PIL import Image, ImageDraw  # noqa: E402

from gm_rl.envs import make_env, make_expert  # noqa: E402
from gm_rl.plots import save_png  # noqa: E402

CAPTION = 40  # pixels of text under each column


def column(rgb_views: torch.Tensor, caption: str) -> np.ndarray:
    """[V,H,W,3] uint8 views + caption -> [V*H + CAPTION, W, 3]."""
    views = np.concatenate([v.numpy() for v in rgb_views], axis=0)
    text = Image.new("RGB", (views.shape[1], CAPTION), "white")
    draw = ImageDraw.Draw(text)
    draw.multiline_text((2, 1), "\n".join(textwrap.wrap(caption, width=views.shape[1] // 6)[:3]), fill="black")
    return np.concatenate([views, np.asarray(text)], axis=0)


for env_id in args.env_ids:
    env = make_env(env_id, cameras="three_view", image_size=args.image_size, seed=args.seed, num_subtasks=args.num_subtasks)
    with torch.no_grad():
        r = env.rollout(env.max_episode_steps, make_expert(env), break_when_any_done=True)[0]
    columns = [column(r["obs", "rgb"][0], "start: " + r["task", "instruction"][0])]
    for t in r["next", "task", "subtask_done"].squeeze(-1).nonzero().squeeze(-1).tolist():
        columns.append(column(r["next", "obs", "rgb"][t], f"t={t} done: " + r["task", "instruction"][t]))
    gap = np.full((columns[0].shape[0], 4, 3), 255, dtype=np.uint8)
    strip = np.concatenate([c for col in columns for c in (col, gap)][:-1], axis=1)
    path = save_png(strip, os.path.join(args.out, f"{env_id}.png"))
    print(f"{env_id}: {r.shape[0]} steps, success {bool(r['next', 'success'][-1])}; wrote {path}")
    env.close()

"""Smoke run of the env stack: build a camera-rig env, take a few random steps, save a PNG montage.

    python recipes/render_rig.py                      # PickCube-v1, three_view, 128x128
    python recipes/render_rig.py --env-id StackCube-v1 --cameras two_view --image-size 96 --steps 10

The montage has one column per view and rows rgb / depth / frame-local segmentation, for the
first and the last step.
"""
import argparse
import os

import numpy as np
import torch
from tqdm import tqdm

# ---- config -------------------------------------------------------------------------------
parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--env-id", default="PickCube-v1")
parser.add_argument("--cameras", default="three_view")
parser.add_argument("--image-size", type=int, default=128)
parser.add_argument("--steps", type=int, default=5)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--out", default="runs/render_rig")
args = parser.parse_args()

from gm_rl.envs import make_env  # noqa: E402  (after argparse so --help is instant)
from gm_rl.plots import save_png, view_montage  # noqa: E402

# ---- run ----------------------------------------------------------------------------------
torch.manual_seed(args.seed)
env = make_env(args.env_id, cameras=args.cameras, image_size=args.image_size, seed=args.seed)
td = env.reset()
frames = [view_montage(td, 0)]
for _ in tqdm(range(args.steps), desc=f"{args.env_id} {args.cameras}"):
    td = env.rand_step(td)
    td = env.step_mdp(td)
frames.append(view_montage(td, 0))
env.close()

path = os.path.join(args.out, f"{args.env_id}_{args.cameras}_{args.image_size}.png")
gap = np.full((8, frames[0].shape[1], 3), 255, dtype=np.uint8)
save_png(np.concatenate([frames[0], gap, frames[1]], axis=0), path)
print(f"views {env.camera_uids}: wrote {path}")

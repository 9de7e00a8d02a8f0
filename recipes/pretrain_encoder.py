"""Stage one of the paper's training: pre-train the FF-3DGS encoder with a multi-view render loss.

    python recipes/pretrain_encoder.py                              # PickCube-v1 frames, tiny preset
    python recipes/pretrain_encoder.py --env-id GM-HiddenBin-v1 --frames 64 --steps 300

Frames come from random-action rollouts of a three-view env. Each step encodes one frame's views
into live Gaussians and renders them (with our tile rasterizer) into every view; the loss is
L1 on colour over every surface pixel (rendered over black), L1 on depth where covered, and a
coverage term. The encoder
is then frozen for behaviour cloning (``GaussianEncoder.freeze``) and saved atomically to
``--out/encoder.pt`` with a loss curve ``--out/encoder_loss.png``.
"""
import argparse
import os

import torch
from tqdm import tqdm

# ---- config -------------------------------------------------------------------------------
parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--env-id", default="PickCube-v1")
parser.add_argument("--preset", default="tiny")
parser.add_argument("--image-size", type=int, default=64)
parser.add_argument("--frames", type=int, default=32)
parser.add_argument("--steps", type=int, default=150)
parser.add_argument("--lr", type=float, default=3e-3)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--out", default="runs/pretrain_encoder")
args = parser.parse_args()

from gm_rl.checkpoint import save_checkpoint  # noqa: E402
from gm_rl.config import as_dict, get_config  # noqa: E402
from gm_rl.envs import make_env  # noqa: E402
from gm_rl.modules.gaussian_encoder import GaussianEncoder  # noqa: E402
from gm_rl.render import rasterize_gaussians  # noqa: E402

torch.manual_seed(args.seed)
cfg = get_config(args.preset)

# ---- frames -------------------------------------------------------------------------------
env = make_env(args.env_id, cameras="three_view", image_size=args.image_size, seed=args.seed)
frames = []
td = env.reset()
for _ in tqdm(range(args.frames), desc="collecting frames"):
    td = env.step_mdp(env.rand_step(td))
    frames.append(td.select("obs").clone())
env.close()

# ---- training -----------------------------------------------------------------------------
encoder = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
encoder.generator = torch.Generator().manual_seed(args.seed)
optim = torch.optim.Adam(encoder.parameters(), lr=args.lr)
losses = []
bar = tqdm(range(args.steps), desc="render loss")
for step in bar:
    frame = frames[step % len(frames)]
    live = encoder(frame.clone())["live"]
    obs = frame["obs"]
    loss = 0.0
    views = obs["rgb"].shape[1]
    for v in range(views):
        out = rasterize_gaussians(
            live["mean"][0], live["log_scale"][0], live["quat"][0], live["opacity"][0], live["color"][0],
            obs["intrinsics"][0, v], obs["cam2world"][0, v], args.image_size, args.image_size, valid=live["valid"][0],
        )
        target = obs["rgb"][0, v].float() / 255.0
        depth = obs["depth"][0, v]
        hit = (depth > 0).float()
        # rendered over black: uncovered surface pixels cost their full colour, so the encoder
        # cannot lower the loss by fading its Gaussians out
        loss = loss + ((out["color"] - target).abs().mean(-1) * hit).mean()
        loss = loss + ((out["depth"] - depth).abs() * hit * out["alpha"].detach()).mean()
        loss = loss + 0.1 * ((1 - out["alpha"]) * hit).mean()
    loss = loss / views
    optim.zero_grad()
    loss.backward()
    optim.step()
    losses.append(float(loss))
    bar.set_postfix(loss=f"{losses[-1]:.4f}")

# ---- outputs ------------------------------------------------------------------------------
os.makedirs(args.out, exist_ok=True)
encoder.freeze()
save_checkpoint({"encoder": encoder.state_dict(), "config": as_dict(cfg), "losses": losses, "args": vars(args)},
                os.path.join(args.out, "encoder.pt"))
import matplotlib.pyplot as plt  # noqa: E402

fig, ax = plt.subplots(figsize=(5, 3))
ax.plot(losses)
ax.set_xlabel("step")
ax.set_ylabel("multi-view render loss")
ax.set_title(f"encoder pre-training ({args.env_id})")
fig.tight_layout()
fig.savefig(os.path.join(args.out, "encoder_loss.png"), dpi=100)
first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
print(f"render loss {first:.4f} -> {last:.4f}; wrote {args.out}/encoder.pt")

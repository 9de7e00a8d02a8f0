"""The paper's qualitative memory figures from a real episode: RGB per phase, the memory rendered
from the front camera, the eta heatmap, and the memory size with inserts and prunes per step.

    python recipes/memory_figure.py                                  # GM-PutBack-v1, expert actions
    python recipes/memory_figure.py --env-id GM-HiddenBin-v1 --checkpoint runs/bc_curriculum/hb_full/checkpoint.pt

The task's scripted expert drives the robot while the memory modules (encoder, UMA read/write)
run on every step, so the memory is built from a real, successful episode. Without
``--checkpoint`` the memory modules are untrained (eta then stays near its initial value).
Writes ``--out/<env>_memory.png`` and ``--out/<env>_memory_size.png``.
"""
import argparse
import os

import numpy as np
import torch
from tqdm import tqdm

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--env-id", default="GM-PutBack-v1")
parser.add_argument("--num-subtasks", type=int, default=2)
parser.add_argument("--image-size", type=int, default=96)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--preset", default="tiny")
parser.add_argument("--checkpoint", default=None,
                    help="a bc_curriculum checkpoint (its config and trained memory modules), or a state dict with a 'memory' entry")
parser.add_argument("--encoder", default=None, help="pre-trained encoder (recipes/pretrain_encoder.py output)")
parser.add_argument("--out", default="docs")
args = parser.parse_args()

from tensordict.nn import TensorDictSequential  # noqa: E402

from gm_rl.checkpoint import load_checkpoint  # noqa: E402
from gm_rl.config import get_config  # noqa: E402
from gm_rl.envs import make_env, make_expert  # noqa: E402
from gm_rl.modules.gaussian_encoder import GaussianEncoder  # noqa: E402
from gm_rl.modules.gaussian_labeler import GaussianLabeler  # noqa: E402
from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries  # noqa: E402
from gm_rl.modules.text_encoder import TextEncoder  # noqa: E402
from gm_rl.plots import save_png  # noqa: E402
from gm_rl.render import render_memory  # noqa: E402

torch.manual_seed(args.seed)
state = load_checkpoint(args.checkpoint) if args.checkpoint else None
if state is not None and "policy" in state:  # a bc_curriculum checkpoint: its config and trained modules
    from gm_rl.config import config_from_dict
    from gm_rl.policy import find_module, make_policy

    cfg = config_from_dict(state["config"]).replace(**{"policy.subtask_source": "env"})  # the expert drives
    trained = make_policy(cfg)
    trained.load_state_dict(state["policy"])
    parts = [find_module(trained, c) for c in (GaussianEncoder, TextEncoder, ReadQueries, GaussianMemory)]
else:
    cfg = get_config(args.preset)
    parts = [GaussianEncoder(cfg.encoder, cfg.memory.feature_dim), TextEncoder(), ReadQueries(cfg), GaussianMemory(cfg)]
    if state is not None:
        TensorDictSequential(*parts).load_state_dict(state["memory"], strict=False)
if args.encoder:
    parts[0].load_state_dict(load_checkpoint(args.encoder)["encoder"])
env = make_env(args.env_id, cameras="three_view", image_size=args.image_size, memory=cfg, seed=args.seed,
               num_subtasks=args.num_subtasks)
memory_modules = TensorDictSequential(parts[0], GaussianLabeler(), *parts[1:])
policy = TensorDictSequential(memory_modules, make_expert(env))

with torch.no_grad():
    rollout = env.rollout(env.max_episode_steps, policy, break_when_any_done=True)
rollout = rollout[0]
steps = rollout.shape[0]
events = rollout["next", "task", "subtask_done"].squeeze(-1).nonzero().squeeze(-1).tolist()
phases = sorted({0, *events, steps - 1})[:6]
print(f"{args.env_id}: {steps} steps, success {bool(rollout['next', 'success'][-1])}, phases at steps {phases}")

h = w = args.image_size
rows = [[], [], []]
for t in tqdm(phases, desc="rendering"):
    mem = rollout["next", "memory"][t]
    k, c2w = rollout["obs", "intrinsics"][t, 0], rollout["obs", "cam2world"][t, 0]
    rows[0].append(rollout["next", "obs", "rgb"][t, 0].numpy())
    rows[1].append((render_memory(mem, k, c2w, h, w).numpy() * 255).astype(np.uint8))
    rows[2].append((render_memory(mem, k, c2w, h, w, eta=rollout["uma", "eta"][t]).numpy() * 255).astype(np.uint8))
image = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
os.makedirs(args.out, exist_ok=True)
path = save_png(image, os.path.join(args.out, f"{args.env_id}_memory.png"))

import matplotlib.pyplot as plt  # noqa: E402

size = rollout["next", "memory", "valid"].sum(-1).numpy()
fig, (a, b) = plt.subplots(2, 1, figsize=(6, 4), sharex=True)
a.plot(size, color="k")
a.axhline(cfg.memory.capacity, ls="--", color="gray", label="cap")
a.set_ylabel("live Gaussians")
a.legend()
b.bar(np.arange(steps), rollout["uma", "inserted"].numpy(), color="tab:green", label="inserted")
b.bar(np.arange(steps), -rollout["uma", "pruned"].numpy(), color="tab:red", label="pruned")
for e in events:
    b.axvline(e, color="gray", lw=0.5)
b.set_xlabel("step (grey: sub-task completions)")
b.legend()
fig.suptitle(f"memory size, {args.env_id}")
fig.tight_layout()
fig.savefig(os.path.join(args.out, f"{args.env_id}_memory_size.png"), dpi=100)
print(f"wrote {path} (rows: rgb front view, memory render, eta heatmap; columns: phases {phases})")
env.close()

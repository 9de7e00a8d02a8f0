"""Open-loop imitation error of a checkpoint on demonstration episodes: the policy's sampled first
action against the expert's, step by step, on the recorded observations (no closed loop).

    bash scripts/gm python recipes/open_loop_error.py runs/bc_curriculum/hb_step_nomem/checkpoint.pt \
        --demo-dir data/demos/GM-HiddenBin-v1_three_view_64_k2-3-3-4-5 --episodes 0 1 --steps 40

Two paths, which should agree: (a) "cached", the training path (``SequenceBC.forward_step`` on the
frozen encoder's cached outputs, then DDIM sampling); (b) "full", the whole ``TensorDictSequential``
on the raw recorded step, as in a rollout. Each step starts from an empty memory, so this measures
the memory-free part of the policy. Prints the mean absolute error per action dimension (action
units: 0.1 m, 0.1 rad, gripper +-1).
"""
import argparse

import torch

from gm_rl.bc import SequenceBC, cache_episode
from gm_rl.checkpoint import load_checkpoint
from gm_rl.config import config_from_dict
from gm_rl.data import DemoDataset
from gm_rl.memory.state import empty_memory
from gm_rl.modules.action_head import DiffusionActionHead
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.gaussian_memory import COMPLETED, SUBTASK
from gm_rl.modules.text_encoder import TextEncoder
from gm_rl.policy import find_module, make_policy

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("checkpoint")
parser.add_argument("--demo-dir", required=True)
parser.add_argument("--episodes", type=int, nargs="+", default=[0, 1])
parser.add_argument("--steps", type=int, default=40, help="first steps of each episode")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

state = load_checkpoint(args.checkpoint)
cfg = config_from_dict(state["config"])
policy = make_policy(cfg)
policy.load_state_dict(state["policy"])
policy.eval()
trainer = SequenceBC(policy, torch.optim.SGD(policy.parameters(), lr=0.0))  # only its forward_step is used
head = find_module(policy, DiffusionActionHead)
encoder, text = find_module(policy, GaussianEncoder), find_module(policy, TextEncoder)
dataset = DemoDataset(args.demo_dir)
torch.manual_seed(args.seed)

with torch.no_grad():
    for i in args.episodes:
        episode = dataset.episode(i)
        cached = cache_episode(episode, encoder, text, cfg.policy.horizon)
        cached_err, full_err = [], []
        for t in range(min(cached.shape[0], args.steps)):
            step = torch.tensor([[t]])
            td = cached[t:t + 1].clone(False)
            td.set("memory", empty_memory(cfg.memory.spec(), 1))
            td.set("step_count", step)
            td.set("write_memory", torch.zeros(1, 1, dtype=torch.bool))
            sampled = head(trainer.forward_step(td)).get("action")
            cached_err.append((sampled - episode["action"][t:t + 1]).abs())
            raw = episode[t:t + 1].clone(False)
            raw.set("memory", empty_memory(cfg.memory.spec(), 1))
            raw.set("step_count", step)
            raw.set(SUBTASK, torch.zeros(1, 1, dtype=torch.long))
            raw.set(COMPLETED, torch.zeros(1, 1, dtype=torch.bool))
            full_err.append((policy(raw)["action"] - episode["action"][t:t + 1]).abs())
        print(f"episode {i}: MAE per dim [dx dy dz rx ry rz g]\n"
              f"  cached {torch.cat(cached_err).mean(0).numpy().round(3)}\n"
              f"  full   {torch.cat(full_err).mean(0).numpy().round(3)}")

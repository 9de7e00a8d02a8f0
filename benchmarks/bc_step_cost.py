"""Training cost per demonstration step: the recipe's single-step phase against its sequence phase,
measured in one run on the same cached episodes (the ratio is what to read; these cores are shared).

    bash scripts/gm python benchmarks/bc_step_cost.py --demo-dir data/demos/GM-HiddenBin-v1_three_view_64_k2-3-3-4-5

Phase 1 (``SequenceBC.single_step``): shuffled single steps, each with an empty memory, whose write
is skipped (nothing reads it). Phase 2 (``SequenceBC.step``): whole episodes with the memory threaded
through time, truncated BPTT. Both use the recipe's tiny sizes (``recipe_config``) and one thread.
"""
import argparse
import importlib.util
import sys
import time
from pathlib import Path

import torch

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--demo-dir", required=True, help="a dataset written by recipes/collect_demos.py")
parser.add_argument("--episodes", type=int, default=6, help="episodes to cache")
parser.add_argument("--step-batch", type=int, default=64)
parser.add_argument("--sequence-batch", type=int, default=4)
parser.add_argument("--repeats", type=int, default=3)
args = parser.parse_args()
torch.set_num_threads(1)

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "bc_curriculum.py"
spec = importlib.util.spec_from_file_location("bc_curriculum", RECIPE)
recipe = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = recipe
spec.loader.exec_module(recipe)

from gm_rl.bc import SequenceBC, cache_dataset, collate, fit_normalizers, sample_steps  # noqa: E402
from gm_rl.data import DemoDataset  # noqa: E402
from gm_rl.policy import make_policy  # noqa: E402

cfg = recipe.recipe_config(recipe.parse_args([]))
torch.manual_seed(0)
policy = make_policy(cfg)
episodes = cache_dataset(DemoDataset(args.demo_dir), policy, range(args.episodes))
fit_normalizers(policy, episodes)
trainer = SequenceBC(policy, torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-3), tbptt=8)
generator = torch.Generator().manual_seed(0)
pool = list(range(len(episodes)))
single, sequence = [], []
for r in range(args.repeats + 1):  # interleaved, the first round is warm-up
    batch = sample_steps(episodes, pool, args.step_batch, generator)
    start = time.perf_counter()
    trainer.single_step(batch)
    t_single = (time.perf_counter() - start) / batch.shape[0]
    batch = collate([episodes[(r + i) % len(episodes)] for i in range(args.sequence_batch)])
    start = time.perf_counter()
    trainer.step(batch)
    t_sequence = (time.perf_counter() - start) / int(batch.get("mask").sum())
    if r:
        single.append(t_single)
        sequence.append(t_sequence)
s, q = min(single), min(sequence)
print(f"single-step phase (B={args.step_batch}): {s * 1e3:.1f} ms per demonstration step")
print(f"sequence phase (B={args.sequence_batch} episodes): {q * 1e3:.1f} ms per demonstration step")
print(f"ratio single / sequence: {s / q:.2f}")

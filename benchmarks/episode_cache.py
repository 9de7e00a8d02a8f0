"""What the episode cache saves a training stage: computing the cached episodes (frozen encoder, and
the ghost replay under the ``putback`` profile) against reading them back from the disk cache, in one
run on the same episodes (the ratio is what to read; these cores are shared).

    bash scripts/gm python benchmarks/episode_cache.py --demo-dir data/demos_funnel/GM-PutBack-v1_three_view_64_k2-3-3

Each round builds the policy as ``recipes/bc_curriculum.py`` does (seeded init and pixel sampling),
then computes the episodes without the cache, and reads them from a fresh cache entry written by the
first round (``gm_rl.data.episode_cache``). One thread. The entry is written to a temporary folder
and deleted at the end.
"""
import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import torch

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--demo-dir", required=True, help="a dataset written by recipes/collect_demos.py")
parser.add_argument("--profile", default="putback", help="gm_rl/profiles.py profile (putback: with the ghost replay)")
parser.add_argument("--episodes", type=int, default=16, help="episodes to cache")
parser.add_argument("--repeats", type=int, default=2)
args = parser.parse_args()
torch.set_num_threads(1)

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "bc_curriculum.py"
spec = importlib.util.spec_from_file_location("bc_curriculum", RECIPE)
recipe = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = recipe
spec.loader.exec_module(recipe)

from gm_rl.bc import cache_dataset  # noqa: E402
from gm_rl.data import DemoDataset  # noqa: E402
from gm_rl.modules.gaussian_encoder import GaussianEncoder  # noqa: E402
from gm_rl.policy import find_module, make_policy  # noqa: E402

cfg = recipe.recipe_config(recipe.parse_args(["--profile", args.profile]))
dataset = DemoDataset(args.demo_dir)
indices = range(min(args.episodes, len(dataset)))


def fresh_policy():
    torch.manual_seed(0)
    policy = make_policy(cfg)
    find_module(policy, GaussianEncoder).generator = torch.Generator().manual_seed(0)
    return policy


with tempfile.TemporaryDirectory() as cache:
    cache_dataset(dataset, fresh_policy(), indices, progress=False, relabel=True, cache_dir=cache)  # writes the entry
    size = sum(p.stat().st_size for p in Path(cache).glob("*.pt"))
    computed, read = [], []
    for _ in range(args.repeats):  # interleaved
        policy = fresh_policy()
        start = time.perf_counter()
        cache_dataset(dataset, policy, indices, progress=False, relabel=True)
        computed.append(time.perf_counter() - start)
        policy = fresh_policy()
        start = time.perf_counter()
        cache_dataset(dataset, policy, indices, progress=False, relabel=True, cache_dir=cache)
        read.append(time.perf_counter() - start)
c, r = min(computed), min(read)
steps = sum(dataset.metas[i]["length"] for i in indices)
print(f"{len(indices)} episodes ({steps} steps), profile {args.profile!r}, entry {size / 2 ** 20:.0f} MiB")
print(f"computed: {c:.1f} s ({c / steps * 1e3:.1f} ms per step); read from the cache: {r:.1f} s "
      f"({r / steps * 1e3:.2f} ms per step); computed / read = {c / r:.1f}x")

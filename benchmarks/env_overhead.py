"""Wrapper overhead of ``make_env`` over the raw ManiSkill env, measured in one run.

    python benchmarks/env_overhead.py                          # PickCube-v1, three_view, 128x128
    python benchmarks/env_overhead.py --cameras single --image-size 64 --rounds 20

Both envs are the same rigged task class, obs mode and controller, in the same process. Rounds
alternate (raw block, wrapped block, ...) so machine noise hits both alike; the wrapped env is
driven the way a TorchRL rollout drives it (``env.step`` + ``step_mdp``). Prints steps/s of each
and the ratio wrapped/raw time per step (target <= 1.05 at three_view 128x128).
"""
import argparse
import time

import torch
from tqdm import tqdm

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--env-id", default="PickCube-v1")
parser.add_argument("--cameras", default="three_view")
parser.add_argument("--image-size", type=int, default=128)
parser.add_argument("--rounds", type=int, default=12)
parser.add_argument("--steps-per-round", type=int, default=10)
parser.add_argument("--warmup", type=int, default=5)
args = parser.parse_args()

from gm_rl.envs import make_env  # noqa: E402
from gm_rl.envs.maniskill_env import OBS_MODE, lookup_env_spec  # noqa: E402
from gm_rl.envs.rigs import rigged_task_class  # noqa: E402

torch.manual_seed(0)
spec = lookup_env_spec(args.env_id)
raw = rigged_task_class(spec.cls, args.cameras, args.image_size)(
    **spec.default_kwargs, num_envs=1, obs_mode=OBS_MODE, control_mode="pd_ee_delta_pose",
    sim_backend="cpu", render_backend="cpu",
)
wrapped = make_env(args.env_id, cameras=args.cameras, image_size=args.image_size, seed=0)
actions = torch.rand(args.steps_per_round, 1, 7) * 2 - 1


def run_raw():
    raw.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        raw.step(a)
    return time.perf_counter() - start


def run_wrapped():
    td = wrapped.reset()
    start = time.perf_counter()
    for a in actions:
        td = wrapped.step_mdp(wrapped.step(td.set("action", a)))
    return time.perf_counter() - start


for _ in range(max(1, args.warmup // args.steps_per_round + 1)):
    run_raw(), run_wrapped()
t_raw = t_wrapped = 0.0
for r in tqdm(range(args.rounds), desc="interleaved rounds"):
    if r % 2:  # alternate which goes first, so drift within a round cancels
        t_wrapped += run_wrapped(); t_raw += run_raw()
    else:
        t_raw += run_raw(); t_wrapped += run_wrapped()
n = args.rounds * args.steps_per_round
print(f"{args.env_id} {args.cameras} {args.image_size}x{args.image_size}, {n} steps each")
print(f"raw ManiSkill : {n / t_raw:7.2f} steps/s ({1000 * t_raw / n:6.1f} ms/step)")
print(f"make_env      : {n / t_wrapped:7.2f} steps/s ({1000 * t_wrapped / n:6.1f} ms/step)")
print(f"ratio wrapped/raw time per step: {t_wrapped / t_raw:.3f} (target <= 1.05)")
raw.close()
wrapped.close()

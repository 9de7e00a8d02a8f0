"""UMA read + write cost against memory size, at the paper's dimensions, measured in one run.

    python benchmarks/uma_scaling.py                       # N in 4K..64K, d=768, L=6, K=64, N_o=20
    python benchmarks/uma_scaling.py --sizes 4096 8192 --repeats 1

For each N: the time of one GaussianMemory step (tokenize memory, L UMA layers, write), the ratio
to N=32K, and the fraction of this machine's measured float32 matmul rate the step reaches,
counting the FLOPs of the dominant terms (per layer: K/V projections 2*N*d*2d, attention
2*2*(N_o+K)*N*d; the memory tokenizer 2*N*(in*d + d*d) + PE projections).
Then, at the tiny preset, one full policy step (``make_policy``: encoder, text, read queries, UMA
read/write, 2D tokens, backbone, 10 DDIM steps of the action head, completion head) against the
three-camera env step it follows, interleaved (target ratio <= 1.0).
"""
import argparse
import time

import torch

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--sizes", nargs="+", type=int, default=[4096, 8192, 16384, 32768, 65536])
parser.add_argument("--repeats", type=int, default=2)
parser.add_argument("--skip-policy", action="store_true", help="skip the tiny policy vs env-step ratio")
args = parser.parse_args()

from gm_rl.config import get_config  # noqa: E402
from gm_rl.memory import empty_memory  # noqa: E402
from gm_rl.modules.gaussian_memory import GaussianMemory  # noqa: E402


def matmul_rate(n=2048, reps=5):
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - start)


def full_memory(cfg, n):
    """A memory of n live Gaussians in 64 objects spread over the workspace."""
    mem = empty_memory(cfg.memory.spec(), 1)
    g = torch.Generator().manual_seed(0)
    mem["mean"] = torch.rand(1, n, 3, generator=g) - 0.5
    mem["log_scale"] = torch.full((1, n, 3), -5.0)
    mem["opacity"] = torch.full((1, n, 1), 0.5)
    mem["object_id"] = torch.randint(0, 64, (1, n), generator=g)
    mem["existence"] = torch.full((1, n), 0.9)
    mem["valid"] = torch.ones(1, n, dtype=torch.bool)
    return mem


def step_inputs(cfg, n):
    from tensordict import TensorDict

    m, n_o, d = cfg.encoder.live_gaussians, cfg.encoder.max_objects, cfg.uma.dim
    g = torch.Generator().manual_seed(1)
    live = dict(
        mean=torch.rand(1, m, 3, generator=g) - 0.5, log_scale=torch.full((1, m, 3), -5.0),
        quat=torch.tensor([1.0, 0, 0, 0]).expand(1, m, 4).clone(), opacity=torch.full((1, m, 1), 0.5),
        color=torch.rand(1, m, 3, generator=g), feature=torch.zeros(1, m, cfg.memory.feature_dim),
        valid=torch.ones(1, m, dtype=torch.bool), group=torch.randint(0, n_o, (1, m), generator=g),
    )
    objects = dict(centroid=torch.rand(1, n_o, 3, generator=g) - 0.5, mask=torch.ones(1, n_o, dtype=torch.bool))
    return TensorDict(
        {"live": live, "objects": objects, "memory": full_memory(cfg, n), "step_count": torch.tensor([[10]]),
         "task": {"subtask": torch.tensor([[0]])}, "uma": {"read_queries": torch.randn(1, cfg.uma.num_read, d)}},
        batch_size=[1],
    )


def flops(cfg, n):
    d, layers, q = cfg.uma.dim, cfg.uma.layers, cfg.encoder.max_objects + cfg.uma.num_read
    per_layer = 2 * n * d * 2 * d + 2 * 2 * q * n * d
    tokenizer = 2 * n * ((3 + 6 + 1 + 3 + cfg.memory.feature_dim) * d + d * d) + 2 * n * (39 + 2 * cfg.memory.time_bands) * d
    return layers * per_layer + tokenizer


def main():
    import dataclasses

    torch.manual_seed(0)
    rate = matmul_rate()
    print(f"machine float32 matmul rate: {rate / 1e9:.1f} GFLOP/s ({torch.get_num_threads()} threads)")
    times = {}
    for n in args.sizes:
        cfg = get_config("paper")
        cfg.memory = dataclasses.replace(cfg.memory, capacity=n)
        module = GaussianMemory(cfg).eval()
        td = step_inputs(cfg, n)
        with torch.no_grad():
            module(td.clone())
            start = time.perf_counter()
            for _ in range(args.repeats):
                module(td.clone())
        times[n] = (time.perf_counter() - start) / args.repeats
    ref = times.get(32768, max(times.values()))
    print(f"{'N':>7} {'read+write s':>13} {'ratio to 32K':>13} {'GFLOP':>8} {'of matmul rate':>15}")
    for n, t in times.items():
        print(f"{n:>7} {t:13.3f} {t / ref:13.2f} {flops(get_config('paper'), n) / 1e9:8.1f} {flops(get_config('paper'), n) / t / rate:14.0%}")
    if 65536 in times and 32768 in times:
        print(f"64K / 32K = {times[65536] / times[32768]:.2f} (target <= 2.2: at most linear in N)")
    if not args.skip_policy:
        policy_vs_env()


def policy_vs_env(steps=8):
    from gm_rl.envs import make_env
    from gm_rl.policy import make_policy

    cfg = get_config("tiny")
    env = make_env("GM-HiddenBin-v1", cameras="three_view", image_size=128, memory=cfg, seed=0)
    policy = make_policy(cfg, env).eval()  # the whole policy: encoder, UMA read/write, backbone, DDIM head
    td = env.reset()
    t_policy = t_env = 0.0
    with torch.no_grad():
        for i in range(steps + 2):
            a = time.perf_counter()
            td = policy(td)
            b = time.perf_counter()
            td = env.step_mdp(env.step(td))
            c = time.perf_counter()
            if i >= 2:  # warm-up
                t_policy += b - a
                t_env += c - b
    print(f"tiny policy step {1000 * t_policy / steps:.0f} ms vs three_view 128x128 env step "
          f"{1000 * t_env / steps:.0f} ms: ratio {t_policy / t_env:.2f} (target <= 1.0)")


if __name__ == "__main__":
    main()

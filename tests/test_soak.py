"""A short soak (gm_rl.soak) on the real simulator: the memory stays under its cap, finite, across resets.

The 5,000-step run with RSS reporting is ``benchmarks/soak.py``; this one runs the same loop for 60
steps with a small memory, so the cap is reached and insertion must replace entries.
"""
import pytest
import torch

from gm_rl.config import get_config
from gm_rl.envs import make_env
from gm_rl.policy import make_policy
from gm_rl.soak import soak

pytestmark = pytest.mark.sim


def test_soak_60_steps_stays_under_cap_and_finite():
    torch.manual_seed(0)
    # 256 slots against 128 live Gaussians a step: full after a few writes, then replacement
    cfg = get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128,
                                        "memory.visibility_aware": True})
    env = make_env("GM-HiddenBin-v1", cameras="two_view", image_size=32, seed=0, memory=cfg,
                   num_subtasks=2, max_episode_steps=20)
    policy = make_policy(cfg, env).eval()
    out = soak(policy, env, 60, cfg.memory.capacity, report_every=20, progress=False)
    env.close()
    assert out["steps"] == 60
    assert out["episodes"] == 3  # the loop crossed two resets and the memory came back empty
    assert not out["cap_exceeded"] and not out["nan_steps"], out
    assert 0 < out["max_size"] <= cfg.memory.capacity
    assert out["inserts"] > 0 and out["writes"] > 0
    assert all(r > 0 for r in out["series"]["rss_mib"])

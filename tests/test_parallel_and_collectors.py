"""Batching CPU envs in worker processes (ParallelEnv) and collecting with TorchRL collectors."""
import functools

import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs.utils import check_env_specs

from gm_rl.envs import make_env

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def parallel_env():
    env = make_env("PickCube-v1", num_envs=2, cameras="two_view", image_size=32, seed=3)
    yield env
    env.close()


def test_parallel_env_batches_workers(parallel_env):
    env = parallel_env
    assert env.batch_size == (2,)
    check_env_specs(env)
    td = env.reset()
    assert td["obs", "rgb"].shape == (2, 2, 32, 32, 3)
    assert td["task", "instruction"][1] == td["task", "instruction"][0]
    # workers are seeded differently, so their layouts differ
    assert not torch.allclose(td["privileged", "object_pose"][0], td["privileged", "object_pose"][1])


def test_partial_reset_resets_only_masked_envs(parallel_env):
    env = parallel_env
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)["next"]
    before = td["obs", "proprio"].clone()
    td.set("_reset", torch.tensor([[True], [False]]))
    out = env.reset(td)
    torch.testing.assert_close(out["obs", "proprio"][1], before[1])  # untouched
    assert not torch.allclose(out["obs", "proprio"][0], before[0])  # back to its initial pose


def test_single_env_reset_mask_false_keeps_state(cached_env):
    env = cached_env("PickCube-v1", "single", 32)
    td = env.reset()
    td = env.rand_step(td)["next"]
    out = env.reset(td.clone().set("_reset", torch.tensor([[False]])))
    torch.testing.assert_close(out["obs", "proprio"], td["obs", "proprio"])


def _build(seed):
    return make_env("PickCube-v1", cameras="single", image_size=32, seed=seed, max_episode_steps=5)


def test_collector_random_policy():
    collector = Collector(
        functools.partial(_build, 0), policy=None, frames_per_batch=6, total_frames=12
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[0]
    assert batch.numel() == 6 and batch["obs", "rgb"].dtype == torch.uint8
    assert batch["next", "done"].any()  # max_episode_steps=5 within 6 frames: auto-reset happened
    assert (batch["collector", "traj_ids"].unique().numel()) == 2


def test_multisync_collector_random_policy():
    collector = MultiSyncCollector(
        [functools.partial(_build, 1), functools.partial(_build, 2)],
        policy=None,
        frames_per_batch=8,
        total_frames=8,
    )
    batches = list(collector)
    collector.shutdown()
    assert sum(b.numel() for b in batches) == 8
    b = batches[0]
    assert b["obs", "depth"].dtype == torch.float32
    assert torch.isfinite(b["next", "reward"]).all()


def test_in_process_evaluation_is_reproducible_and_keeps_the_callers_generator():
    """``evaluate(workers=0)`` seeds torch's global generator from the factory's seed (the frozen
    encoder and any policy noise draw from it), inside ``fork_rng``: two runs take the same actions
    and the caller's generator state is untouched. (Before, the same seed gave different episodes.)"""
    from gm_rl.evaluation import evaluate

    def noisy(td):
        return td.set("action", torch.rand(*td.batch_size, 7) * 2 - 1)

    factory = functools.partial(make_env, "PickCube-v1", cameras="none", seed=5, max_episode_steps=4)
    factory.seed = 5

    def actions():
        seen = []
        evaluate(noisy, factory, 2, frames_per_batch=4, progress=False, recorder=lambda b: seen.append(b["action"].clone()))
        return torch.cat(seen)

    torch.manual_seed(123)
    state = torch.get_rng_state()
    first, second = actions(), actions()
    assert torch.equal(first, second)
    assert torch.equal(torch.get_rng_state(), state)

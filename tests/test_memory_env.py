"""The Gaussian memory as env state on the real simulator: primer, step_mdp, partial reset, Collector."""
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs
from torchrl.modules.utils import get_primers_from_module

from gm_rl.config import get_config
from gm_rl.envs import make_env
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
from gm_rl.modules.text_encoder import TextEncoder

pytestmark = pytest.mark.sim


def untrained_policy(cfg):
    """Encoder -> text -> read queries -> UMA read/write -> an untrained linear action head."""
    head = TensorDictModule(
        nn.Sequential(nn.Flatten(-2), nn.Linear(cfg.uma.num_read * cfg.uma.llm_dim, 7), nn.Tanh()),
        in_keys=[("uma", "z_mem")], out_keys=["action"],
    )
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    return TensorDictSequential(enc, TextEncoder(), ReadQueries(cfg), GaussianMemory(cfg), head)


@pytest.fixture(scope="module")
def cfg():
    return get_config("tiny").replace(**{"memory.capacity": 1024, "encoder.live_gaussians": 256})


def test_memory_env_specs_and_empty_reset(cfg):
    env = make_env("PickCube-v1", cameras="two_view", image_size=48, memory=cfg, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td["memory", "mean"].shape == (1, 1024, 3)
    assert not td["memory", "valid"].any() and (td["memory", "object_id"] == -1).all()
    env.close()


def test_primer_from_module_matches_env_memory(cfg):
    policy = untrained_policy(cfg)
    primer = get_primers_from_module(policy)
    assert ("memory", "existence") in primer.primers.keys(True, True)


@pytest.mark.parametrize(
    "cameras,size", [("single", 32), pytest.param("three_view", 64, marks=pytest.mark.slow)]
)
def test_rollout_50_steps_keeps_memory_valid_and_carried(cfg, cameras, size):
    env = make_env("PickCube-v1", cameras=cameras, image_size=size, memory=cfg, seed=0)
    policy = untrained_policy(cfg)
    with torch.no_grad():
        r = env.rollout(50, policy, break_when_any_done=False)
    live = r["next", "memory", "valid"].sum(-1).squeeze(0)
    assert (live > 0).all() and (live <= cfg.memory.capacity).all()
    # the memory that step t+1 reads is the one step t wrote
    torch.testing.assert_close(r["memory", "mean"][0, 1:], r["next", "memory", "mean"][0, :-1])
    assert torch.isfinite(r["next", "memory", "mean"]).all()
    assert torch.isfinite(r["next", "memory", "existence"]).all()
    assert r["step_count"][0, :, 0].tolist() == list(range(50))
    ids = r["next", "memory", "object_id"][0, -1][r["next", "memory", "valid"][0, -1]]
    assert ids.unique().numel() >= 2  # table + cube + robot tokens get memory objects
    # reset empties it again
    td = env.reset()
    assert not td["memory", "valid"].any()
    env.close()


def test_collector_carries_memory_and_can_drop_it(cfg):
    policy = untrained_policy(cfg)
    build = lambda: make_env("PickCube-v1", cameras="single", image_size=32, memory=cfg, seed=1, max_episode_steps=4)  # noqa: E731
    drop = lambda td: td.exclude("memory", ("next", "memory"))  # noqa: E731
    collector = Collector(build, policy, frames_per_batch=6, total_frames=6, postproc=drop)
    batch = next(iter(collector))
    collector.shutdown()
    assert "memory" not in batch.keys() and ("next", "memory") not in batch.keys(True)
    assert batch.numel() == 6 and batch["next", "done"].any()
    assert (batch["uma", "inserted"][batch["step_count"].squeeze(-1) == 0] > 0).all()  # memory emptied at reset


def test_pointer_filter_state_rides_in_the_env_through_a_collector():
    """``policy.pointer_filter``: the primer carries the pointers' belief, none (-1) at reset; each
    step reads the tokens and log-probabilities of the step before, in the tau it was taken in (the
    real simulator, a tiny untrained policy). ``policy.completion_confirm`` threads the completion
    streak the same way."""
    from gm_rl.evaluation import eval_env_factory
    from gm_rl.policy import make_policy

    cfg = get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128, "policy.pointer_hard": True,
                                        "policy.pointer_filter": 0.8, "policy.completion_confirm": 2})
    torch.manual_seed(0)
    policy = make_policy(cfg).eval()
    factory = eval_env_factory("GM-HiddenBin-v1", cfg, num_subtasks=2, cameras="two_view", image_size=32, seed=7,
                               steps_per_subtask=3)
    collector = Collector(factory, policy, frames_per_batch=8, total_frames=8)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    tau = batch["policy", "pointer_belief_subtask"].squeeze(-1)
    first = batch["step_count"].squeeze(-1) == 0
    assert first[0] and first.sum() == 2  # two 6-step episodes began in the 8 frames
    assert (tau[first] == -1).all() and (tau[~first] >= 0).all()
    same = ~first[1:]  # consecutive frames of one episode
    for key in ("pointer_belief", "pointer_belief_centroid"):
        torch.testing.assert_close(batch["policy", key][1:][same], batch["next", "policy", key][:-1][same])
    assert torch.equal(batch["next", "policy", "pointer_belief_subtask"].squeeze(-1), batch["policy", "subtask"].squeeze(-1))
    torch.testing.assert_close(batch["next", "policy", "pointer_belief_centroid"], batch["objects", "centroid"])
    chosen = batch["next", "policy", "pointer_belief"].argmax(-1)
    assert torch.equal(chosen, batch["policy", "target_attention"].argmax(-1))  # the hard choice is the belief's best
    streak, fired = batch["policy", "completion_streak"].squeeze(-1), batch["policy", "completion_logit"].squeeze(-1) > 0
    assert (streak[first] == 0).all()
    torch.testing.assert_close(streak[1:][same], batch["next", "policy", "completion_streak"][:-1].squeeze(-1)[same])
    torch.testing.assert_close(batch["next", "policy", "completion_streak"].squeeze(-1), torch.where(fired, streak + 1, 0).clamp(max=3))

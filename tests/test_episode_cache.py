"""The disk cache of cached episodes (gm_rl.data.episode_cache): a hit is the miss's bytes and leaves
the encoder's random state where the miss did; what the output depends on changes the key; an
unreadable entry is recomputed. On real GM-PutBack-v1 expert demonstrations with the putback profile
(encoder outputs and replayed ghost banks)."""
import sys
from pathlib import Path

import pytest
import torch

from gm_rl.data import episode_cache

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))  # bc_curriculum builds the policy


@pytest.fixture(scope="module")
def putback_demos(tmp_path_factory):
    from gm_rl.data import DemoDataset, collect_demos

    root = tmp_path_factory.mktemp("pb") / "demos"
    collect_demos(root, "GM-PutBack-v1", 2, num_subtasks=2, image_size=64, workers=0, progress=False)
    return DemoDataset(root)


def _policy(*overrides, seed=0):
    """The training recipe's policy and seeded encoder (as recipes/bc_curriculum.py builds them)."""
    from bc_curriculum import parse_args, recipe_config

    from gm_rl.modules.gaussian_encoder import GaussianEncoder
    from gm_rl.policy import find_module, make_policy

    cfg = recipe_config(parse_args(["--profile", "putback", *[x for o in overrides for x in ("--set", o)]]))
    torch.manual_seed(seed)
    policy = make_policy(cfg)
    encoder = find_module(policy, GaussianEncoder)
    encoder.generator = torch.Generator().manual_seed(seed)
    return policy, encoder


def _assert_same(a: list, b: list):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert set(x.keys(True, True)) == set(y.keys(True, True))
        for key in x.keys(True, True):
            u, v = x.get(key), y.get(key)
            assert torch.equal(u, v) if isinstance(u, torch.Tensor) else u == v, key


@pytest.mark.sim
def test_a_hit_is_the_miss_and_leaves_the_random_state_where_the_miss_did(putback_demos, tmp_path, capsys):
    from gm_rl.bc import cache_dataset

    policy, encoder = _policy()
    plain = cache_dataset(putback_demos, policy, progress=False)
    after_plain = encoder.generator.get_state()

    policy, encoder = _policy()
    missed = cache_dataset(putback_demos, policy, progress=True, cache_dir=tmp_path)
    assert "wrote" in capsys.readouterr().out and len(list(tmp_path.glob("*.pt"))) == 1
    assert torch.equal(encoder.generator.get_state(), after_plain)
    _assert_same(missed, plain)
    assert "ghost" in missed[0].keys()  # the putback profile's replayed ghost banks are in the entry

    policy, encoder = _policy()
    hit = cache_dataset(putback_demos, policy, progress=True, cache_dir=tmp_path)
    assert "episodes from" in capsys.readouterr().out
    _assert_same(hit, plain)
    assert torch.equal(encoder.generator.get_state(), after_plain)
    # a second call in the same run starts from the advanced state: another entry, not this one
    cache_dataset(putback_demos, policy, [0], progress=False, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.pt"))) == 2


@pytest.mark.sim
def test_the_key_follows_what_the_output_depends_on(putback_demos):
    from gm_rl.config import as_dict
    from gm_rl.modules.text_encoder import TextEncoder
    from gm_rl.policy import find_module

    policy, encoder = _policy()
    text = find_module(policy, TextEncoder)
    cfg = as_dict(policy.config)

    def key(indices=(0, 1), config=cfg, flags=dict(relabel=True, expert_inputs=False), radius=0.03, enc=encoder):
        return episode_cache.cache_key(putback_demos, list(indices), encoder=enc, text=text, ghost_radius=radius,
                                       config=config, flags=flags)

    base = key()
    assert key() == base  # deterministic
    other_head = {**cfg, "policy": {**cfg["policy"], "lambda_target": 123.0}}
    assert key(config=other_head) == base  # a loss weight leaves the cached data as it is
    changed = [key(indices=(0,)), key(flags=dict(relabel=False, expert_inputs=False)), key(radius=0.05),
               key(config={**cfg, "memory": {**cfg["memory"], "ghost_capacity": 1}}),
               key(config={**cfg, "policy": {**cfg["policy"], "write_every": 99}})]
    assert base not in changed and len(set(changed)) == len(changed)
    encoder.generator.manual_seed(1)  # another random state before the pass
    assert key() != base
    encoder.generator.manual_seed(0)
    assert key() == base
    with torch.no_grad():
        next(iter(encoder.parameters())).add_(1.0)
    assert key() != base  # the frozen encoder's weights


def test_an_unreadable_entry_is_recomputed(tmp_path, capsys):
    (tmp_path / "k.pt").write_bytes(b"not a torch file")
    calls = []

    def compute():
        calls.append(1)
        return [torch.ones(2)]

    out = episode_cache.cached(tmp_path, "k", None, compute)
    assert calls == [1] and torch.equal(out[0], torch.ones(2)) and "unreadable" in capsys.readouterr().out
    assert torch.equal(episode_cache.cached(tmp_path, "k", None, compute)[0], torch.ones(2)) and calls == [1]
    assert not list(tmp_path.glob(".*tmp*"))  # the write went through a temporary file, renamed


def test_source_digest_covers_the_packages():
    assert len(episode_cache.source_digest()) == 64
    assert episode_cache.source_digest(("gm_rl.envs",)) != episode_cache.source_digest(("gm_rl.modules",))

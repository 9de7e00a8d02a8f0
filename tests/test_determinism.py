"""Determinism on the real simulator (issue 7, item 4): the same seed gives the same demonstrations
(byte for byte: the sha256 of every data file matches) and the same evaluation (success, lengths
and the memory trace of every step)."""
import json

import pytest
import torch

from gm_rl.config import get_config
from gm_rl.data import collect_demos
from gm_rl.evaluation import eval_env_factory, evaluate
from gm_rl.policy import make_policy

pytestmark = pytest.mark.sim

ENV_ID = "GM-HiddenBin-v1"


def file_digests(root):
    return {p.parent.name: json.loads(p.read_text())["checksums"]["files"]
            for p in sorted((root / "episodes").glob("*/meta.json"))}


def test_same_seed_same_demonstrations(tmp_path, cached_env):
    cached_env(ENV_ID, "two_view", 32, num_subtasks=2)  # keeps the renderer up: the collections start fast
    kw = dict(num_subtasks=[2], cameras="two_view", image_size=32, workers=0, progress=False, seed=3)
    collect_demos(tmp_path / "a", ENV_ID, 1, **kw)
    collect_demos(tmp_path / "b", ENV_ID, 1, **kw)
    collect_demos(tmp_path / "c", ENV_ID, 1, **{**kw, "seed": 4})
    a, b, c = (file_digests(tmp_path / n) for n in "abc")
    assert a.keys() == {"000000"} and a == b
    assert a != c  # the hash does see the seed


def test_same_seed_same_evaluation():
    cfg = get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128})
    torch.manual_seed(0)
    policy = make_policy(cfg).eval()
    factory = eval_env_factory(ENV_ID, cfg, num_subtasks=2, cameras="two_view", image_size=32, seed=10_000,
                               steps_per_subtask=4)
    runs = []
    for _ in range(2):
        torch.manual_seed(1)  # the policy's sampling (encoder pixels, DDIM noise) draws from torch's generator
        runs.append(evaluate(policy, factory, 2, frames_per_batch=8, progress=False))
    assert runs[0]["episodes"] == runs[1]["episodes"] and len(runs[0]["episodes"]) == 2
    assert runs[0]["trace"] == runs[1]["trace"] and len(runs[0]["trace"]["eta"]) == 16

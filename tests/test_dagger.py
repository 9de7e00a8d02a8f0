"""DAgger's mixture policy (unit) and a relabelled rollout on the real simulator."""
import pytest
import torch
from tensordict import TensorDict

from gm_rl.data.dagger import MixturePolicy
from gm_rl.data.demos import EXECUTED


class Constant:
    """A policy writing a constant action (stands in for the learner/expert in the mixing logic)."""

    in_keys = ["obs"]

    def __init__(self, value):
        self.value = value

    def __call__(self, td):
        return td.set("action", torch.full((7,), self.value))


def _td():
    return TensorDict({"obs": torch.zeros(3)}, [])


@pytest.mark.parametrize("beta, executed", [(0.0, -0.5), (1.0, 0.25)])
def test_mixture_executes_by_beta_and_always_labels_with_the_expert(beta, executed):
    policy = MixturePolicy(Constant(0.25), Constant(-0.5), beta, seed=0)
    td = policy(_td())
    assert torch.all(td.get("action") == executed)
    assert torch.all(td.get(MixturePolicy.label_key) == 0.25)


def test_mixture_rate_matches_beta():
    policy = MixturePolicy(Constant(1.0), Constant(-1.0), 0.3, seed=1)
    expert_steps = sum(float(policy(_td()).get("action")[0]) > 0 for _ in range(2000))
    assert abs(expert_steps / 2000 - 0.3) < 0.04


def test_mixture_rejects_a_beta_outside_0_1():
    with pytest.raises(ValueError, match="beta"):
        MixturePolicy(Constant(0.0), Constant(0.0), 1.5, seed=0)


@pytest.mark.sim
def test_relabelled_rollout_on_the_real_simulator(tmp_path, capsys):
    from gm_rl.bc import cache_dataset
    from gm_rl.checkpoint import save_checkpoint
    from gm_rl.config import as_dict, get_config
    from gm_rl.data import DemoDataset
    from gm_rl.data.dagger import collect_dagger
    from gm_rl.policy import make_policy

    cfg = get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128})
    policy = make_policy(cfg)
    ckpt = tmp_path / "policy.pt"
    save_checkpoint(dict(policy=policy.state_dict(), config=as_dict(cfg), args=dict(cameras="two_view", image_size=32)),
                    str(ckpt))
    out = tmp_path / "dagger"
    summary = collect_dagger(out, "GM-HiddenBin-v1", str(ckpt), 1, beta=0.0, num_subtasks=[2], seed=20_000,
                             max_episode_steps=4, workers=0, progress=False)
    assert summary["written"] == 1  # failures are kept: they hold the states DAgger is for
    ds = DemoDataset(out)
    episode = ds.episode(0)
    assert episode.shape[0] == 4
    # beta 0: the untrained learner acted, the expert labelled; the two differ
    assert not torch.allclose(episode.get("action"), episode.get(EXECUTED))
    # each label is the expert's action on the state recorded at that step
    from gm_rl.envs.experts.hidden_bin import HiddenBinExpert
    expert = HiddenBinExpert()
    relabel = expert(episode.select(*expert.in_keys).clone()).get("action")
    torch.testing.assert_close(relabel, episode.get("action").float())
    cached = cache_dataset(ds, make_policy(cfg), progress=False)[0]
    assert cached.get("target_offset").shape == (4, 6)
    # --relabel on data the current expert labelled changes nothing (the labels are its own)
    relabelled = cache_dataset(ds, make_policy(cfg), progress=False, relabel=True)[0]
    torch.testing.assert_close(relabelled.get("action_chunk"), cached.get("action_chunk"))
    # recipes/label_fit.py reads the same round and checkpoint (the fit of the labels per phase)
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("label_fit", Path(__file__).resolve().parents[1] / "recipes" / "label_fit.py")
    label_fit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(label_fit)
    label_fit.main(label_fit.parse_args([str(ckpt), str(out)]))
    printed = capsys.readouterr().out
    assert "all                              steps      4" in printed and "mean |error|" in printed
    assert "the pointers' chosen token is the labelled one" in printed


def test_dagger_recipe_takes_earlier_rounds_before_the_passthrough_only():
    import importlib.util
    import sys
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("dagger_recipe", Path(__file__).resolve().parents[1] / "recipes" / "dagger.py")
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(recipe)
    args, passthrough = recipe.parse_args(["--extra-data", "a,b", "--", "--lr", "3e-4"])
    assert args.extra_data == "a,b" and passthrough == ["--lr", "3e-4"]
    with pytest.raises(ValueError, match="dagger.py's own --extra-data"):
        recipe.main(["--rounds", "1", "--", "--extra-data", "x"])  # would replace this run's rounds

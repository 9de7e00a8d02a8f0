"""Named override sets (gm_rl/profiles.py) and how the recipes take them."""
import sys

import pytest

sys.path.insert(0, "recipes")


def test_every_profile_applies_to_both_presets():
    from gm_rl.config import apply_overrides, get_config
    from gm_rl.profiles import PROFILES, profile_overrides

    for name in PROFILES:
        for preset in ("tiny", "paper"):
            cfg = apply_overrides(get_config(preset), profile_overrides(name))
            assert cfg != get_config(preset)


def test_hiddenbin_profile_is_the_measured_policy():
    from bc_curriculum import parse_args, recipe_config

    cfg = recipe_config(parse_args(["--profile", "hiddenbin"]))
    assert (cfg.policy.prior_form, cfg.policy.prior_teacher_offsets) == ("primitives", True)
    assert (cfg.memory.write_rule, cfg.memory.capacity, cfg.uma.readout) == ("geometric", 4096, "decoupled")
    # the recipe's CPU defaults still apply underneath, and --set wins over the profile
    assert cfg.encoder.max_objects == 16
    cfg = recipe_config(parse_args(["--profile", "hiddenbin", "--set", "policy.prior_form=linear"]))
    assert cfg.policy.prior_form == "linear"
    assert recipe_config(parse_args([])).policy.prior_form == "linear"


def test_unknown_profile_names_the_known_ones():
    from gm_rl.profiles import profile_overrides

    with pytest.raises(KeyError, match="hiddenbin"):
        profile_overrides("hidenbin")
    assert profile_overrides("") == profile_overrides("none") == []


def test_inference_settings_are_apart_from_training():
    from bc_curriculum import parse_args, recipe_config
    from gm_rl.profiles import INFERENCE, PROFILES, profile_inference

    assert set(INFERENCE) <= set(PROFILES)
    assert profile_inference("hiddenbin") == ["policy.pointer_filter=0.8"]
    assert recipe_config(parse_args(["--profile", "hiddenbin"])).policy.pointer_filter == 0.0
    assert profile_inference("") == profile_inference("none") == []
    with pytest.raises(KeyError, match="hiddenbin"):
        profile_inference("hidenbin")


def test_dagger_learner_gets_the_profile_then_the_sets():
    from dagger import learner_overrides
    from gm_rl.profiles import profile_overrides

    got = learner_overrides(["--profile", "hiddenbin", "--no-wandb", "--set", "policy.memory=False"])
    assert got == profile_overrides("hiddenbin") + ["policy.memory=False"]

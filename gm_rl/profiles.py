"""Named sets of config overrides: the configurations ``docs/RESULTS.md`` measured, by name.

A profile is a list of ``section.field=value`` strings. The recipes apply it after the preset and
the recipe's CPU defaults and before their own ``--set`` flags, so a ``--set`` still wins:

    bash scripts/gm python recipes/bc_curriculum.py --profile hiddenbin --set policy.memory=False

Why: by session 18 the best `GM-HiddenBin-v1` policy took 21 overrides collected over seven
sessions, spelled in ``docs/RESULTS.md`` as shell variables defined sections apart. A name keeps
the measured configuration one flag away. Each entry says where it was measured; every switch is
off by default in ``gm_rl.config``, so a profile never changes what the presets mean.

``INFERENCE`` holds a profile's settings for evaluation only (``recipes/chain.py`` applies them to
its evaluations, before ``--eval-set``). They are kept out of training because a setting there also
acts in DAgger's rollouts, and the measured chains collected those without it.
"""
from __future__ import annotations

PROFILES: dict[str, list[str]] = {
    # The `GM-HiddenBin-v1` policy of docs/RESULTS.md, sessions 12-18 ($O $W $P $C there, and the
    # geometric write the 3-sub-task evaluations used).
    "hiddenbin": [
        # session 12: the action is the pointer's prior, no residual diffusion; session 13: a hard pointer, hue keys
        "policy.action_prior=pointer", "policy.residual=False", "policy.pointer_hard=True", "policy.pointer_hue=True",
        # session 13: stale sub-task indices in training; the goal pointer's looks and relation keys
        "policy.stale_subtask_share=0.25", "policy.pointer_goal_looks=True", "policy.pointer_relation=True",
        # session 14: the goal label, the colour match, goal-token dropout, completion cues
        "policy.pointer_goal_label=True", "policy.pointer_goal_colour=True", "policy.pointer_goal_token_dropout=0.5",
        "policy.pointer_goal_dropout_aux=True", "policy.completion_cues=True",
        # session 16: the decoupled readout, 4,096 slots, the robot label on inserts, the goal pointer reads the memory
        "uma.readout=decoupled", "memory.capacity=4096", "policy.insert_robot_label=True",
        "policy.pointer_goal_memory=True",
        # session 16: the geometric write keeps the cube under its lid (the learned write did not)
        "memory.write_rule=geometric",
        # session 17: the memory cue's colour taught from the instruction, a sharp cue
        "policy.pointer_goal_memory_sharpness=20", "policy.lambda_goal_memory_colour=1.0",
        # session 18: the experts' primitives as the prior's position action, trained on the labelled offsets
        "policy.prior_form=primitives", "policy.prior_teacher_offsets=True",
    ],
}
# The `GM-PutBack-v1` policy (docs/RESULTS.md, sessions 24-25): the GM-HiddenBin-v1 policy plus the
# ghost bank as the goal pointer's candidates for "put the <c> cube back where it was", whose goal
# no observation token marks (session 20: the bank's earliest vanished ghost of the named colour lay
# within 2.5 cm of it in 12 of 12 expert put-backs). 32 entries hold every coloured object a
# 3-sub-task scene retires (a cube, its marker's pieces, a distractor and its marker).
PROFILES["putback"] = PROFILES["hiddenbin"] + ["memory.ghost_capacity=32", "policy.pointer_ghosts=True"]

# Evaluation-only settings of each profile (see the module docstring).
INFERENCE: dict[str, list[str]] = {
    # session 22: the pointers carry their previous belief (the object pointer had flickered between
    # the two cubes of the named colour; 83% -> 90% on 100 episodes, 83% -> 85% on 100 fresh). 0.8, the only value tried, was
    # set in session 21 before its validation episodes (seeds 30000+), not on the evaluation seeds.
    "hiddenbin": ["policy.pointer_filter=0.8"],
    # the HiddenBin setting, untried on GM-PutBack-v1 before its evaluation
    "putback": ["policy.pointer_filter=0.8"],
}


def profile_overrides(name: str) -> list[str]:
    """The overrides of profile ``name`` ("" or "none": no overrides)."""
    if name in ("", "none"):
        return []
    if name not in PROFILES:
        raise KeyError(f"unknown --profile {name!r}; expected one of {sorted(PROFILES)} (gm_rl/profiles.py)")
    return list(PROFILES[name])


def profile_inference(name: str) -> list[str]:
    """The evaluation-only overrides of profile ``name`` ("" or "none": none)."""
    profile_overrides(name)  # an unknown name fails as there
    return list(INFERENCE.get(name, []))

"""recipes/evaluate.py's result file names."""
import importlib.util
from pathlib import Path

spec = importlib.util.spec_from_file_location("evaluate_recipe", Path(__file__).resolve().parents[1] / "recipes" / "evaluate.py")
evaluate_recipe = importlib.util.module_from_spec(spec)
spec.loader.exec_module(evaluate_recipe)


def test_an_evaluation_with_overrides_does_not_overwrite_the_plain_one():
    plain = evaluate_recipe.default_out("runs/x/checkpoint.pt", "GM-HiddenBin-v1", 2, [])
    off = evaluate_recipe.default_out("runs/x/checkpoint.pt", "GM-HiddenBin-v1", 2, ["policy.memory=False"])
    assert plain == Path("runs/x/eval_GM-HiddenBin-v1_2.json")
    assert off == Path("runs/x/eval_GM-HiddenBin-v1_2_policy.memory=False.json")
    odd = evaluate_recipe.default_out("c.pt", "E", 3, ["a.b=x/y z"])
    assert "/" not in odd.name and " " not in odd.name
    other = evaluate_recipe.default_out("runs/x/checkpoint.pt", "GM-HiddenBin-v1", 2, ["policy.memory=False"], seed=20000)
    assert other == Path("runs/x/eval_GM-HiddenBin-v1_2_seed20000_policy.memory=False.json")  # other seeds, other files
    assert evaluate_recipe.default_out("runs/x/checkpoint.pt", "GM-HiddenBin-v1", 2, [], seed=10000) == plain


def test_outcome_counts_split_failures_by_how_they_ended():
    episodes = [dict(success=True, length=80, subtasks_done=3), dict(success=False, length=150, subtasks_done=2),
                dict(success=False, length=97, subtasks_done=2), dict(success=False, length=150, subtasks_done=0)]
    assert evaluate_recipe.outcome_counts(episodes, 150) == {
        "succeeded": 1, "failed early": 1, "timed out": 2, "failures by sub-task": {"0": 1, "2": 2}}

"""End to end on the real simulator: collect 2 demonstrations, train a few iterations, evaluate one
episode through a TorchRL Collector, write the report; a second call resumes from the checkpoint."""
import importlib.util
import json
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "bc_curriculum.py"


def load_recipe():
    spec = importlib.util.spec_from_file_location("bc_curriculum", RECIPE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_tiny_end_to_end_run_and_resume(tmp_path):
    recipe = load_recipe()
    common = ["--demos", "2", "--demo-subtasks", "2", "--demo-workers", "0", "--demo-dir", str(tmp_path / "demos"),
              "--out", str(tmp_path / "runs"), "--run-name", "t", "--image-size", "32", "--cameras", "two_view",
              "--batch-episodes", "2", "--tbptt", "8", "--pretrain-iterations", "1", "--pretrain-batch", "4",
              "--ckpt-every", "1", "--eval-episodes", "1",
              "--eval-subtasks", "2", "--steps-per-subtask", "4", "--no-wandb",
              "--set", "memory.capacity=256", "--set", "encoder.live_gaussians=128"]
    results = recipe.main(common + ["--iterations", "1"])
    run = tmp_path / "runs" / "t"
    assert len(results["GM-HiddenBin-v1/2"]["episodes"]) == 1
    record = results["GM-HiddenBin-v1/2"]["episodes"][0]
    assert 0 <= record["subtasks_done"] <= 2 and record["policy_subtask"] >= 0  # the policy's own tau comes back
    for name in ("report.md", "metrics.csv", "checkpoint.pt", "eval.json", "learning_curves.png", "success.png"):
        assert (run / name).exists(), name
    assert "GM-HiddenBin-v1" in (run / "report.md").read_text()
    recipe.main(common + ["--iterations", "2"])  # resumes at iteration 2, trains one more
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    assert json.loads((run / "config.json").read_text())["config"]["memory"]["capacity"] == 256
    with pytest.raises(ValueError, match="policy.target_head"):  # another model config: refused, not half-loaded
        recipe.main(common + ["--iterations", "3", "--set", "policy.target_head=mlp"])


def test_learning_rate_schedules_and_mixed_csv_rows(tmp_path):
    from gm_rl.bc import learning_rate
    from gm_rl.report import write_csv

    assert [learning_rate(1e-3, i, 5) for i in range(5)] == [1e-3] * 5
    cos = [learning_rate(1e-3, i, 5, "cosine") for i in range(5)]
    assert cos[0] == pytest.approx(1e-3) and cos[-1] == pytest.approx(5e-5) and cos[2] == pytest.approx(5.25e-4)
    assert all(a > b for a, b in zip(cos, cos[1:]))
    with pytest.raises(ValueError, match="lr schedule must be one of"):
        learning_rate(1e-3, 0, 5, "linear")
    # a run resumed by a newer recipe logs a column its old rows lack
    write_csv(tmp_path / "m.csv", [dict(iteration=1, loss=0.5), dict(iteration=2, lr=1e-3, loss=0.4)])
    assert (tmp_path / "m.csv").read_text().splitlines() == ["iteration,loss,lr", "1,0.5,", "2,0.4,0.001"]


def test_curriculum_stages():
    recipe = load_recipe()
    stages = [recipe.curriculum_stage("2:0.5,5:0.25,10:0.25", i, 8) for i in range(8)]
    assert stages == [2, 2, 2, 2, 5, 5, 10, 10]


@pytest.mark.slow
def test_dagger_round_on_a_tiny_run(tmp_path):
    """recipes/dagger.py: one round of relabelled rollouts from a tiny checkpoint, then training on
    demonstrations + rollouts; a rerun finds everything done."""
    recipe = load_recipe()
    common = ["--demos", "2", "--demo-subtasks", "2", "--demo-workers", "0", "--demo-dir", str(tmp_path / "demos"),
              "--out", str(tmp_path / "runs"), "--image-size", "32", "--cameras", "two_view",
              "--pretrain-iterations", "1", "--pretrain-batch", "4", "--no-wandb",
              "--set", "memory.capacity=256", "--set", "encoder.live_gaussians=128"]
    recipe.main(common + ["--run-name", "t", "--iterations", "0", "--eval-episodes", "0"])
    spec = importlib.util.spec_from_file_location("dagger", RECIPE.parent / "dagger.py")
    dagger = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = dagger
    spec.loader.exec_module(dagger)
    argv = ["--init", str(tmp_path / "runs" / "t" / "checkpoint.pt"), "--run-name", "d", "--rounds", "1",
            "--episodes-per-round", "1", "--num-subtasks", "2", "--steps-per-subtask", "2", "--demos", "2",
            "--demo-subtasks", "2", "--demo-dir", str(tmp_path / "demos"), "--data-dir", str(tmp_path / "dagger"),
            "--pretrain-iterations", "1", "--eval-episodes", "0", "--out", str(tmp_path / "runs"),
            "--", "--cameras", "two_view", "--image-size", "32", "--pretrain-batch", "4", "--no-wandb",
            "--set", "memory.capacity=256", "--set", "encoder.live_gaussians=128"]
    final = dagger.main(argv)
    assert final.endswith("d_r0/checkpoint.pt") and Path(final).exists()
    meta = json.loads(next((tmp_path / "dagger" / "d" / "round_0" / "episodes").glob("*/meta.json")).read_text())
    assert meta["length"] == 4  # 2 steps per sub-task x 2 sub-tasks: a lost learner is cut off
    rows = (tmp_path / "runs" / "d_r0" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 2  # header + the one iteration


def test_lr_mult_puts_matching_parameters_in_their_own_group():
    from torch import nn

    recipe = load_recipe()
    net = nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 1))
    net[0].bias.requires_grad_(False)
    groups = recipe.param_groups(net, "1.weight=30")
    assert [(g["lr_mult"], len(g["params"])) for g in groups] == [(30.0, 1), (1.0, 2)]
    assert groups[0]["params"][0] is net[1].weight
    assert [len(g["params"]) for g in recipe.param_groups(net, "")] == [3]  # frozen parameters left out
    with pytest.raises(ValueError, match="goal_colour"):
        recipe.param_groups(net, "goal_colour=30")
    with pytest.raises(ValueError, match="NAME=MULT"):
        recipe.param_groups(net, "1.weight")


def test_train_only_freezes_every_other_parameter():
    from torch import nn

    recipe = load_recipe()
    net = nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 1))
    assert recipe.freeze_except(net, "") == 4 and all(p.requires_grad for p in net.parameters())
    assert recipe.freeze_except(net, "1.") == 2
    assert [p.requires_grad for p in net.parameters()] == [False, False, True, True]
    with pytest.raises(ValueError, match="cues"):
        recipe.freeze_except(net, "1.,cues")

"""recipes/memory_fit.py end to end on the real simulator: collect one demonstration, fit the write
stream for two iterations with a held-out L_update, resume for a third, refuse another config; then a
second stage that trains the gate alone from the first's weights."""
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.sim

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "memory_fit.py"


def load_recipe():
    spec = importlib.util.spec_from_file_location("memory_fit", RECIPE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_memory_fit_trains_resumes_and_refuses_another_config(tmp_path):
    recipe = load_recipe()
    demos = str(tmp_path / "demos")
    common = ["--demos", "1", "--demo-subtasks", "2", "--demo-workers", "0", "--demo-dir", demos, "--val-dir", demos,
              "--val-episodes", "1", "--cameras", "two_view", "--image-size", "32", "--batch-episodes", "1",
              "--tbptt", "8", "--ckpt-every", "1", "--out", str(tmp_path / "runs"), "--run-name", "t",
              "--set", "memory.capacity=256", "--set", "encoder.live_gaussians=128", "--set", "memory.displacement=surface"]
    history = recipe.main(common + ["--iterations", "2"])
    run = tmp_path / "runs" / "t"
    assert [r["iteration"] for r in history] == [1, 2]
    assert all(r["val_update_cm"] >= 0 for r in history)  # before training (row 1) and at the checkpoint (row 2)
    assert (run / "losses.png").exists()
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["config"]["memory"]["displacement"] == "surface" and state["config"]["policy"]["lambda_insert"] == 1.0
    assert any(k.startswith("module.") or "writer" in k for k in state["policy"])
    recipe.main(common + ["--iterations", "3"])  # resumes at iteration 2, trains one more
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    with pytest.raises(ValueError, match="another config"):
        recipe.main(common + ["--iterations", "4", "--set", "memory.fixed_eta=0.3"])

    # stage 2: the first fit's weights, the gate re-initialised and trained alone
    stage = [a if a != "t" else "gate" for a in common] + ["--iterations", "1", "--set", "policy.lambda_propose=1.0"]
    with pytest.raises(ValueError, match="matches no write-stream parameter"):
        recipe.main(stage + ["--init-from", str(run / "checkpoint.pt"), "--train-only", "no_such_part"])
    recipe.main(stage + ["--init-from", str(run / "checkpoint.pt"), "--keep-init", "writer.mlp_eta",
                         "--train-only", "writer.mlp_eta"])
    first = torch.load(run / "checkpoint.pt", weights_only=False)["policy"]
    second = torch.load(tmp_path / "runs" / "gate" / "checkpoint.pt", weights_only=False)
    gate = [k for k in first if "writer.mlp_eta" in k]
    assert gate and all(not torch.equal(first[k], second["policy"][k]) for k in gate)
    assert all(torch.equal(first[k], v) for k, v in second["policy"].items() if k not in gate)
    assert "propose_cm" in second["history"][0]

"""No work lost, and scale-out, for the BC recipe on the real simulator (issue 7, items 3 and 6):

- a run SIGKILLed at a random point resumes from its last checkpoint and ends with bitwise the same
  weights and optimiser state as an uninterrupted run of the same seed;
- a checkpoint killed between its two renames rolls forward; a corrupted one is refused;
- ``torchrun --nproc_per_node=2`` (gloo) trains like one process on the same global batch.

Every run is a subprocess with one thread, so float results do not depend on the thread count.
"""
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from gm_rl.checkpoint import CorruptCheckpointError, load_checkpoint, save_checkpoint

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[1]
RECIPE = str(ROOT / "recipes" / "bc_curriculum.py")
PRETRAIN, ITERATIONS = 2, 6  # phase 1 (single steps) then phase 2 (sequences): both are resumed through
TOTAL = PRETRAIN + ITERATIONS


def recipe_args(tmp, run_name):
    return ["--demos", "2", "--demo-subtasks", "2", "--demo-workers", "0", "--demo-dir", str(tmp / "demos"),
            "--out", str(tmp / "runs"), "--run-name", run_name, "--image-size", "32", "--cameras", "two_view",
            "--batch-episodes", "2", "--tbptt", "8", "--ckpt-every", "1", "--eval-episodes", "0", "--no-wandb",
            "--pretrain-iterations", str(PRETRAIN), "--pretrain-batch", "4",
            "--iterations", str(ITERATIONS), "--set", "memory.capacity=256", "--set", "encoder.live_gaussians=128"]


def single_thread_env():
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    return env


def run_recipe(tmp, run_name, *extra):
    return subprocess.run([sys.executable, RECIPE, *recipe_args(tmp, run_name), *extra], env=single_thread_env(),
                          cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """Collects the 2 demonstrations (first run) and trains the uninterrupted reference run."""
    tmp = tmp_path_factory.mktemp("reliability")
    out = run_recipe(tmp, "base")
    assert out.returncode == 0, out.stderr[-3000:]
    return tmp, load_checkpoint(str(tmp / "runs" / "base" / "checkpoint.pt"))


def assert_same_tensors(a: dict, b: dict, atol: float = 0.0):
    assert a.keys() == b.keys()
    for k in a:
        if atol == 0.0:
            assert torch.equal(a[k], b[k]), f"{k} differs"
        else:
            diff = (a[k].double() - b[k].double()).abs().max().item() if a[k].numel() else 0.0
            assert diff <= atol, f"{k} differs by {diff:.2e} > {atol:.0e}"


def test_sigkill_at_a_random_point_resumes_to_bitwise_the_same_weights(baseline):
    tmp, reference = baseline
    ckpt = tmp / "runs" / "killed" / "checkpoint.pt"
    proc = subprocess.Popen([sys.executable, RECIPE, *recipe_args(tmp, "killed"), "--no-collect"],
                            env=single_thread_env(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    delay = random.uniform(0.0, 1.5)  # anywhere in the next iterations, possibly mid-checkpoint
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(str(ckpt))["iteration"]
    assert killed_at < TOTAL, f"the kill ({delay:.2f} s after the first checkpoint) came after the run ended"
    out = run_recipe(tmp, "killed", "--no-collect")
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"resumed from {ckpt} at iteration {killed_at}" in out.stdout
    resumed = load_checkpoint(str(ckpt))
    assert resumed["iteration"] == reference["iteration"] == TOTAL
    assert_same_tensors(resumed["policy"], reference["policy"])
    assert [r["loss"] for r in resumed["history"]] == [r["loss"] for r in reference["history"]]
    ref_opt, res_opt = reference["optimizer"]["state"], resumed["optimizer"]["state"]
    assert ref_opt.keys() == res_opt.keys()
    for i in ref_opt:
        assert_same_tensors(res_opt[i], ref_opt[i])


def test_data_parallel_two_processes_match_one(baseline):
    tmp, reference = baseline
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", RECIPE,
           *recipe_args(tmp, "ddp"), "--no-collect"]
    out = subprocess.run(cmd, env=single_thread_env(), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    ddp = load_checkpoint(str(tmp / "runs" / "ddp" / "checkpoint.pt"))
    # same global batch, same noise per sample: equal up to float summation order
    assert len(ddp["history"]) == len(reference["history"]) == TOTAL
    for a, b in zip(ddp["history"], reference["history"]):
        for term in ("action", "complete", "update", "temporal"):
            assert a[term] == pytest.approx(b[term], rel=1e-4, abs=1e-6), term
    # Adam turns rounding noise into lr-sized steps where a gradient is ~0 in exact arithmetic (the
    # key part of attention's in_proj_bias, a saturated eta MLP): a few elements may differ by a
    # few lr; the rest agree to 1e-5.
    assert_same_tensors(ddp["policy"], reference["policy"], atol=5e-3)
    close = sum(int(((a - reference["policy"][k]).abs() <= 1e-5).sum()) for k, a in ddp["policy"].items())
    total = sum(a.numel() for a in ddp["policy"].values())
    assert close / total > 0.99, f"only {close / total:.2%} of the weights agree to 1e-5"


def test_checkpoint_killed_between_renames_rolls_forward(tmp_path):
    path = str(tmp_path / "c.pt")
    save_checkpoint({"iteration": 1}, path)
    save_checkpoint({"iteration": 2}, path + ".next")
    # the state save_checkpoint leaves when killed after publishing the new digest, before the rename
    os.replace(path + ".next", path + ".tmp")
    os.replace(path + ".next.sha256", path + ".sha256")
    assert load_checkpoint(path)["iteration"] == 2
    assert not os.path.exists(path + ".tmp")


def test_corrupted_checkpoint_is_refused(tmp_path):
    path = str(tmp_path / "c.pt")
    save_checkpoint({"w": torch.arange(1000.0)}, path)
    data = bytearray(open(path, "rb").read())
    data[len(data) // 2] ^= 0xFF
    open(path, "wb").write(bytes(data))
    with pytest.raises(CorruptCheckpointError, match="sha256"):
        load_checkpoint(path)


@pytest.mark.gpu
def test_cuda_training_matches_the_cpu_run_closely(baseline):
    """On a GPU machine (``-m gpu``): the same run trained on CUDA; kernels differ, so only the
    losses are compared, loosely."""
    tmp, reference = baseline
    out = run_recipe(tmp, "cuda", "--no-collect", "--device", "cuda")
    assert out.returncode == 0, out.stderr[-3000:]
    cuda = load_checkpoint(str(tmp / "runs" / "cuda" / "checkpoint.pt"))
    assert cuda["history"][0]["action"] == pytest.approx(reference["history"][0]["action"], rel=1e-2)

"""recipes/chain.py end to end on the real simulator, at smoke size (slow: about 3 minutes)."""
import json
import sys

import pytest

sys.path.insert(0, "recipes")


@pytest.mark.slow
def test_chain_runs_every_stage_then_a_rerun_skips_them(tmp_path):
    import chain

    argv = ["--run-name", "smoke", "--demos", "2", "--demo-subtasks", "2", "--demo-workers", "0",
            "--bc-iterations", "2", "--dagger-rounds", "1", "--dagger-episodes", "1", "--dagger-subtasks", "2",
            "--dagger-iterations", "2", "--dagger-workers", "1", "--cue-iterations", "1", "--colour-iterations", "1",
            "--eval-episodes", "1",
            "--eval-subtasks", "2", "--eval-workers", "0", "--steps-per-subtask", "15",
            "--demo-dir", str(tmp_path / "demos"), "--dagger-dir", str(tmp_path / "dagger"),
            "--out", str(tmp_path / "runs"), "--chain-dir", str(tmp_path / "chain"), "--cache-dir", str(tmp_path / "cache")]
    record = chain.main(argv)
    # the stages after behaviour cloning read its demonstrations back (one entry), and the round once (another)
    assert len(list((tmp_path / "cache").glob("*.pt"))) == 2
    f = "policy.pointer_filter=0.8"  # the hiddenbin profile's inference setting: evaluations only
    stages = ["1 demonstrations", "2 behaviour cloning", "3 dagger", "4 memory cue", "5 object colour", f"eval 2 {f} x1",
              f"eval 2 memory off {f} x1"]
    assert list(record["seconds"]) == stages
    assert [(e["num_subtasks"], e["memory"], e["episodes"]) for e in record["evals"]] == [(2, True, 1), (2, False, 1)]
    assert [e["overrides"] for e in record["evals"]] == [[f], [f, "policy.memory=False"]]
    assert all(e["checkpoint"].endswith("smoke_colour/checkpoint.pt") for e in record["evals"])
    colour = json.loads((tmp_path / "runs" / "smoke_colour" / "config.json").read_text())
    assert colour["config"]["policy"]["pointer_object_colour"] and colour["args"]["train_only"] == "object_colour"
    config = json.loads((tmp_path / "runs" / "smoke_bc" / "config.json").read_text())["config"]
    assert config["policy"]["prior_form"] == "primitives"  # the profile reached the training recipe
    assert config["policy"]["pointer_filter"] == 0.0  # and its inference setting did not
    assert (tmp_path / "dagger" / "smoke_dag" / "round_0").is_dir()
    assert "| 2 | off |" in (tmp_path / "chain" / "smoke" / "chain.md").read_text()
    assert "Command: `bash scripts/gm python recipes/chain.py --run-name smoke --demos 2" in \
        (tmp_path / "chain" / "smoke" / "chain.md").read_text()  # its own arguments, not pytest's
    summary = json.loads((tmp_path / "chain" / "smoke" / "eval.json").read_text())  # what recipes/ablation.py reads
    assert list(summary) == ["GM-HiddenBin-v1/2"] and summary["GM-HiddenBin-v1/2"]["episodes"] == 1
    assert summary["GM-HiddenBin-v1/2"]["success_rate"] == record["evals"][0]["success_rate"]  # memory on
    assert json.loads((tmp_path / "runs" / "smoke_dag_r0" / "config.json").read_text())["args"]["seed"] == 0

    before = dict(record["seconds"])
    again = chain.main(argv)  # everything finished: only the (instant) demonstration check runs again
    assert again["evals"] == record["evals"]
    assert {k: v for k, v in again["seconds"].items() if k != "1 demonstrations"} == \
        {k: v for k, v in before.items() if k != "1 demonstrations"}

    more = chain.main([*argv, "--dagger-rounds", "2"])  # a larger budget continues the chain
    assert (tmp_path / "runs" / "smoke_dag_r1" / "metrics.csv").exists()
    assert (tmp_path / "runs" / "smoke_cue.superseded-0").is_dir()  # the cue of round 0, kept aside
    assert (tmp_path / "runs" / "smoke_colour.superseded-0").is_dir()  # and the colour fit on it
    cue = json.loads((tmp_path / "runs" / "smoke_cue" / "config.json").read_text())["args"]
    assert cue["init_from"].endswith("smoke_dag_r1/checkpoint.pt") and cue["extra_data"].endswith("round_1")
    assert len(more["evals"]) == 4 and more["evals"][2]["sha256"] != more["evals"][0]["sha256"]
    assert "(2 evaluations of superseded checkpoints" in (tmp_path / "chain" / "smoke" / "chain.md").read_text()

    tuned = chain.main([*argv, "--dagger-rounds", "2", "--eval-set", "policy.completion_threshold=0.9"])  # evaluations only
    t = "policy.completion_threshold=0.9"
    assert [e["overrides"] for e in tuned["evals"][4:]] == [[f, t], [f, t, "policy.memory=False"]]
    assert f"eval 2 memory off {f} {t} x1" in tuned["seconds"]
    assert f"| 2 | off | `{f}` `{t}` |" in (tmp_path / "chain" / "smoke" / "chain.md").read_text()


@pytest.mark.slow
def test_a_learned_write_gets_its_writer_fitted_alone_before_the_cue(tmp_path):
    """Stage 3b runs only for a learned write (the profile's geometric write has none: the test above)."""
    import chain
    import torch

    argv = ["--run-name", "lw", "--demos", "2", "--demo-subtasks", "2", "--demo-workers", "0", "--bc-iterations", "2",
            "--dagger-rounds", "0", "--write-iterations", "2", "--write-demos", "1", "--cue-iterations", "1",
            "--colour-iterations", "0", "--eval-episodes", "0", "--set", "memory.write_rule=learned",
            "--demo-dir", str(tmp_path / "demos"), "--out", str(tmp_path / "runs"), "--chain-dir", str(tmp_path / "chain"),
            "--cache-dir", str(tmp_path / "cache")]
    record = chain.main(argv)
    assert list(record["seconds"]) == ["1 demonstrations", "2 behaviour cloning", "3b write stream", "4 memory cue"]
    write = json.loads((tmp_path / "runs" / "lw_write" / "config.json").read_text())
    assert write["args"]["train_only"] == "writer." and write["args"]["init_from"].endswith("lw_bc/checkpoint.pt")
    assert write["config"]["memory"]["write_rule"] == "learned" and write["config"]["policy"]["lambda_exist"] == 1.0
    assert write["config"]["policy"]["prior_form"] == "primitives"  # the profile reached it as --set overrides
    cue = json.loads((tmp_path / "runs" / "lw_cue" / "config.json").read_text())["args"]
    assert cue["init_from"].endswith("lw_write/checkpoint.pt")
    fitted = torch.load(tmp_path / "runs" / "lw_write" / "checkpoint.pt", weights_only=False)["policy"]
    bc = torch.load(tmp_path / "runs" / "lw_bc" / "checkpoint.pt", weights_only=False)["policy"]
    moved = {k.split(".")[2] for k in bc if not torch.equal(bc[k], fitted[k])}
    assert moved == {"writer"}  # the read stream (tokenizer, UMA) is the behaviour-cloned one

    again = chain.main(argv)  # finished: nothing is fitted again
    assert again["seconds"]["3b write stream"] == record["seconds"]["3b write stream"]
    assert not (tmp_path / "runs" / "lw_cue.superseded-0").exists()

    chain.main([*argv, "--write-iterations", "3"])  # the fit continues at its path: the cue on it is refitted
    assert len((tmp_path / "runs" / "lw_write" / "metrics.csv").read_text().strip().splitlines()) == 4
    assert (tmp_path / "runs" / "lw_cue.superseded-0").is_dir() and (tmp_path / "runs" / "lw_cue" / "checkpoint.pt").exists()


@pytest.mark.slow
def test_a_2d_token_memory_gets_its_read_fitted_in_the_sequence_stage_and_every_stage_uses_the_chains_rig(tmp_path):
    import chain
    import torch

    from gm_rl.ablation import TOKEN2D
    from gm_rl.modules.token_memory import TokenMemory
    from gm_rl.policy import load_policy

    argv = ["--run-name", "t2", "--demos", "2", "--demo-subtasks", "2", "--demo-workers", "0", "--bc-iterations", "2",
            "--dagger-rounds", "1", "--dagger-episodes", "1", "--dagger-subtasks", "2", "--dagger-iterations", "2",
            "--dagger-workers", "1", "--cue-iterations", "1", "--colour-iterations", "0", "--eval-episodes", "1",
            "--eval-subtasks", "2", "--eval-workers", "1", "--steps-per-subtask", "10", "--no-eval-memory-off",
            "--cameras", "two_view", *TOKEN2D,
            "--dagger-dir", str(tmp_path / "dagger"),
            "--demo-dir", str(tmp_path / "demos"), "--out", str(tmp_path / "runs"), "--chain-dir", str(tmp_path / "chain"),
            "--cache-dir", str(tmp_path / "cache")]
    record = chain.main(argv)
    assert list(record["seconds"]) == ["1 demonstrations", "2 behaviour cloning", "3 dagger", "4 memory read",
                                       "eval 2 policy.pointer_filter=0.8 x1"]
    policy, cfg, _ = load_policy(str(tmp_path / "runs" / "t2_cue" / "checkpoint.pt"))
    index = next(i for i, m in enumerate(policy.module) if isinstance(m, TokenMemory))
    assert cfg.policy.memory_type == "token2d" and index > 0  # the frozen encoder perceives the frame first
    fitted = torch.load(tmp_path / "runs" / "t2_cue" / "checkpoint.pt", weights_only=False)["policy"]
    bc = torch.load(tmp_path / "runs" / "t2_dag_r0" / "checkpoint.pt", weights_only=False)["policy"]  # (its rollouts: workers)
    moved = {int(k.split(".")[1]) for k in bc if bc[k].is_floating_point() and not torch.equal(bc[k], fitted[k])}
    assert moved == {index}  # only the bank's read was fitted
    assert record["evals"][0]["episodes"] == 1
    # the rig (ablation's two_view) reached the demonstrations, every training stage and DAgger's rollouts
    assert [p.name for p in (tmp_path / "demos").iterdir()] == ["GM-HiddenBin-v1_two_view_64_k2"]
    for run in ("t2_bc", "t2_dag_r0", "t2_cue"):
        assert json.loads((tmp_path / "runs" / run / "config.json").read_text())["args"]["cameras"] == "two_view"
    rollouts = json.loads((tmp_path / "dagger" / "t2_dag" / "round_0" / "dataset.json").read_text())
    assert rollouts["config"]["cameras"] == "two_view"


def test_chain_table_names_the_chains_own_arguments():
    """A chain run in-process (recipes/ablation.py's cells) records its arguments, not the caller's."""
    import chain

    argv = ["--run-name", "x y", "--env-id", "GM-PutBack-v1"]
    record = {"seconds": {"2 behaviour cloning": 60.0}, "training_minutes": 1.0, "evals": []}
    table = chain.chain_table(chain.parse_args(argv), record, argv=argv)
    assert table.endswith("Command: `bash scripts/gm python recipes/chain.py --run-name 'x y' --env-id GM-PutBack-v1`\n")
    assert "| 2 behaviour cloning | 1.0 |" in table


def test_a_run_from_other_inputs_is_moved_aside_and_one_from_the_same_is_kept(tmp_path):
    import chain

    run = tmp_path / "hb_cue"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"args": {"init_from": "a/checkpoint.pt", "extra_data": "r0"}}))
    assert not chain.superseded(run, dict(init_from="a/checkpoint.pt", extra_data="r0"))
    assert run.is_dir()
    assert chain.superseded(run, dict(init_from="b/checkpoint.pt", extra_data="r0"))
    assert not run.exists() and (tmp_path / "hb_cue.superseded-0" / "config.json").exists()
    assert not chain.superseded(run, dict(init_from="b/checkpoint.pt"))  # nothing there: nothing to move


def test_unknown_profile_fails_before_any_work(tmp_path):
    import chain

    with pytest.raises(KeyError, match="hiddenbin"):
        chain.main(["--profile", "nope", "--chain-dir", str(tmp_path)])
    assert not (tmp_path / "hb_chain").exists()

"""gm_rl.memory_analysis: eta by body group, per-object eta, body categories, position errors (synthetic
tensors), the replay stream on a synthetic scene, the evaluation recorder, and real episodes."""
import math
import os

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from gm_rl import memory_analysis as ma
from gm_rl.config import get_config
from gm_rl.memory.state import empty_memory
from scenes import scene



# ---------------------------------------------------------------------------- eta groups
def test_eta_by_group_splits_live_slots_by_body():
    eta = torch.tensor([[0.9, 0.8, 0.1, 0.05, 0.5, 0.7]])
    labels = torch.tensor([[2, 2, 0, 0, -1, 1]])
    valid = torch.tensor([[True, True, True, True, True, False]])
    groups = ma.eta_by_group(eta, labels, [2], valid)
    assert groups["manipulated"].tolist() == pytest.approx([0.9, 0.8])
    assert groups["background"].tolist() == pytest.approx([0.1, 0.05])
    assert groups["robot"].tolist() == pytest.approx([0.5])
    assert groups["static_objects"].numel() == 0  # body 1 is in a free slot
    assert ma.eta_ratio(groups) == pytest.approx(0.85 / 0.075)
    # a boolean mask per body gives the same split; the evidence filter keeps matched slots only
    same = ma.eta_by_group(eta, labels, torch.tensor([False, True]), valid)
    assert same["manipulated"].tolist() == groups["manipulated"].tolist()
    evidence = torch.tensor([[1.0, 0.0, 0.5, 0.0, 0.0, 0.0]])
    matched = ma.eta_by_group(eta, labels, [2], valid, evidence, min_evidence=1e-3)
    assert matched["manipulated"].tolist() == pytest.approx([0.9]) and matched["background"].tolist() == pytest.approx([0.1])


def test_slot_groups_with_a_mask_per_batch_element():
    labels = torch.tensor([[1, 2, 0, -1], [1, 2, 0, -1]])
    manip = torch.tensor([[True, False], [False, True]])  # [B, K]
    groups = ma.slot_groups(labels, manip)
    assert groups.tolist() == [[0, 2, 1, 3], [2, 0, 1, 3]]
    with pytest.raises(ValueError):
        ma.slot_groups(labels, [0])


def test_summarize_and_ratio_of_empty_groups():
    s = ma.summarize(torch.zeros(0))
    assert s["n"] == 0 and math.isnan(s["mean"])
    s = ma.summarize(torch.tensor([0.0, 1.0, 2.0, 3.0]))
    assert s["mean"] == pytest.approx(1.5) and s["median"] == pytest.approx(1.5) and s["n"] == 4
    assert math.isnan(ma.eta_ratio({"manipulated": torch.zeros(0), "background": torch.tensor([0.1])}))


def test_per_object_eta_means_counts_and_gaps():
    eta = torch.tensor([[0.2, 0.4, 0.6, 0.0], [0.1, 0.1, 0.9, 0.3]])
    labels = torch.tensor([[0, 0, 2, -1], [0, 1, 2, 2]])
    valid = torch.tensor([[True, True, True, False], [True, True, True, True]])
    mean, count = ma.per_object_eta(eta, labels, valid, num_bodies=2)
    assert mean.shape == (2, 4) and count.shape == (2, 4)  # robot, background, body 1, body 2
    assert count.tolist() == [[0, 2, 0, 1], [0, 1, 1, 2]]
    assert mean[0, 1] == pytest.approx(0.3) and mean[0, 3] == pytest.approx(0.6)
    assert math.isnan(mean[0, 0]) and math.isnan(mean[0, 2])
    assert mean[1, 3] == pytest.approx(0.6)
    assert ma.per_object_columns(["a", "b"]) == ["robot", "background", "a", "b"]


# ---------------------------------------------------------------------------- bodies
def _poses(steps=4, k=3):
    pose = torch.zeros(steps, k, 7)
    pose[..., 3] = 1.0
    pose[:, :, 1] = torch.arange(k) * 0.2  # apart
    pose[:, 1, 0] = torch.linspace(0, 0.3, steps)  # body 2 is carried 30 cm
    pose[:, 2, 2] = 0.005  # body 3 jitters 5 mm: not moved
    return pose


def test_moved_targets_and_manipulated_bodies():
    pose = _poses()
    moved = ma.moved_so_far(pose)
    assert moved[:, 1].tolist() == [False, True, True, True] and not moved[:, [0, 2]].any()
    target = pose[:, 0].clone()  # the task targets body 1 (never moved)
    assert ma.target_bodies(pose, target).tolist() == [True, False, False]
    assert ma.manipulated_bodies(pose).tolist() == [False, True, False]
    assert ma.manipulated_bodies(pose, target).tolist() == [True, True, False]
    back = pose.clone()
    back[2:, 1, 0] = 0.0  # carried away at step 1, put back at step 2: still moved
    assert ma.moved_so_far(back)[:, 1].tolist() == [False, True, True, True]


def test_pixel_counts_and_categories():
    seg = torch.zeros(2, 3, 4, 4, dtype=torch.long)  # [T, V, H, W]
    seg[0, 0, 0, :2] = 1
    seg[0, 2, 1, :3] = 2
    seg[1, 1, 0, 0] = -1  # robot pixels count for no body
    seg[1, 1, 1, 1] = 1
    pixels = ma.body_pixel_counts(seg, 3)
    assert pixels.tolist() == [[2, 3, 0], [1, 0, 0]]
    moved = torch.tensor([[False, True, True], [True, False, False]])
    cats = ma.body_categories(pixels, moved)
    assert cats.tolist() == [[ma.STATIC, ma.MOVED, ma.OCCLUDED], [ma.MOVED, ma.OCCLUDED, ma.OCCLUDED]]
    assert ma.body_categories(pixels, moved, min_pixels=2)[1, 0] == ma.OCCLUDED


# ---------------------------------------------------------------------------- position errors
def test_position_errors_follow_body_poses_including_rotation():
    # body 1 carried 10 cm along x, body 2 turned 90 degrees about z; memory means stay put
    mean = torch.tensor([[[0.1, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.3, 0.3, 0.3], [9.0, 9.0, 9.0]]])
    body = torch.tensor([[1, 2, 0, -1, 1]])
    coords = torch.tensor([[[0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    valid = torch.tensor([[True, True, True, True, False]])
    pose = torch.zeros(1, 2, 7)
    pose[0, 0, :4] = torch.tensor([0.1, 0.0, 0.0, 1.0])
    c = math.cos(math.pi / 4)
    pose[0, 1, :3] = torch.tensor([1.0, -0.2, 0.0])
    pose[0, 1, 3:] = torch.tensor([c, 0.0, 0.0, c])  # +90 deg about z: body (0.2, 0, 0) -> world (1.0, 0.0, 0)
    err, count = ma.position_errors(mean, valid, body, coords, pose)
    assert count.tolist() == [[1, 1, 1]]  # background, body 1, body 2 (robot and free slot left out)
    assert err[0].tolist() == pytest.approx([0.0, 10.0, 0.0], abs=1e-4)


def test_error_table_aggregates_by_category():
    err = torch.tensor([[1.0, 2.0, 4.0, 8.0], [3.0, 6.0, 0.0, 10.0]])  # [T, K+1], col 0 background
    count = torch.tensor([[5, 1, 3, 0], [5, 1, 0, 2]])
    cat = torch.tensor([[ma.STATIC, ma.MOVED, ma.OCCLUDED], [ma.STATIC, ma.MOVED, ma.OCCLUDED]])
    table = ma.error_table(err, count, cat)
    assert table["static"]["n"] == 2 and table["static"]["mean_cm"] == pytest.approx(4.0)
    assert table["moved"]["n"] == 1 and table["moved"]["mean_cm"] == pytest.approx(4.0)  # step 1 holds none
    assert table["occluded"]["n"] == 1 and table["occluded"]["mean_cm"] == pytest.approx(10.0)
    assert table["background"]["mean_cm"] == pytest.approx(2.0) and table["background"]["gaussians"] == 10
    moved = torch.tensor([[False, False, True], [False, False, False]])
    split = ma.occluded_split(err, count, cat, moved)
    assert split["occluded_moved"]["n"] == 0 and split["occluded_static"]["n"] == 1
    per_body = ma.per_body_errors(err, count, cat)
    assert per_body.shape == (3, 3, 2) and per_body[2, ma.OCCLUDED].tolist() == [10.0, 1.0]
    empty = ma.error_table(err, torch.zeros_like(count), cat)
    assert empty["static"]["n"] == 0 and math.isnan(empty["static"]["mean_cm"])


# ---------------------------------------------------------------------------- weights
def test_load_policy_weights_matches_modules_when_one_is_inserted():
    from tensordict.nn import TensorDictModule, TensorDictSequential

    def mod(i, o, key):
        return TensorDictModule(torch.nn.Linear(i, o), in_keys=[key], out_keys=[key + "_out"])

    torch.manual_seed(0)
    old = TensorDictSequential(mod(2, 3, "a"), mod(3, 4, "b"))
    new = TensorDictSequential(mod(2, 3, "a"), mod(5, 5, "extra"), mod(3, 4, "b"))
    report = ma.load_policy_weights(new, old.state_dict())
    assert report["loaded"] == ["TensorDictModule", "TensorDictModule"] and report["fresh"] == ["TensorDictModule"]
    assert torch.equal(new.module[2].module.weight, old.module[1].module.weight)
    assert torch.equal(new.module[0].module.weight, old.module[0].module.weight)
    # a module that gained a parameter since: its other entries load, the new one is reported
    class Gated(torch.nn.Module):
        def __init__(self, extra):
            super().__init__()
            self.a, self.b, self.c, self.d = (torch.nn.Linear(2, 2) for _ in range(4))
            if extra:
                self.gate = torch.nn.Parameter(torch.zeros(1))

    older = TensorDictSequential(TensorDictModule(Gated(False), in_keys=["x"], out_keys=["y"]))
    newer = TensorDictSequential(TensorDictModule(Gated(True), in_keys=["x"], out_keys=["y"]))
    report = ma.load_policy_weights(newer, older.state_dict())
    assert report["partial"] == {"TensorDictModule": ["module.gate"]}
    assert torch.equal(newer.module[0].module.d.weight, older.module[0].module.d.weight)


# ---------------------------------------------------------------------------- one body's Gaussians
def test_token_bodies_takes_the_commonest_valid_label_of_each_token():
    from gm_rl.metrics import token_bodies

    group = torch.tensor([[0, 1, 1, 1, 2, -1, 2]])
    body = torch.tensor([[0, 3, -1, 3, 2, 5, 4]])
    valid = torch.tensor([[True, True, True, True, True, True, False]])
    assert token_bodies(group, body, 4).tolist() == [[0, 3, 2, -2]]  # token 2's tie: the lowest label
    assert token_bodies(group, body, 4, valid).tolist() == [[0, 3, 2, -2]]
    assert token_bodies(group, body, 4, valid & (body != 2)).tolist() == [[0, 3, -2, -2]]
    assert [ma.body_label(i, ["a", "b", "cube"]) for i in (3, -3, -2, -1, 0)] == ["cube", "ghost", "none", "robot", "background"]


def _labelled_memory(n, rows):
    """A memory [1] with N = n slots; rows: {slot: (body_id, t_created, (x, y, z), existence)}."""
    from gm_rl.memory.state import MemorySpec

    memory = empty_memory(MemorySpec(capacity=n, feature_dim=4, label=True), 1)
    for slot, (body, t, xyz, e) in rows.items():
        memory["valid"][0, slot] = True
        memory["label", "body_id"][0, slot] = body
        memory["t_created"][0, slot] = t
        memory["mean"][0, slot] = torch.tensor(xyz)
        memory["existence"][0, slot] = e
    return memory


def test_body_slot_trace_splits_what_a_write_kept_pruned_evicted_and_inserted():
    cube = 2
    read = _labelled_memory(6, {0: (cube, 1, (0.0, 0.0, 0.0), 0.9), 1: (cube, 1, (0.1, 0.0, 0.0), 0.3),
                                2: (cube, 2, (0.2, 0.0, 0.0), 0.5), 3: (0, 1, (1.0, 0.0, 0.0), 0.9),
                                4: (cube, 3, (0.3, 0.0, 0.0), 0.1)})
    committed = _labelled_memory(6, {0: (cube, 1, (0.5, 0.0, 0.0), 0.9), 2: (0, 7, (1.0, 1.0, 0.0), 0.9),
                                     3: (0, 1, (1.0, 0.0, 0.0), 0.9), 4: (cube, 7, (0.5, 0.0, 0.0), 0.9),
                                     5: (cube, 7, (0.5, 0.3, 0.0), 0.9)})
    pruned = torch.tensor([[False, True, False, False, True, False]])  # slot 4 was pruned, then reused by an insert
    match = torch.zeros(1, 2, 6)
    match[0, 0, :3] = 0.2  # token 0 (the robot) holds 0.6 of the cube's mass, token 1 (background) 0.2
    match[0, 1, 4] = 0.2
    eta = torch.tensor([[0.4, 0.2, 0.0, 0.9, 0.4, 0.0]])
    tokens = torch.tensor([[-1, 0]])
    out = ma.body_slot_trace(read, committed, match, eta, cube, torch.tensor([[0.5, 0.1, 0.0]]),
                             torch.tensor([[0.5, 0.1, 0.3]]), pruned, tokens)
    got = {k: v.tolist()[0] for k, v in out.items()}
    assert (got["held"], got["inserted"], got["lost_pruned"], got["lost_evicted"]) == (3, 2, 2, 1)
    assert got["held"] == 4 - got["lost_pruned"] - got["lost_evicted"] + got["inserted"]  # nothing else changes the count
    assert got["to_body_cm"] == pytest.approx(0.0, abs=1e-4) and got["to_tcp_cm"] == pytest.approx(30.0, abs=1e-3)
    assert got["eta"] == pytest.approx(0.25) and got["evidence"] == pytest.approx(0.2)
    assert got["existence"] == pytest.approx((0.9 + 0.3 + 0.5 + 0.1) / 4)
    assert got["top_token_body"] == -1 and got["top_token_share"] == pytest.approx(0.75)
    # nothing of the body in the memory: no counts, NaN places, no token
    empty = ma.body_slot_trace(read, committed, match, eta, 7, torch.zeros(1, 3), torch.zeros(1, 3), pruned, tokens)
    assert empty["held"].item() == 0 and math.isnan(empty["to_body_cm"].item()) and math.isnan(empty["eta"].item())
    assert empty["top_token_body"].item() == -2


# ---------------------------------------------------------------------------- replay stream
def synthetic_episode(steps=4, size=24):
    """A [T] demo-like episode: a box (body 1) sliding 4 cm per step along x under two cameras."""
    frames = []
    for t in range(steps):
        x = -0.06 + 0.04 * t
        td = scene(batch=1, views=2, size=size, boxes=((x, 0.0, 0.1, 0.08),))[0]
        td.set(("privileged", "segmentation"), td.get(("obs", "segmentation")).clone())
        td.set(("privileged", "object_pose"), torch.tensor([[x, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]]))
        td.set(("task", "subtask"), torch.tensor([0]))
        td.set(("task", "subtask_done"), torch.tensor([False]))
        td.set(("next", "task", "subtask_done"), torch.tensor([t == steps - 1]))
        frames.append(td)
    ep = torch.stack(frames)
    ep.set(("task", "instruction"), NonTensorStack(*["push the red box"] * steps))
    return ep


@pytest.fixture(scope="module")
def frozen_memory_policy():
    from gm_rl.policy import make_policy

    cfg = get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128, "memory.fixed_eta": 0.0,
                                        "memory.tcp_relative": False})
    torch.manual_seed(0)
    return make_policy(cfg, proprio_dim=25).eval()


def test_replay_episode_records_every_step_and_a_memory_that_does_not_follow(frozen_memory_policy):
    stream = ma.MemoryStream(frozen_memory_policy, seed=0)
    ep = synthetic_episode()
    rec = ma.replay_episode(stream, ep, render_steps=[2])
    t, n = ep.shape[0], 256
    assert rec["eta"].shape == (t, n) and rec["body"].shape == (t, n) and rec["error"].shape == (t, 2)
    assert rec["pixels"].shape == (t, 1) and bool(rec["written"].all()) and rec["subtask_done"].tolist()[-1]
    assert rec["inserted"][0] > 0 and rec["size"][0] == rec["inserted"][0]
    assert not rec["valid"][0].any() and rec["eta"][0].abs().sum() == 0  # step 0 reads an empty memory
    assert set(rec["memories"]) == {2} and rec["memories"][2].batch_size == torch.Size([])
    # just inserted: no error; with eta fixed at 0 the box's first Gaussians stay behind as it slides
    assert rec["count"][0, 1] > 0 and rec["error"][0, 1] == pytest.approx(0.0, abs=1e-4)
    assert rec["error"][0, 0] == pytest.approx(0.0, abs=1e-4)
    later = rec["count"][1:, 1] > 0
    assert later.any() and (rec["error"][1:, 1][later] > 0.5).all()
    table, per_body = ma.episode_error_tables([rec])
    assert table["moved"]["n"] >= 1 and per_body.shape == (1, 3, 2)


def test_behaviour_figures_from_a_replay_with_frames(frozen_memory_policy, tmp_path):
    from gm_rl import plots

    rec = ma.replay_episode(ma.MemoryStream(frozen_memory_policy, seed=0), synthetic_episode(steps=3), keep_frames=True)
    frames = rec["frames"]
    assert frames["mean"].shape == (3, 256, 3) and frames["body"].shape == (3, 256) and frames["rgb"].shape == (3, 24, 24, 3)
    assert torch.equal(frames["valid"], rec["valid"])  # the memory read at each step, like eta
    out = plots.behaviour_figures([rec], ["box"], out=str(tmp_path), prefix="t", title="synthetic", capacity=256,
                                  render_times=3, scale=1)
    assert sorted(out["paths"]) == ["eta_distribution", "eta_over_time", "memory_size", "renders"]
    assert all(os.path.getsize(p) > 1000 for p in out["paths"].values()) and out["render_steps"] == [0, 1, 2]


def test_write_prunes_counts_the_carving_of_a_learned_write():
    """``memory.carve_learned``: the sliding box's copies behind it fade where the views see the table
    through them (soft existence off, so nothing else prunes); ``write_prunes`` recomputes what the
    write pruned, the carving included."""
    from gm_rl.policy import make_policy

    pruned = {}
    for carve in (False, True):
        cfg = get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128, "memory.fixed_eta": 0.0,
                                            "memory.tcp_relative": False, "memory.soft_existence": False,
                                            "memory.carve_learned": carve})
        torch.manual_seed(0)
        stream = ma.MemoryStream(make_policy(cfg, proprio_dim=25).eval(), seed=0)
        checks = []

        def observe(t, td, memory, committed):
            checks.append((int(ma.write_prunes(stream.modules[-1], td, memory).sum()), int(td.get(("uma", "pruned")).sum())))
            return {}

        ma.replay_episode(stream, synthetic_episode(steps=6), observer=observe)
        assert all(a == b for a, b in checks), checks
        pruned[carve] = sum(a for a, _ in checks)
    assert pruned[False] == 0 and pruned[True] > 0  # without soft existence only the carving prunes


def test_memory_trace_follows_a_body_through_the_replay(frozen_memory_policy, tmp_path):
    """recipes/memory_trace.py's observer on the sliding box: the write's own prune count is what
    ``write_prunes`` recomputes, the count of the box's Gaussians is conserved step to step, and the
    figure is drawn."""
    from gm_rl import plots
    from recipes.memory_trace import INSERTION, SERIES, tracer

    stream = ma.MemoryStream(frozen_memory_policy, seed=0)
    trace = tracer(stream, 1)
    checks = []

    def observe(t, td, memory, committed):
        checks.append((int(ma.write_prunes(stream.modules[-1], td, memory).sum()), int(td.get(("uma", "pruned")).sum())))
        return trace(t, td, memory, committed)

    rec = ma.replay_episode(stream, synthetic_episode(), observer=observe)
    got = rec["observed"]
    assert set(got) == set(SERIES) | set(INSERTION) and got["held"].shape == (4,)
    # every labelled token is called once a step it writes; at step 0 the empty memory holds nothing
    calls = got["new_inserted"] + got["new_missed"] + got["held_inserted"] + got["held_skipped"]
    assert (calls > 0).all() and got["held_inserted"][0] == 0 and got["held_skipped"][0] == 0
    assert (got["coverage_agrees"] <= calls).all() and got["coverage_agrees"][0] == calls[0]  # nothing held: all new
    assert all(a == b for a, b in checks)
    assert torch.equal(got["held"], rec["count"][:, 1])  # the box's Gaussians after each write
    before = torch.cat([torch.zeros(1, dtype=got["held"].dtype), got["held"][:-1]])
    assert torch.equal(got["held"], before + got["inserted"] - got["lost_pruned"] - got["lost_evicted"])
    assert torch.isnan(got["to_tcp_cm"]).all()  # the synthetic recording has no TCP
    assert (got["to_body_cm"][got["held"] > 0] >= 0).all()
    path = plots.plot_body_trace({k: v.numpy() for k, v in got.items()}, str(tmp_path / "trace.png"),
                                 occluded=torch.tensor([False, False, True, True]).numpy(), token_names={1: "box"})
    assert os.path.getsize(path) > 1000


def test_memory_trace_summary_splits_steps_after_first_sight_by_visibility():
    from recipes.memory_trace import SERIES, summarize

    nan = float("nan")
    ep = {k: torch.zeros(4) for k in SERIES}
    ep.update(held=torch.tensor([0.0, 3, 2, 0]), lost_evicted=torch.tensor([0.0, 0, 1, 2]), size=torch.tensor([10.0, 12, 12, 12]),
              to_body_cm=torch.tensor([nan, 1.0, 5.0, nan]), to_tcp_cm=torch.tensor([nan, 9.0, 2.0, nan]),
              top_token_body=torch.tensor([-2.0, 3, -1, -2]),
              seen=torch.tensor([False, True, True, True]), occluded=torch.tensor([True, False, True, True]))
    ep.update(new_inserted=torch.tensor([2.0, 0, 1, 0]), held_inserted=torch.tensor([0.0, 1, 1, 1]))
    out = summarize([ep], ["a", "b", "cube"])
    hidden, seen = out["occluded"], out["visible"]
    assert out["insertion"]["new_inserted"] == 3 and out["insertion"]["held_inserted"] == 3  # over every step
    assert (hidden["steps"], hidden["held_steps"], hidden["lost_evicted"], hidden["nearer_tcp_steps"]) == (2, 1, 3, 1)
    assert hidden["to_body_cm_median"] == 5.0 and hidden["top_token_body"] == {"robot": 1}
    assert (seen["steps"], seen["held_steps"], seen["top_token_body"]) == (1, 1, {"cube": 1})
    never = dict(ep, seen=torch.zeros(4, dtype=torch.bool))  # a body no view showed: no steps, no medians
    empty = summarize([never], ["a", "b", "cube"])["occluded"]
    assert empty["steps"] == 0 and empty["to_body_cm_median"] is None and empty["gaussians_held_mean"] is None


def test_with_labeler_inserts_after_the_encoder(frozen_memory_policy):
    from gm_rl.modules.gaussian_encoder import GaussianEncoder
    from gm_rl.modules.gaussian_labeler import GaussianLabeler

    labelled = ma.with_labeler(frozen_memory_policy)
    kinds = [type(m) for m in labelled.module]
    assert kinds[0] is GaussianEncoder and kinds[1] is GaussianLabeler and labelled.config is frozen_memory_policy.config
    assert ma.with_labeler(labelled) is labelled
    assert len(labelled.module) == len(frozen_memory_policy.module) + 1


# ---------------------------------------------------------------------------- evaluation recorder
def fake_batch(steps, done_at, n=8, k=2, render=True):
    """Collected transitions [T] with the keys EpisodeRecorder reads (memory of n slots, k bodies)."""
    mem = empty_memory(get_config("tiny").replace(**{"memory.capacity": n}).memory.spec(), steps)
    valid = torch.zeros(steps, n, dtype=torch.bool)
    valid[:, :3] = True
    mem.set("valid", valid)
    mem.set(("label", "body_id"), torch.tensor([0, 1, -1] + [-1] * (n - 3)).expand(steps, n).clone())
    pose = torch.zeros(steps, k, 7)
    pose[..., 3] = 1
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[list(done_at)] = True
    td = TensorDict({
        "memory": mem, ("next", "memory"): mem.clone(), ("uma", "eta"): torch.rand(steps, n) * valid,
        ("uma", "match"): torch.rand(steps, 3, n), ("uma", "inserted"): torch.ones(steps, dtype=torch.long),
        ("uma", "pruned"): torch.zeros(steps, dtype=torch.long), ("uma", "memory_size"): valid.sum(-1, keepdim=True),
        ("uma", "written"): torch.ones(steps, 1, dtype=torch.bool),
        ("task", "subtask"): torch.zeros(steps, 1, dtype=torch.long), ("task", "subtask_done"): torch.zeros(steps, 1, dtype=torch.bool),
        ("next", "task", "subtask_done"): done.clone(), ("next", "done"): done,
        ("privileged", "object_pose"): pose, ("privileged", "segmentation"): torch.ones(steps, 3, 4, 4, dtype=torch.long),
        ("obs", "rgb"): torch.zeros(steps, 3, 4, 4, 3, dtype=torch.uint8), ("obs", "intrinsics"): torch.eye(3).expand(steps, 3, 3, 3),
        ("obs", "cam2world"): torch.eye(4).expand(steps, 3, 4, 4),
    }, batch_size=[steps])
    return td.unsqueeze(0)  # the collector's [env batch, T]


def test_episode_recorder_splits_episodes_and_keeps_frames_of_the_rendered_one():
    rec = ma.EpisodeRecorder(num_bodies=2, render_episodes=(1,))
    rec(fake_batch(5, done_at=[2]))
    rec(fake_batch(4, done_at=[1, 3]))
    assert [e["eta"].shape[0] for e in rec.episodes] == [3, 4, 2] and rec.current == 0
    assert "frames" not in rec.episodes[0] and "frames" in rec.episodes[1] and "frames" not in rec.episodes[2]
    assert rec.episodes[1]["frames"]["mean"].shape == (4, 8, 3) and rec.episodes[1]["frames"]["rgb"].shape == (4, 4, 4, 3)
    assert rec.episodes[0]["size"].tolist() == [3, 3, 3] and rec.episodes[0]["pixels"].shape == (3, 2)
    # the collector reuses its buffers: what the recorder kept must not change when they are overwritten
    batch = fake_batch(3, done_at=[])
    rec(batch)
    kept = rec._rows[0]["object_pose"].clone(), rec._rows[0]["eta"].clone()
    batch.apply_(lambda x: x.zero_() if x.dtype.is_floating_point else x)
    assert torch.equal(rec._rows[0]["object_pose"], kept[0]) and torch.equal(rec._rows[0]["eta"], kept[1])
    groups = ma.episode_eta_groups(rec.episodes)
    assert groups["background"].numel() == 9 and groups["static_objects"].numel() == 9 and groups["manipulated"].numel() == 0


def test_evaluate_rejects_a_recorder_with_workers():
    from gm_rl.evaluation import evaluate

    with pytest.raises(ValueError, match="recorder"):
        evaluate(None, None, 1, workers=2, recorder=lambda td: None)


# ---------------------------------------------------------------------------- real data
@pytest.mark.sim
def test_one_real_demo_step_through_the_replay(tmp_path):
    """The first steps of a recorded expert demonstration of GM-HiddenBin-v1 through memory_quality's
    core (``replay_episode``) with an untrained memory: labels, errors and categories are consistent.
    The demonstration is recorded here on the real simulator (3 steps), so a fresh clone runs it too."""
    from gm_rl.data import DemoDataset, collect_demos
    from gm_rl.policy import make_policy

    collect_demos(tmp_path / "demos", "GM-HiddenBin-v1", 1, num_subtasks=2, image_size=64, workers=0,
                  only_success=False, max_episode_steps=3, progress=False)
    ds = DemoDataset(tmp_path / "demos")
    ep = ds.episode(0)[:2]
    cfg = get_config("tiny").replace(**{"memory.capacity": 1024, "encoder.live_gaussians": 512})
    torch.manual_seed(0)
    rec = ma.replay_episode(ma.MemoryStream(make_policy(cfg).eval(), seed=0), ep)
    k = ep.get(("privileged", "object_pose")).shape[-2]
    assert rec["error"].shape == (2, k + 1) and rec["pixels"].shape == (2, k)
    assert rec["inserted"][0] > 0 and rec["count"][0].sum() > 0
    assert rec["error"][0][rec["count"][0] > 0].abs().max() < 1e-3  # just inserted: exactly where the bodies are
    body = rec["body"][1][rec["valid"][1]]
    assert (body >= -1).all() and (body <= k).all() and (body >= 1).any()
    table, _ = ma.episode_error_tables([rec])
    assert table["static"]["n"] > 0


@pytest.mark.sim
def test_geometric_memory_keeps_the_hidden_cube_where_it_rests(tmp_path):
    """A whole expert episode of GM-HiddenBin-v1 (2 sub-tasks) recorded on the real simulator, replayed
    through the geometric write rule (nothing trained): at every step the lids hide the cube, the memory
    holds Gaussians of it within 2 cm of its faces where it lies in its bin and none nearer to the other
    bin, and the memory stays under its capacity."""
    from gm_rl.data import DemoDataset, collect_demos
    from gm_rl.memory_analysis import body_names
    from gm_rl.envs import make_env
    from gm_rl.policy import make_policy

    collect_demos(tmp_path / "demos", "GM-HiddenBin-v1", 1, num_subtasks=2, image_size=64, workers=0, seed=3, progress=False)
    ep = DemoDataset(tmp_path / "demos").episode(0)
    env = make_env("GM-HiddenBin-v1", cameras="none", num_subtasks=2)
    cube = body_names(env).index("cube")
    env.close()
    cfg = get_config("tiny").replace(**{"memory.capacity": 4096, "encoder.live_gaussians": 512, "memory.write_rule": "geometric"})
    torch.manual_seed(0)
    rec = ma.replay_episode(ma.MemoryStream(make_policy(cfg).eval(), seed=0), ep, render_steps=range(ep.shape[0]))
    seen = (rec["pixels"][:, cube] > 0).long().cummax(0).values.bool()
    hidden = (seen & (rec["pixels"][:, cube] == 0)).nonzero().reshape(-1).tolist()
    assert len(hidden) >= 3, "the lids never hid the cube"
    for t in hidden:
        memory = rec["memories"][t]
        mine = memory["valid"] & (memory["label", "body_id"] == cube + 1)
        assert mine.any(), t
        where = rec["object_pose"][t, cube, :3]
        assert (memory["mean"][mine] - where).norm(dim=-1).min() < 0.035 + 0.02, t  # on the 4 cm cube's faces
        # copies left along the carry may linger where the arm still hides them, but none lies over the other bin
        bins = ep["privileged", "bin_pose"][t, :, :2]
        holder = int(ep["privileged", "cube_bin"][t])
        xy = memory["mean"][mine][:, :2]
        assert ((xy - bins[holder]).norm(dim=-1) < (xy - bins[1 - holder]).norm(dim=-1)).all(), t
    assert int(rec["size"].max()) < cfg.memory.capacity
    # recipes/memory_cue_probe.py reads it under the right lid at every touch step
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location("memory_cue_probe", Path(__file__).parent.parent / "recipes" / "memory_cue_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    out = probe.main([str(tmp_path / "demos"), "--episodes", "1", "--sharpness", "20",
                      "--set", "memory.write_rule=geometric", "--set", "memory.capacity=4096"])
    assert out["total"] >= 3 and out["right"] == out["total"]
    # recipes/memory_trace.py follows the cube: held at every hidden step, nothing of it evicted (its centroid
    # is no test: the copies left along the carry pull it off the resting cube)
    from recipes.memory_trace import main as memory_trace

    traced = memory_trace(["--define", "geo=--set memory.write_rule=geometric --set memory.capacity=4096 "
                           "--set encoder.live_gaussians=512", "--variants", "geo", "--demo-dir", str(tmp_path / "demos"),
                           "--episodes", "1", "--out", str(tmp_path / "trace")])
    hidden_steps = traced[0]["summary"]["occluded"]
    assert hidden_steps["steps"] == len(hidden) and hidden_steps["held_steps"] == len(hidden)
    assert hidden_steps["lost_evicted"] == 0 and hidden_steps["top_token_body"]
    assert sorted(p.name for p in (tmp_path / "trace").iterdir()) == [
        "memory_trace_GM-HiddenBin-v1_cube.csv", "memory_trace_GM-HiddenBin-v1_cube.json", "memory_trace_GM-HiddenBin-v1_cube_geo.png"]


@pytest.mark.sim
@pytest.mark.slow
def test_short_real_episode_through_evaluate_with_the_recorder():
    """A 4-step GM-HiddenBin-v1 episode on the CPU simulator with an untrained policy: the recorder
    keeps every step of it with labelled memory slots and body names from the env."""
    from gm_rl.evaluation import eval_env_factory, evaluate
    from gm_rl.policy import make_policy

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cfg = get_config("tiny").replace(**{"memory.capacity": 512, "encoder.live_gaussians": 256})
    torch.manual_seed(0)
    policy = ma.with_labeler(make_policy(cfg)).eval()
    factory = eval_env_factory("GM-HiddenBin-v1", cfg, num_subtasks=2, cameras="three_view", image_size=64, seed=123,
                               steps_per_subtask=2)
    env = factory()
    names = ma.body_names(env)
    assert names[:5] == ["bin_left", "bin_right", "lid_left", "lid_right", "cube"]
    rec = ma.EpisodeRecorder(len(names))
    out = evaluate(policy, lambda: env, 1, progress=False, recorder=rec)
    assert len(out["episodes"]) == 1 and len(rec.episodes) >= 1
    ep = rec.episodes[0]
    assert ep["eta"].shape[0] == out["episodes"][0]["length"] == 4
    assert "frames" in ep and ep["frames"]["rgb"].shape[1:] == (64, 64, 3)
    assert ep["size"][0] > 0 and (ep["body"][1][ep["valid"][1]] >= 0).any()
    assert ep["error"][0][ep["count"][0] > 0].abs().max() < 1e-3

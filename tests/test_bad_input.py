"""Bad input to the encoder, the memory and the policy's readers: each case raises a clear error
(the key, what is expected, what came) or has a documented behaviour (masked, skipped, truncated),
and nothing non-finite ever enters the memory (issue 7, item 1)."""
import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from gm_rl.memory import MemorySpec, check_memory, empty_memory, insert, prune, update_existence, update_positions
from gm_rl.memory.ops import cap, gather_objects, object_centroid_of_slots
from gm_rl.modules.gaussian_encoder import MAX_DEPTH, GaussianEncoder
from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
from gm_rl.modules.text_encoder import TextEncoder
from gm_rl.modules.uma import TimeBiasedCrossAttention
from gm_rl.modules.visual_tokenizer import VisualTokenizer
from scenes import scene
from test_memory_modules import run, small_config

NAN, INF = float("nan"), float("inf")


def encoder(cfg, seed=0):
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(seed)
    return enc


def all_finite(td) -> bool:
    return all(bool(torch.isfinite(x).all()) for x in td.values(True, True) if x.is_floating_point())


@pytest.fixture(scope="module")
def cfg():
    return small_config()


@pytest.fixture
def modules(cfg):
    torch.manual_seed(0)
    return [encoder(cfg), ReadQueries(cfg), GaussianMemory(cfg)]


# ------------------------------------------------------------------ depth: no-hit pixels


@pytest.mark.parametrize("bad", [NAN, INF, -INF, 0.0, -1.0, MAX_DEPTH + 1.0])
def test_no_hit_depth_is_masked_and_never_nan(cfg, modules, bad):
    obs = scene(batch=2)
    good = obs["obs", "depth"].clone()
    obs["obs", "depth"].fill_(bad)
    # fewer valid pixels than M = 128, so the sampler has to return bad ones too
    obs["obs", "depth"][0, 0, 10:18, 10:18] = good[0, 0, 10:18, 10:18]
    obs["obs", "depth"][1, 1, :4, :] = good[1, 1, :4, :]
    bad_px = ~((obs["obs", "depth"] > 0) & (obs["obs", "depth"] < MAX_DEPTH))
    td = run(modules, obs, empty_memory(cfg.memory.spec(), 2), 0, cfg)
    live = td["live"]
    sampled_bad = bad_px.reshape(2, -1).gather(1, live["pixel"])
    assert sampled_bad.any(), "the test must sample some bad pixels to mean anything"
    assert not (live["valid"] & sampled_bad).any()
    assert all_finite(live) and all_finite(td["objects"])
    torch.testing.assert_close(live["quat"].norm(dim=-1), torch.ones(2, 128))
    memory = td["next", "memory"]
    check_memory(memory, cfg.memory.spec())  # includes: no NaN/inf in a valid slot
    assert all_finite(memory) and memory["valid"].any()


def test_frame_without_any_hit_has_no_token_and_leaves_the_memory_unchanged(cfg, modules):
    memory = run(modules, scene(), empty_memory(cfg.memory.spec(), 1), 0, cfg)["next", "memory"]
    assert memory["valid"].sum() > 0
    for fill in (NAN, 0.0, INF):
        blank = scene()
        blank["obs", "depth"].fill_(fill)
        td = run(modules, blank, memory, 1, cfg)
        assert not td["objects", "mask"].any() and not td["live", "valid"].any()
        assert td["uma", "inserted"].item() == 0 and td["uma", "pruned"].item() == 0
        assert torch.isfinite(td["uma", "z_mem"]).all() and (td["uma", "match"] == 0).all()
        after = td["next", "memory"]
        for key in memory.keys(True, True):
            assert torch.equal(after[key], memory[key]), key
    # from an empty memory, a blank frame keeps it empty
    td = run(modules, blank, empty_memory(cfg.memory.spec(), 1), 0, cfg)
    assert not td["next", "memory", "valid"].any() and torch.isfinite(td["uma", "z_mem"]).all()


def test_all_background_frame_is_one_token_like_any_segment(cfg, modules):
    obs = scene(boxes=())  # only the table, segmentation id 0 everywhere
    assert (obs["obs", "segmentation"] == 0).all()
    td = run(modules, obs, empty_memory(cfg.memory.spec(), 1), 0, cfg)
    assert td["objects", "mask"].sum().item() == 1 and (td["live", "group"] == 0).all()
    memory = td["next", "memory"]
    assert memory["valid"].sum() == 128 and all_finite(memory)


# ------------------------------------------------------------------ segments and token budget


def test_more_segments_than_the_budget_keep_the_largest(cfg, modules):
    # six boxes of distinct sizes; the two smallest are blue and green, the others red
    boxes = ((-0.5, -0.5, 0.1, 0.10), (0.5, -0.5, 0.1, 0.14), (-0.5, 0.5, 0.1, 0.18), (0.5, 0.5, 0.1, 0.22),
             (0.0, 0.5, 0.1, 0.04), (0.0, -0.5, 0.1, 0.05))
    colors = ((220, 30, 30),) * 4 + ((30, 30, 220), (30, 220, 30))
    obs = scene(size=48, boxes=boxes, colors=colors)
    cfg4 = small_config(**{"encoder.max_objects": 4, "encoder.live_gaussians": 512})
    mods = [encoder(cfg4), ReadQueries(cfg4), GaussianMemory(cfg4)]
    td = run(mods, obs, empty_memory(cfg4.memory.spec(), 1), 0, cfg4)
    seg = obs["obs", "segmentation"].reshape(1, -1).gather(1, td["live", "pixel"])[0]
    group = td["live", "group"][0]
    sampled = torch.bincount(seg, minlength=7)  # Gaussians per segment (0 = table)
    kept = set(torch.argsort(sampled, descending=True, stable=True)[:4].tolist())
    assert td["objects", "mask"].sum().item() == 4
    for s in range(7):
        assert ((group[seg == s] >= 0).all() if s in kept else (group[seg == s] == -1).all()), s
    assert {5, 6}.isdisjoint(kept)  # the two smallest boxes lost their token
    # their Gaussians stay live but are never inserted: no blue or green in the memory
    memory = td["next", "memory"]
    color = memory["color"][memory["valid"]]
    assert memory["valid"].sum() > 0 and not ((color[:, 0] < 0.2) & ((color[:, 1] > 0.5) | (color[:, 2] > 0.5))).any()
    # object slots are numbered by size: count descending
    counts = td["objects", "count"][0]
    assert (counts[:-1] >= counts[1:]).all()


def test_huge_and_negative_segment_ids(cfg):
    obs = scene(boxes=((0.0, 0.0, 0.1, 0.25), (0.5, 0.5, 0.1, 0.15)))
    base = encoder(cfg)(obs.clone())
    huge = obs.clone()
    seg = huge["obs", "segmentation"]
    huge["obs", "segmentation"] = torch.where(seg > 0, seg * 10**12, seg)  # would bincount terabytes
    out = encoder(cfg)(huge)
    assert torch.equal(out["live", "group"], base["live", "group"])
    assert torch.equal(out["objects", "count"], base["objects", "count"])
    neg = obs.clone()
    neg["obs", "segmentation"] = torch.where(seg == 1, -3, seg)  # negative: no segment
    out = encoder(cfg)(neg)
    box = neg["obs", "segmentation"].reshape(1, -1).gather(1, out["live", "pixel"]) == -3
    assert box.any() and (out["live", "group"][box] == -1).all() and out["live", "valid"][box].all()
    assert out["objects", "mask"].sum().item() == 2  # table and the other box


# ------------------------------------------------------------------ shapes and dtypes


@pytest.mark.parametrize("key,bad,match", [
    ("depth", lambda x: x[..., :16], r"\('obs','depth'\) must be float metres \[B,V,H,W\] = \(1, 2, 32, 32\).*got torch.float32 \(1, 2, 32, 16\)"),
    ("depth", lambda x: x[:, :1], r"\('obs','depth'\).*\(1, 2, 32, 32\).*got .*\(1, 1, 32, 32\)"),
    ("segmentation", lambda x: x[..., :20, :], r"\('obs','segmentation'\) must be integer ids \[B,V,H,W\] = \(1, 2, 32, 32\).*\(1, 2, 20, 32\)"),
    ("rgb", lambda x: x[..., :24, :, :], r"\('obs','depth'\).*= \(1, 2, 24, 32\).*got torch.float32 \(1, 2, 32, 32\)"),
    ("rgb", lambda x: torch.cat([x, x[..., :1]], -1), r"\('obs','rgb'\) must be uint8 \[B,V,H,W,3\], got torch.uint8 \(1, 2, 32, 32, 4\)"),
    ("intrinsics", lambda x: x[:, :1], r"\('obs','intrinsics'\) must be float \[B,V,3,3\] = \(1, 2, 3, 3\), got torch.float32 \(1, 1, 3, 3\)"),
    ("cam2world", lambda x: x[..., :3, :], r"\('obs','cam2world'\) must be float \[B,V,4,4\] = \(1, 2, 4, 4\), got .*\(1, 2, 3, 4\)"),
])
def test_views_of_different_sizes_raise_naming_the_key(cfg, key, bad, match):
    obs = scene()
    obs = TensorDict({"obs": {k: (bad(v) if k == key else v) for k, v in obs["obs"].items()}}, [1])
    with pytest.raises(ValueError, match=match):
        encoder(cfg)(obs)


def test_visual_tokenizer_rejects_mismatched_views_and_float_rgb():
    tok = VisualTokenizer(16)
    obs = scene()
    obs["obs", "depth"] = obs["obs", "depth"][..., :16]
    with pytest.raises(ValueError, match=r"\('obs','depth'\).*\(1, 2, 32, 32\).*got torch.float32 \(1, 2, 32, 16\)"):
        tok(obs)
    obs = scene()
    obs["obs", "rgb"] = obs["obs", "rgb"].float() / 255
    with pytest.raises(ValueError, match=r"\('obs','rgb'\) must be uint8 .*got torch.float32"):
        tok(obs)
    obs = scene()
    base = tok(obs.clone())["policy", "z_2d"]
    obs["obs", "depth"] = obs["obs", "depth"].double()  # documented cast
    torch.testing.assert_close(tok(obs)["policy", "z_2d"], base)


@pytest.mark.parametrize("key,dtype,match", [
    ("rgb", torch.float32, r"\('obs','rgb'\) must be uint8 \[B,V,H,W,3\], got torch.float32"),
    ("depth", torch.int16, r"\('obs','depth'\) must be float metres.*got torch.int16"),
    ("segmentation", torch.float32, r"\('obs','segmentation'\) must be integer ids.*got torch.float32"),
    ("intrinsics", torch.int64, r"\('obs','intrinsics'\) must be float.*got torch.int64"),
])
def test_wrong_dtypes_raise(cfg, key, dtype, match):
    obs = scene()
    obs["obs", key] = obs["obs", key].to(dtype)
    with pytest.raises(ValueError, match=match):
        encoder(cfg)(obs)


def test_documented_casts_give_the_same_gaussians(cfg):
    enc = encoder(cfg)
    base = enc(scene())
    obs = scene()
    for key, dtype in (("depth", torch.float64), ("intrinsics", torch.float64), ("cam2world", torch.float64),
                       ("segmentation", torch.int32)):
        obs["obs", key] = obs["obs", key].to(dtype)
    enc.generator.manual_seed(0)
    out = enc(obs)
    for key in ("mean", "log_scale", "quat", "feature"):
        assert out["live", key].dtype == torch.float32
        torch.testing.assert_close(out["live", key], base["live", key])
    assert torch.equal(out["live", "group"], base["live", "group"])


@pytest.mark.parametrize("key,edit,match", [
    ("intrinsics", lambda x: x.__setitem__((0, 1, 0, 2), NAN), r"\('obs','intrinsics'\) must be finite, got NaN/inf in 1 entries"),
    ("intrinsics", lambda x: x.__setitem__((0, 0, 0, 0), 0.0), r"\('obs','intrinsics'\) must have positive focal lengths.*fx in \[0, 16\]"),
    ("cam2world", lambda x: x.__setitem__((0, 0, 2, 3), INF), r"\('obs','cam2world'\) must be finite"),
])
def test_bad_cameras_raise(cfg, key, edit, match):
    obs = scene()
    edit(obs["obs", key])
    with pytest.raises(ValueError, match=match):
        encoder(cfg)(obs)


# ------------------------------------------------------------------ memory


def test_empty_or_fully_pruned_memory_reads_without_nan(cfg, modules):
    memory = run(modules, scene(), empty_memory(cfg.memory.spec(), 1), 0, cfg)["next", "memory"]
    memory["existence"] = torch.where(memory["valid"], 0.01, memory["existence"])  # every live slot below 0.1
    pruned, n = prune(memory, cfg.memory.existence_threshold)
    assert n.item() == memory["valid"].sum().item() and not pruned["valid"].any()
    centroid, count, ids, mask = gather_objects(pruned, 4)
    assert not mask.any() and torch.isfinite(centroid).all()
    assert (object_centroid_of_slots(pruned) == 0).all()
    for mem in (pruned, empty_memory(cfg.memory.spec(), 1)):
        td = run(modules, scene(), mem, 1, cfg)
        assert (td["uma", "match"] == 0).all(), "nothing to match in an empty memory"
        for key in ("z_mem", "eta", "p_new"):
            assert torch.isfinite(td["uma", key]).all(), key
        assert td["uma", "inserted"].item() > 0 and all_finite(td["next", "memory"])


def test_memory_whose_live_slots_are_all_below_threshold_is_read_then_pruned(cfg, modules):
    memory = run(modules, scene(), empty_memory(cfg.memory.spec(), 1), 0, cfg)["next", "memory"]
    old = memory["valid"].clone()
    memory["existence"] = torch.where(old, 1e-9, memory["existence"])  # log(e) bias far below the null slot
    td = run(modules, scene(boxes=()), memory, 1, cfg)
    assert torch.isfinite(td["uma", "z_mem"]).all() and torch.isfinite(td["uma", "match"]).all()
    assert td["uma", "pruned"].item() == old.sum().item()
    assert all_finite(td["next", "memory"])


def test_cross_attention_over_an_all_masked_memory_is_finite():
    attn = TimeBiasedCrossAttention(16, 4)
    out, probs = attn(torch.randn(2, 3, 16), torch.randn(2, 5, 16), torch.zeros(2, 5), torch.zeros(2, 5, dtype=torch.bool))
    assert torch.isfinite(out).all() and (probs == 0).all()


def test_visibility_reads_nan_depth_as_unknown_and_no_hit_as_visible():
    from gm_rl.modules.memory_writer import visible_slots
    from scenes import down_camera

    k, c2w = down_camera(8, 8)
    mean = torch.tensor([[[-0.6, 0.6, 0.1], [0.6, 0.6, 0.1], [-0.6, -0.6, 0.1], [0.6, -0.6, 0.1]]])  # one per quadrant
    depth = torch.ones(1, 1, 8, 8)  # the table at 1 m: every point (z = 0.9 m) is in front of it
    depth[..., :4, :4] = NAN  # image top-left = world (-x, +y)
    depth[..., :4, 4:] = 0.0
    depth[..., 4:, :4] = INF
    valid = torch.ones(1, 4, dtype=torch.bool)
    for dtype in (torch.float32, torch.float64):  # float64 cameras and depth are cast
        vis = visible_slots(mean, valid, depth.to(dtype), k[None, None].to(dtype), c2w[None, None].to(dtype))
        assert vis.tolist() == [[False, True, True, True]]


def test_zero_quaternion_gives_finite_tokens(cfg):
    from gm_rl.modules.gaussian_tokens import GaussianTokenizer

    tok = GaussianTokenizer(cfg.memory, 16)
    f = cfg.memory.feature_dim
    quat = torch.zeros(1, 3, 4)
    quat[0, 1] = torch.tensor([0.0, 0.0, 0.0, 2.0])
    tokens = tok(torch.zeros(1, 3, 3), torch.full((1, 3, 3), -4.0), quat, torch.ones(1, 3, 1), torch.ones(1, 3, 3), torch.ones(1, 3, f))
    assert torch.isfinite(tokens).all()
    quat[0, 0] = torch.tensor([1.0, 0.0, 0.0, 0.0])
    torch.testing.assert_close(tok(torch.zeros(1, 3, 3), torch.full((1, 3, 3), -4.0), quat, torch.ones(1, 3, 1),
                                   torch.ones(1, 3, 3), torch.ones(1, 3, f))[0, 0], tokens[0, 0])


def test_memory_of_another_capacity_raises(cfg, modules):
    other = empty_memory(MemorySpec(capacity=256, feature_dim=cfg.memory.feature_dim), 1)
    with pytest.raises(ValueError, match=r"\('memory','valid'\) must be \[1, 512\] \(MemoryConfig capacity=512.*got \[1, 256\]"):
        run(modules, scene(), other, 0, cfg)
    other = empty_memory(MemorySpec(capacity=512, feature_dim=cfg.memory.feature_dim + 1), 1)
    with pytest.raises(ValueError, match=r"\('memory','feature'\) must be \[1, 512, 16\].*got \[1, 512, 17\]"):
        run(modules, scene(), other, 0, cfg)


def test_num_read_zero_is_refused():
    with pytest.raises(ValueError, match="UMAConfig.num_read must be >= 1, got 0"):
        GaussianMemory(small_config(**{"uma.num_read": 0}))


def test_ops_keep_non_finite_values_out_of_the_memory():
    spec = MemorySpec(capacity=6, feature_dim=2)
    g = torch.Generator().manual_seed(0)
    m = 5
    new = TensorDict(
        mean=torch.randn(1, m, 3, generator=g), log_scale=torch.full((1, m, 3), -4.0), quat=torch.randn(1, m, 4, generator=g),
        opacity=torch.rand(1, m, 1, generator=g), color=torch.rand(1, m, 3, generator=g), feature=torch.randn(1, m, 2, generator=g),
        object_id=torch.zeros(1, m, dtype=torch.long), mask=torch.ones(1, m, dtype=torch.bool), batch_size=[1],
    )
    new["mean"][0, 1, 2] = NAN
    new["feature"][0, 3, 0] = INF
    memory, n, source = insert(empty_memory(spec, 1), new, 0, 0, return_index=True)
    assert n.item() == 3 and sorted(source[source >= 0].tolist()) == [0, 2, 4]  # rows 1 and 3 skipped
    assert all_finite(memory)
    # NaN / inf displacement or gate: the slot does not move
    disp = torch.ones(1, 6, 3) * 0.1
    disp[0, 0, 1] = NAN
    eta = torch.full((1, 6), 0.5)
    eta[0, 1] = INF
    moved = update_positions(memory, disp, eta, 1)
    assert torch.equal(moved["mean"][0, :2], memory["mean"][0, :2]) and all_finite(moved)
    torch.testing.assert_close(moved["mean"][0, 2], memory["mean"][0, 2] + 0.05)
    # NaN evidence keeps the existence; a NaN existence becomes 0 and is pruned; a corrupted mean is pruned
    w = torch.ones(1, 6)
    w[0, 0] = NAN
    w[0, 1] = -1.0
    e = update_existence(moved["existence"], w, 0.5, valid=moved["valid"])
    assert e[0, 0] == moved["existence"][0, 0] and e[0, 1] == moved["existence"][0, 1] and torch.isfinite(e).all()
    bad = moved.clone()
    bad["existence"][0, 0] = NAN
    bad["existence"] = update_existence(bad["existence"], torch.ones(1, 6), 0.5, valid=bad["valid"])
    assert bad["existence"][0, 0] == 0
    bad["mean"][0, 2, 0] = INF
    out, pruned = prune(bad, 0.1)
    assert pruned.item() == 2 and not out["valid"][0, [0, 2]].any() and out["valid"].sum() == 1 and all_finite(out)
    # cap ranks a NaN existence lowest
    bad = moved.clone()
    bad["existence"][0, 2] = NAN
    capped, dropped = cap(bad, 2)
    assert dropped.item() == 1 and not capped["valid"][0, 2]


# ------------------------------------------------------------------ text


def test_empty_and_over_long_instructions():
    enc = TextEncoder()
    long = " ".join(["pick up the red cube and put it in the bin"] * 52)  # ~520 tokens > 512
    # one string per call: a batch would pad the short ones to 512 tokens too (slow on 2 cores)
    texts = ["", long, long + " then stack the green cube on the blue one" * 10, "pick up the red cube"]
    emb = torch.cat([enc.embed([t]) for t in texts])
    assert torch.isfinite(emb).all()
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(4))
    torch.testing.assert_close(emb[1], emb[2])  # past the limit: truncated, the tail changes nothing
    assert (emb[0] - emb[3]).abs().max() > 0.1  # the empty string is a string like any other


def test_instruction_count_and_type_errors():
    enc = TextEncoder()
    td = TensorDict({}, [2])
    td.set(("task", "instruction"), NonTensorStack("a", "b"))
    assert enc(td)["task", "text_embedding"].shape == (2, 384)
    td = TensorDict({"task": {"instruction": NonTensorStack("a", "b", "c")}}, [])
    with pytest.raises(ValueError, match=r"\('task','instruction'\) must hold one string per env, 1 .*got 3"):
        enc(td)
    td = TensorDict({}, [1])
    td.set(("task", "instruction"), NonTensorStack(None))
    with pytest.raises(TypeError, match=r"\('task','instruction'\) must hold strings, got NoneType"):
        enc(td)


def test_text_embedding_of_another_width_raises(cfg):
    td = TensorDict({"task": {"text_embedding": torch.ones(1, 384), "subtask": torch.zeros(1, 1, dtype=torch.long)}}, [1])
    with pytest.raises(ValueError, match=r"\('task','text_embedding'\) must be \[B, 8\] \(UMAConfig.text_dim.*got \(1, 384\)"):
        ReadQueries(cfg)(td)


# ------------------------------------------------------------------ real simulator


@pytest.mark.sim
def test_real_frame_with_nan_depth_through_the_encoder(cached_env, cfg):
    td = cached_env("PickCube-v1", "single", 32).reset(seed=0)
    obs = td.select("obs").clone()
    obs["obs", "depth"][..., :16, :] = NAN
    out = encoder(cfg)(obs)
    rows = (out["live", "pixel"] % (32 * 32)) // 32
    assert out["live", "valid"].any() and not (out["live", "valid"] & (rows < 16)).any()
    assert all_finite(out["live"]) and all_finite(out["objects"])

"""GaussianEncoder, UMA and MemoryWriter on synthetic scenes (no simulator)."""
import pytest
import torch
from tensordict import TensorDict

from gm_rl.config import get_config
from gm_rl.memory import empty_memory
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
from scenes import scene


def small_config(**overrides):
    cfg = get_config("tiny").replace(**{
        "memory.capacity": 512, "encoder.live_gaussians": 128, "encoder.max_objects": 4,
        "uma.dim": 32, "uma.layers": 2, "uma.num_read": 4, "uma.llm_dim": 16, "uma.text_dim": 8,
        **overrides,
    })
    return cfg


def step_td(obs_td, memory, t, cfg, subtask=0):
    b = obs_td.batch_size[0]
    td = obs_td.clone()
    td.set("memory", memory)
    td.set("step_count", torch.full((b, 1), t))
    td.set(("task", "subtask"), torch.full((b, 1), subtask))
    td.set(("task", "text_embedding"), torch.ones(b, cfg.uma.text_dim))
    return td


def run(modules, obs_td, memory, t, cfg, **kw):
    td = step_td(obs_td, memory, t, cfg, **kw)
    for m in modules:
        td = m(td)
    return td


@pytest.fixture
def parts():
    torch.manual_seed(2)  # untrained-writer behaviour (pruning a vanished box) holds for most seeds, not all
    cfg = small_config()
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(0)
    return cfg, [enc, ReadQueries(cfg), GaussianMemory(cfg)]


def test_encoder_unprojects_onto_the_scene():
    cfg = small_config()
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(0)
    td = enc(scene(batch=2))
    mean, group, valid = td["live", "mean"], td["live", "group"], td["live", "valid"]
    assert mean.shape == (2, 128, 3) and valid.all()
    box = td["live", "color"][..., 1] < 0.2  # red pixels
    assert box.any() and (~box).any()
    torch.testing.assert_close(mean[box][:, 2], torch.full_like(mean[box][:, 2], 0.1), atol=0.021, rtol=0)
    torch.testing.assert_close(mean[~box][:, 2], torch.zeros_like(mean[~box][:, 2]), atol=0.021, rtol=0)
    assert group[box].unique().numel() == 1 and group[~box].unique().numel() == 1
    assert td["objects", "mask"].sum(-1).tolist() == [2, 2]
    box_slot = group[0][box[0]][0]
    centroid = td["objects", "centroid"][0, box_slot]
    assert centroid[:2].abs().max() < 0.04 and abs(float(centroid[2].detach()) - 0.1) < 0.021


@pytest.mark.parametrize("seed", range(5))
def test_encoder_segmentation_free_grouping_separates_the_box(seed):
    cfg = small_config(**{"encoder.grouping": "cluster", "encoder.max_objects": 4})
    obs = scene(size=48, boxes=((0.3, 0.2, 0.1, 0.2),))
    obs["obs", "segmentation"].zero_()  # nothing to cheat with
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(seed)
    td = enc(obs)
    box = td["live", "color"][0, :, 1] < 0.2
    g = td["live", "group"][0]
    box_group = g[box].mode().values
    members = g == box_group
    assert (members & box).sum() >= 0.9 * box.sum() and (members & ~box).sum() <= 0.1 * members.sum()


def test_encoder_bad_depth_never_makes_nan():
    cfg = small_config()
    obs = scene()
    obs["obs", "depth"][..., :8, :] = float("nan")
    obs["obs", "depth"][..., 8:12, :] = float("inf")
    obs["obs", "depth"][..., 12:16, :] = 0.0
    td = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)(obs)
    assert torch.isfinite(td["live", "mean"]).all()
    rows = (td["live", "pixel"] % (32 * 32)) // 32
    assert not (td["live", "valid"] & (rows < 16)).any()


def test_encoder_rejects_bad_input():
    cfg = small_config()
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    obs = scene()
    obs["obs", "rgb"] = obs["obs", "rgb"].float()
    with pytest.raises(ValueError, match="rgb"):
        enc(obs)


def test_first_write_inserts_then_stays_bounded(parts):
    cfg, modules = parts
    memory = empty_memory(cfg.memory.spec(), 1)
    for t in range(4):
        td = run(modules, scene(), memory, t, cfg)
        memory = td["next", "memory"]
        live = int(memory["valid"].sum())
        assert 0 < live <= cfg.memory.capacity
        assert torch.isfinite(memory["mean"][memory["valid"]]).all()
        if t == 0:
            assert td["uma", "inserted"].item() > 0
    assert td["uma", "match"].shape == (1, 4, 512) and td["uma", "eta"].shape == (1, 512)
    assert td["uma", "z_mem"].shape == (1, 4, 16)


def test_new_object_is_inserted_and_removed_one_pruned(parts):
    cfg, modules = parts
    memory = empty_memory(cfg.memory.spec(), 1)
    first = ((-0.3, -0.3, 0.1, 0.08),)
    memory = run(modules, scene(boxes=first), memory, 0, cfg)["next", "memory"]
    ids_before = set(memory["object_id"][memory["valid"]].tolist())
    with_box = scene(boxes=first + ((0.3, 0.3, 0.2, 0.08),))
    td = run(modules, with_box, memory, 1, cfg)
    assert td["uma", "p_new"].max() > 0.5  # the box matches nothing in memory
    memory = td["next", "memory"]
    new_ids = set(memory["object_id"][memory["valid"]].tolist()) - ids_before
    assert new_ids, "the new object got no memory id"
    new_slots = torch.isin(memory["object_id"], torch.tensor(sorted(new_ids))) & memory["valid"]
    assert (memory["mean"][new_slots][:, 2] > 0.1).float().mean() > 0.8  # the new box's top, z = 0.2
    # the box disappears: with the paper's existence update its Gaussians fade and are pruned
    writer = modules[2].writer
    with torch.no_grad():
        writer.gamma.fill_(2.0)
    for t in range(2, 12):
        memory = run(modules, scene(boxes=first), memory, t, cfg)["next", "memory"]
    still = torch.isin(memory["object_id"], torch.tensor(sorted(new_ids))) & memory["valid"]
    assert still.sum() < 0.2 * new_slots.sum()


def test_visibility_aware_existence_keeps_occluded_gaussians():
    torch.manual_seed(0)
    cfg = small_config(**{"memory.visibility_aware": True})
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    modules = [enc, ReadQueries(cfg), GaussianMemory(cfg)]
    with torch.no_grad():
        modules[2].writer.gamma.fill_(2.0)
    small = ((0.0, 0.0, 0.05, 0.05),)
    memory = run(modules, scene(boxes=small), empty_memory(cfg.memory.spec(), 1), 0, cfg)["next", "memory"]
    small_ids = memory["object_id"][memory["valid"] & (memory["mean"][..., 2] > 0.03)].unique()
    # a tall wide box now covers the small one: its Gaussians are behind the observed surface
    cover = ((0.0, 0.0, 0.3, 0.12),)
    for t in range(1, 8):
        memory = run(modules, scene(boxes=cover), memory, t, cfg)["next", "memory"]
    kept = torch.isin(memory["object_id"], small_ids) & memory["valid"]
    assert kept.sum() > 0


def test_visibility_margin_decides_what_behind_the_surface_still_counts_as_seen():
    # the covered box of the test above: 25 cm behind the big box's top, so a 1 m margin counts it as seen
    torch.manual_seed(0)
    cfg = small_config(**{"memory.visibility_aware": True, "memory.visibility_margin": 1.0})
    modules = [GaussianEncoder(cfg.encoder, cfg.memory.feature_dim), ReadQueries(cfg), GaussianMemory(cfg)]
    with torch.no_grad():
        modules[2].writer.gamma.fill_(2.0)
    memory = run(modules, scene(boxes=((0.0, 0.0, 0.05, 0.05),)), empty_memory(cfg.memory.spec(), 1), 0, cfg)["next", "memory"]
    small_ids = memory["object_id"][memory["valid"] & (memory["mean"][..., 2] > 0.03)].unique()
    for t in range(1, 8):
        memory = run(modules, scene(boxes=((0.0, 0.0, 0.3, 0.12),)), memory, t, cfg)["next", "memory"]
    assert not (torch.isin(memory["object_id"], small_ids) & memory["valid"]).any()  # seen, unmatched: pruned


def test_visibility_gate_moves_no_slot_a_view_cannot_observe():
    # the covered box of the tests above: behind the big box's surface, so the gate may not move it
    etas = {}
    for gate in (False, True):
        torch.manual_seed(0)
        cfg = small_config(**{"memory.visibility_gate": gate})
        modules = [GaussianEncoder(cfg.encoder, cfg.memory.feature_dim), ReadQueries(cfg), GaussianMemory(cfg)]
        memory = run(modules, scene(boxes=((0.0, 0.0, 0.05, 0.05),)), empty_memory(cfg.memory.spec(), 1), 0, cfg)["next", "memory"]
        hidden = memory["valid"] & (memory["mean"][..., 2] > 0.03) & (memory["mean"][..., :2].abs() < 0.05).all(-1)
        etas[gate] = run(modules, scene(boxes=((0.0, 0.0, 0.3, 0.12),)), memory, 1, cfg)["uma", "eta"]
        seen = memory["valid"] & ~hidden
    assert hidden.any() and seen.any()
    assert (etas[False][hidden] > 0).all() and (etas[True][hidden] == 0).all()
    kept = etas[True] > 0  # the gate times the visibility test: either unchanged or 0
    assert torch.equal(etas[True][kept], etas[False][kept]) and kept[seen].float().mean() > 0.5


def test_cap_is_never_exceeded():
    torch.manual_seed(0)
    cfg = small_config(**{"memory.capacity": 64})
    modules = [GaussianEncoder(cfg.encoder, cfg.memory.feature_dim), ReadQueries(cfg), GaussianMemory(cfg)]
    memory = empty_memory(cfg.memory.spec(), 2)
    for t in range(6):
        x = 0.15 * (t % 3) - 0.15
        td = run(modules, scene(batch=2, boxes=((x, -x, 0.1, 0.05),)), memory, t, cfg)
        memory = td["next", "memory"]
        assert (memory["valid"].sum(-1) <= 64).all()


def test_gradients_from_z_mem_reach_eta_match_and_existence(parts):
    cfg, modules = parts
    memory = empty_memory(cfg.memory.spec(), 1)
    boxes = [((0.0, 0.0, 0.1, 0.06),), ((0.04, 0.0, 0.1, 0.06),), ((0.08, 0.0, 0.1, 0.06),)]
    for t, b in enumerate(boxes):
        td = run(modules, scene(boxes=b), memory, t, cfg)
        memory = td["next", "memory"]
    td = run(modules, scene(boxes=boxes[-1]), memory, 3, cfg)
    td["uma", "z_mem"].square().mean().backward()
    writer, uma = modules[2].writer, modules[2].uma
    grads = {
        "MLP_eta": writer.mlp_eta[0].weight.grad,
        "gamma (existence)": writer.gamma.grad,
        "MLP_ins (insertion)": writer.mlp_ins[0].weight.grad,
        "cross-attention (A_match)": uma.layers[-1].cross.q.weight.grad,
    }
    for name, g in grads.items():
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name


@pytest.mark.slow
def test_paper_sizes_run_forward_and_write_on_cpu():
    cfg = get_config("paper")
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    modules = [enc, ReadQueries(cfg), GaussianMemory(cfg)]
    memory = empty_memory(cfg.memory.spec(), 1)
    obs = scene(views=3, size=96, boxes=((0.0, 0.0, 0.1, 0.05), (0.2, 0.1, 0.05, 0.04)))
    with torch.no_grad():
        for t in range(2):
            td = run(modules, obs, memory, t, cfg)
            memory = td["next", "memory"]
    assert td["uma", "match"].shape == (1, 20, 32768)
    assert td["uma", "z_mem"].shape == (1, 64, 4096)
    assert 0 < memory["valid"].sum() <= 32768


def test_reading_only_occupied_slots_equals_reading_all(parts):
    """The forward pass attends only to slots occupied in some env of the batch; the full-memory
    computation (every slot tokenized, free ones masked) gives the same read and match."""
    from gm_rl.memory.ops import object_centroid_of_slots
    from gm_rl.modules.gaussian_tokens import pool_objects

    cfg, modules = parts
    enc, read, gmem = modules
    obs = enc(scene(batch=2))
    memory = run(modules, obs, empty_memory(cfg.memory.spec(), 2), 0, cfg)["next", "memory"]
    memory.get("valid")[1] = False  # env 1's memory empty: the batch mixes full and empty
    assert 0 < int(memory.get("valid").any(0).sum()) < cfg.memory.capacity
    td = run(modules, obs, memory, 1, cfg)
    t = torch.ones(2, dtype=torch.long)
    tokens, time_features = gmem.memory_tokens(memory, t)
    live = td.get("live")  # the object tokens, as forward builds them
    live_tokens = gmem.tokenizer(*(live.get(k) for k in ("mean", "log_scale", "quat", "opacity", "color", "feature")))
    q_obs = pool_objects(live_tokens, live.get("group"), cfg.encoder.max_objects)
    q_obs = q_obs + gmem.tokenizer.pos_encoding(td["objects", "centroid"])
    full = gmem.uma(q_obs, td["objects", "mask"], td["uma", "read_queries"], tokens, memory.get("valid"), time_features,
                    memory.get("existence"), td["objects", "centroid"], object_centroid_of_slots(memory))
    torch.testing.assert_close(td["uma", "z_mem"], full["z_mem"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(td["uma", "match"], full["match"], atol=1e-6, rtol=1e-5)
    assert td["uma", "match"][1].abs().sum() == 0


def test_tcp_relative_encoding_reads_the_offset_from_the_tcp():
    from gm_rl.modules.gaussian_tokens import GaussianTokenizer

    torch.manual_seed(0)
    cfg = small_config()
    tok = GaussianTokenizer(cfg.memory, 32)
    points = torch.tensor([[[0.1, 0.0, 0.3], [0.0, 0.0, 0.3]]])
    tcp = torch.tensor([[0.0, 0.0, 0.3]])
    assert tok.relative_encoding(points, tcp).abs().max() == 0  # zero-initialised branch
    torch.nn.init.normal_(tok.proj_rel.weight)
    enc = tok.relative_encoding(points, tcp)
    # moving points and TCP together leaves the encoding unchanged; moving the TCP alone changes it
    shift = torch.tensor([0.05, -0.02, 0.01])
    torch.testing.assert_close(tok.relative_encoding(points + shift, tcp + shift), enc, atol=1e-4, rtol=1e-4)
    assert (tok.relative_encoding(points, tcp + shift) - enc).abs().max() > 1e-2
    off = tcp.new_zeros(1, 0, 3)
    assert tok.relative_encoding(off, tcp).shape == (1, 0, 32)


def test_tcp_relative_memory_needs_the_tcp_pose(parts):
    cfg, modules = parts
    obs = scene()
    obs.get("obs").del_("proprio")
    with pytest.raises(ValueError, match="tcp_relative"):
        run(modules, obs, empty_memory(cfg.memory.spec(), 1), 0, cfg)


def test_contradicted_slots_see_through_or_another_colour_but_not_behind():
    from gm_rl.modules.memory_writer import contradicted_slots
    from scenes import down_camera

    k, c2w = down_camera(8, 8)
    # one slot per quadrant, 0.9 m from the camera; the table at 1 m is grey, one quadrant holds a red box top at 0.9 m
    mean = torch.tensor([[[-0.6, 0.6, 0.1], [0.6, 0.6, 0.1], [-0.6, -0.6, 0.1], [0.6, -0.6, 0.1], [0.6, -0.6, -0.2]]])
    color = torch.tensor([[[0.86, 0.12, 0.12]] * 4 + [[0.5, 0.5, 0.5]]])
    depth = torch.ones(1, 1, 8, 8)
    rgb = torch.full((1, 1, 8, 8, 3), 128, dtype=torch.uint8)
    depth[..., :4, :4] = float("nan")  # (-x, +y): unknown
    depth[..., 4:, 4:] = 0.9  # (+x, -y): a surface where the slots lie...
    rgb[..., 4:, 4:, :] = torch.tensor([220, 30, 30], dtype=torch.uint8)  # ...red, as the slot there
    depth[..., 4:, :4] = 0.5  # (-x, -y): something nearer hides the slot
    valid = torch.ones(1, 5, dtype=torch.bool)
    out = contradicted_slots(mean, color, valid, depth, rgb, k[None, None], c2w[None, None], margin=0.015, colour_tol=0.2)
    # NaN: nothing; (+x, +y): the table 10 cm behind it, seen through; hidden; red on red: kept;
    # the grey slot 1.2 m away, below the red surface: hidden behind it
    assert out.tolist() == [[False, True, False, False, False]]
    rgb[..., 4:, 4:, :] = 128  # the surface where the red slot lies is grey now: recoloured
    out = contradicted_slots(mean, color, valid, depth, rgb, k[None, None], c2w[None, None], margin=0.015, colour_tol=0.2)
    assert out.tolist() == [[False, True, False, True, False]]
    assert not contradicted_slots(mean, color, torch.zeros_like(valid), depth, rgb, k[None, None], c2w[None, None]).any()


def test_novel_insertion_in_the_learned_write_stops_inserting_a_held_scene():
    """``memory.insert_rule="novel"``: the learned write with the geometric novelty test for (v). The first
    view is inserted whole, a repeat of it adds little; p_new is each token's inserted share."""
    torch.manual_seed(0)
    cfg = small_config(**{"memory.insert_rule": "novel", "memory.capacity": 1024, "encoder.live_gaussians": 256,
                          "memory.novelty_radius": 0.15})
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(0)
    modules = [enc, ReadQueries(cfg), GaussianMemory(cfg)]
    memory = empty_memory(cfg.memory.spec(), 1)
    inserted = []
    for t in range(4):
        td = run(modules, scene(boxes=((0.0, 0.0, 0.05, 0.05),)), memory, t, cfg)
        memory = td["next", "memory"]
        inserted.append(int(td["uma", "inserted"]))
        p_new = td["uma", "p_new"]
        assert ((p_new >= 0) & (p_new <= 1)).all()
    assert inserted[0] == 256 and inserted[-1] < 0.2 * inserted[0]
    with pytest.raises(ValueError, match="insert_rule"):
        GaussianMemory(small_config(**{"memory.insert_rule": "oracle"}))


def test_coverage_score_is_each_tokens_held_share_and_stops_inserting_a_held_scene():
    """``memory.insert_score="coverage"``: score_j is the share of token j's live Gaussians the memory
    holds (near and alike in colour); at initialisation the learned insertion then takes in the first
    view, adds little of its repeats, and takes in a box that appears later, which it does not with the
    matched mass as the score."""
    from gm_rl.memory.ops import token_coverage
    from tensordict import TensorDict

    spec = small_config().memory.spec()
    mem = empty_memory(spec.__class__(capacity=3, feature_dim=spec.feature_dim), 1)
    mem["valid"][:] = torch.tensor([[True, True, False]])
    mem["mean"] = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.2, 0.0, 0.0]]])
    mem["color"] = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]])
    # token 0: two held red Gaussians and one far; token 1: green where a red one is held (not alike);
    # token 2: where only a free slot lies; the last Gaussian is invalid and counts for nothing
    live = TensorDict({
        "mean": torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [0.3, 0, 0], [0.0, 0.01, 0], [0.2, 0, 0], [0.0, 0, 0]]]),
        "color": torch.tensor([[[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0], [1.0, 0, 0]]]),
        "valid": torch.tensor([[True, True, True, True, True, False]]),
        "group": torch.tensor([[0, 0, 0, 1, 2, 1]]),
    }, batch_size=[1])
    c = token_coverage(live, mem, 4, radius=0.03, colour_tol=0.2)
    assert c[0].tolist() == pytest.approx([2 / 3, 0.0, 0.0, 0.0])

    def inserts(score):
        """Gaussians inserted per step: one box for two steps, then a second, green box beside it too."""
        torch.manual_seed(0)
        cfg = small_config(**{"memory.insert_score": score, "memory.capacity": 1024, "encoder.live_gaussians": 256,
                              "memory.novelty_radius": 0.15})
        enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
        enc.generator = torch.Generator().manual_seed(0)
        modules = [enc, ReadQueries(cfg), GaussianMemory(cfg)]
        memory, out = empty_memory(cfg.memory.spec(), 1), []
        one, two = ((0.0, 0.0, 0.05, 0.05),), ((0.0, 0.0, 0.05, 0.05), (0.12, 0.0, 0.08, 0.06))
        for t, boxes in enumerate((one, one, two, two)):
            td = run(modules, scene(boxes=boxes, colors=((220, 30, 30), (30, 200, 30))), memory, t, cfg)
            memory = td["next", "memory"]
            out.append(int(td["uma", "inserted"]))
        return out

    coverage, mass = inserts("coverage"), inserts("mass")
    assert coverage[0] > 200 and coverage[1] < 0.2 * coverage[0]  # a repeat adds little
    # the new box (8 of the 256 Gaussians) goes in; with the matched mass as the score (~1) it does not
    assert coverage[2] >= 6 and coverage[2] > coverage[1] and mass[2] < coverage[2]
    assert coverage[3] < coverage[2]
    with pytest.raises(ValueError, match="insert_score"):
        GaussianMemory(small_config(**{"memory.insert_score": "oracle"}))


def test_geometric_write_inserts_only_what_is_new_and_keeps_a_hidden_box():
    """``memory.write_rule="geometric"``: no learned write. A static scene stops being inserted once
    held; a box lifted away is carved (the table is seen where it was); a box covered by a taller one
    keeps its Gaussians, since the cover is in front of them."""
    torch.manual_seed(0)
    # a pixel of these 32 x 32 views spans 6 cm of table: novelty looks 2.5 pixels around
    cfg = small_config(**{"memory.write_rule": "geometric", "memory.capacity": 1024, "encoder.live_gaussians": 256,
                          "memory.novelty_radius": 0.15})
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(0)
    modules = [enc, ReadQueries(cfg), GaussianMemory(cfg)]
    small = ((0.0, 0.0, 0.05, 0.05),)
    memory = empty_memory(cfg.memory.spec(), 1)
    inserted = []
    for t in range(6):
        td = run(modules, scene(boxes=small), memory, t, cfg)
        memory = td["next", "memory"]
        inserted.append(int(td["uma", "inserted"]))
        assert (td["uma", "eta"] == 0).all()
    assert inserted[0] == 256 and inserted[-1] < 0.2 * inserted[0]  # the scene is held: little is new
    red = memory["valid"] & (memory["color"][..., 1] < 0.3)
    assert red.any() and (memory["mean"][red][:, 2] - 0.05).abs().max() < 0.021
    # covered by a tall wide box: the small box's Gaussians lie behind the observed surface and stay
    hidden = memory
    for t in range(6, 10):
        hidden = run(modules, scene(boxes=((0.0, 0.0, 0.3, 0.12),), colors=((30, 30, 220),)), hidden, t, cfg)["next", "memory"]
    kept = hidden["valid"] & (hidden["color"][..., 1] < 0.3) & (hidden["color"][..., 0] > 0.6)
    assert kept.sum() == red.sum()
    # lifted away: the grey table is seen where it was, and its Gaussians are pruned within 2 writes
    gone = memory
    for t in range(6, 8):
        gone = run(modules, scene(boxes=()), gone, t, cfg)["next", "memory"]
    assert not (gone["valid"] & (gone["color"][..., 1] < 0.3)).any()

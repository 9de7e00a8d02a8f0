"""Property-based tests (hypothesis) of the memory ops, the encoder and one full write on random
small inputs with NaN/inf sprinkled in: the live count never exceeds the capacity (or the cap),
no memory tensor ever holds NaN/inf, and shapes are preserved.

Tensors are drawn from a torch generator seeded by hypothesis (shrinking then shrinks the seed and
the sizes); examples are few and small so the file stays within seconds on 2 shared cores.
"""
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from gm_rl.memory import MemorySpec, cap, check_memory, empty_memory, insert, prune, update_existence, update_positions
from gm_rl.modules.gaussian_encoder import MAX_DEPTH, GaussianEncoder
from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
from scenes import scene
from test_memory_modules import run, small_config

# database=None: no .hypothesis/ folder in the repository; failures print their reproducing seed
FAST = settings(max_examples=25, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=8, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
SPECIALS = torch.tensor([float("nan"), float("inf"), -float("inf")])


def sprinkle(x: torch.Tensor, frac: float, g: torch.Generator) -> torch.Tensor:
    """``x`` with a fraction ``frac`` of its entries replaced by NaN / +inf / -inf."""
    hit = torch.rand(x.shape, generator=g) < frac
    pick = SPECIALS[torch.randint(0, 3, x.shape, generator=g)]
    return torch.where(hit, pick, x)


def random_new(b, m, f, frac, g):
    """M random new Gaussians [b, m] (NaN/inf sprinkled over every float attribute)."""
    td = TensorDict(
        mean=torch.randn(b, m, 3, generator=g), log_scale=torch.randn(b, m, 3, generator=g) - 4,
        quat=torch.randn(b, m, 4, generator=g), opacity=torch.rand(b, m, 1, generator=g),
        color=torch.rand(b, m, 3, generator=g), feature=torch.randn(b, m, f, generator=g),
        existence=torch.rand(b, m, generator=g),
        object_id=torch.randint(0, 4, (b, m), generator=g), mask=torch.rand(b, m, generator=g) < 0.7, batch_size=[b],
    )
    for key in ("mean", "log_scale", "quat", "opacity", "color", "feature", "existence"):
        td[key] = sprinkle(td[key], frac, g)
    return td


def assert_memory_ok(memory, spec, batch, limit=None):
    """Shapes and dtypes of ``spec``, all floats finite (free slots too), count <= limit."""
    check_memory(memory, spec)  # shapes, dtypes, no NaN/inf in valid slots, existence in [0, 1]
    for key, x in memory.items(True, True):
        if x.is_floating_point():
            assert torch.isfinite(x).all(), key
    assert tuple(memory.batch_size) == (batch,)
    assert (memory["valid"].sum(-1) <= (spec.capacity if limit is None else limit)).all()


sizes = dict(
    seed=st.integers(0, 2**31 - 1), b=st.integers(1, 2), n=st.integers(1, 12), m=st.integers(0, 16),
    f=st.integers(0, 3), frac=st.sampled_from([0.0, 0.05, 0.3, 1.0]),
)


def filled_memory(spec, b, g, steps=2, frac=0.0):
    memory = empty_memory(spec, b)
    for t in range(steps):
        memory, _ = insert(memory, random_new(b, 5, spec.feature_dim, frac, g), t, 0)
    return memory


@FAST
@given(**sizes, max_live=st.one_of(st.none(), st.integers(0, 14)))
def test_insert_never_exceeds_capacity_and_skips_non_finite(seed, b, n, m, f, frac, max_live):
    g = torch.Generator().manual_seed(seed)
    spec = MemorySpec(capacity=n, feature_dim=f)
    memory = filled_memory(spec, b, g)
    new = random_new(b, m, f, frac, g)
    out, num, source = insert(memory, new, 3, 1, max_live=max_live, return_index=True)
    limit = n if max_live is None else min(max_live, n)
    assert_memory_ok(out, spec, b, max(limit, 0))
    finite_masked = new["mask"].clone()
    for key in ("mean", "log_scale", "quat", "opacity", "color", "feature", "existence"):
        x = new[key]
        finite_masked &= torch.isfinite(x.flatten(2)).all(-1) if x.dim() > 2 else torch.isfinite(x)
    assert (num <= finite_masked.sum(-1)).all() and (num == (source >= 0).sum(-1)).all()
    written = source >= 0
    if m:
        assert finite_masked.gather(1, source.clamp(min=0))[written].all(), "a non-finite or unmasked Gaussian was inserted"
    if max_live is None:  # free slots are used before anything is replaced
        expected = torch.minimum(finite_masked.sum(-1), torch.full((b,), n))
        assert (num == expected).all()


@FAST
@given(**sizes)
def test_update_positions_with_non_finite_steps_keeps_the_memory_finite(seed, b, n, m, f, frac):
    g = torch.Generator().manual_seed(seed)
    spec = MemorySpec(capacity=n, feature_dim=f)
    memory = filled_memory(spec, b, g)
    disp = sprinkle(torch.randn(b, n, 3, generator=g), frac, g)
    eta = sprinkle(torch.rand(b, n, generator=g), frac, g)
    out = update_positions(memory, disp, eta, 5)
    assert_memory_ok(out, spec, b)
    assert torch.equal(out["valid"], memory["valid"])
    free = ~memory["valid"]
    assert torch.equal(out["mean"][free], memory["mean"][free])
    ok = memory["valid"] & torch.isfinite(eta.unsqueeze(-1) * disp).all(-1)
    torch.testing.assert_close(out["mean"][ok], (memory["mean"] + eta.unsqueeze(-1) * disp)[ok])
    assert torch.equal(out["mean"][memory["valid"] & ~ok], memory["mean"][memory["valid"] & ~ok])


@FAST
@given(**sizes, gamma=st.one_of(st.floats(-3, 3), st.just(float("nan"))), visible=st.booleans(),
       threshold=st.floats(0.0, 0.9))
def test_existence_update_then_prune_leaves_only_finite_slots_above_threshold(seed, b, n, m, f, frac, gamma, visible, threshold):
    g = torch.Generator().manual_seed(seed)
    spec = MemorySpec(capacity=n, feature_dim=f)
    memory = filled_memory(spec, b, g)
    w = sprinkle(torch.rand(b, n, generator=g) * 3 - 0.5, frac, g)  # includes negative evidence
    vis = torch.rand(b, n, generator=g) < 0.5 if visible else None
    e = update_existence(memory["existence"], w, gamma, visibility_mask=vis, valid=memory["valid"])
    assert e.shape == (b, n) and torch.isfinite(e).all() and ((e >= 0) & (e <= 1)).all()
    memory = memory.clone()
    memory["existence"] = e
    corrupt = sprinkle(memory["mean"], frac / 4, g)  # a corrupted memory: prune frees those slots
    memory["mean"] = torch.where(memory["valid"].unsqueeze(-1), corrupt, memory["mean"])
    out, pruned = prune(memory, threshold)
    assert_memory_ok(out, spec, b)
    assert (out["existence"][out["valid"]] >= threshold).all()
    assert (pruned == memory["valid"].sum(-1) - out["valid"].sum(-1)).all()


@FAST
@given(**sizes, max_live=st.integers(0, 14))
def test_cap_keeps_at_most_max_live_of_highest_existence(seed, b, n, m, f, frac, max_live):
    g = torch.Generator().manual_seed(seed)
    spec = MemorySpec(capacity=n, feature_dim=f)
    memory = filled_memory(spec, b, g, steps=3)
    out, dropped = cap(memory, max_live)
    assert_memory_ok(out, spec, b, max_live)
    assert (out["valid"].sum(-1) == torch.clamp(memory["valid"].sum(-1), max=max_live)).all()
    assert (dropped == memory["valid"].sum(-1) - out["valid"].sum(-1)).all()
    for i in range(b):
        kept, gone = memory["existence"][i][out["valid"][i]], memory["existence"][i][memory["valid"][i] & ~out["valid"][i]]
        if kept.numel() and gone.numel():
            assert kept.min() >= gone.max()


def random_scene(seed, views, h, w, frac, ids):
    """A random RGB-D frame [1] of ``views`` x h x w: depth in (0, 2) m with no-hit / NaN values
    sprinkled in, random segment ids drawn from ``ids`` (negative and huge ones included)."""
    g = torch.Generator().manual_seed(seed)
    base = scene(views=views, size=8)["obs"]
    depth = torch.rand(1, views, h, w, generator=g) * 2
    bad = torch.rand(depth.shape, generator=g) < frac
    specials = torch.tensor([float("nan"), float("inf"), 0.0, -1.0, MAX_DEPTH + 1])
    depth = torch.where(bad, specials[torch.randint(0, 5, depth.shape, generator=g)], depth)
    k = base["intrinsics"].clone()
    k[..., 0, :] *= w / 8
    k[..., 1, :] *= h / 8
    seg = torch.tensor(ids)[torch.randint(0, len(ids), (1, views, h, w), generator=g)]
    obs = dict(rgb=torch.randint(0, 256, (1, views, h, w, 3), generator=g, dtype=torch.uint8), depth=depth,
               segmentation=seg, intrinsics=k, cam2world=base["cam2world"], proprio=base["proprio"])
    return TensorDict({"obs": obs}, [1]), bad | ~((depth > 0) & (depth < MAX_DEPTH))


frames = dict(
    seed=st.integers(0, 2**31 - 1), views=st.integers(1, 3), h=st.integers(1, 12), w=st.integers(1, 12),
    frac=st.sampled_from([0.0, 0.2, 0.9, 1.0]),
    ids=st.lists(st.sampled_from([0, 1, 2, 3, 7, 40, -1, -5, 10**12]), min_size=1, max_size=6),
)


@FAST
@given(**frames, m=st.integers(1, 40), n_o=st.integers(1, 5), grouping=st.sampled_from(["segmentation", "cluster"]))
def test_encoder_on_random_frames(seed, views, h, w, frac, ids, m, n_o, grouping):
    cfg = small_config(**{"encoder.live_gaussians": m, "encoder.max_objects": n_o, "encoder.grouping": grouping})
    obs, bad = random_scene(seed, views, h, w, frac, ids)
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(seed)
    td = enc(obs)
    live, objects = td["live"], td["objects"]
    for key, trailing in (("mean", 3), ("log_scale", 3), ("quat", 4), ("opacity", 1), ("color", 3), ("feature", 16)):
        assert live[key].shape == (1, m, trailing) and torch.isfinite(live[key]).all(), key
    assert objects["centroid"].shape == (1, n_o, 3) and torch.isfinite(objects["centroid"]).all()
    sampled_bad = bad.reshape(1, -1).gather(1, live["pixel"])
    assert not (live["valid"] & sampled_bad).any()
    group = live["group"]
    assert ((group >= -1) & (group < n_o)).all() and (group[~live["valid"]] == -1).all()
    assert torch.equal(objects["mask"], objects["count"] > 0) and objects["mask"].sum() <= n_o
    assert objects["count"].sum() == (group >= 0).sum()


@SLOW
@given(**frames, capacity=st.integers(1, 96), m=st.integers(1, 48), steps=st.integers(1, 3))
def test_writes_on_random_frames_stay_finite_and_within_capacity(seed, views, h, w, frac, ids, capacity, m, steps):
    torch.manual_seed(seed % 1000)
    cfg = small_config(**{"memory.capacity": capacity, "encoder.live_gaussians": m})
    modules = [GaussianEncoder(cfg.encoder, cfg.memory.feature_dim), ReadQueries(cfg), GaussianMemory(cfg)]
    modules[0].generator = torch.Generator().manual_seed(seed)
    memory = empty_memory(cfg.memory.spec(), 1)
    with torch.no_grad():
        for t in range(steps):
            obs, _ = random_scene(seed + t, views, h, w, frac, ids)
            td = run(modules, obs, memory, t, cfg)
            memory = td["next", "memory"]
            assert_memory_ok(memory, cfg.memory.spec(), 1)
            for key in ("z_mem", "match", "eta", "p_new"):
                assert torch.isfinite(td["uma", key]).all(), key

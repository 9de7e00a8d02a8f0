"""Every memory variant of the paper's ablation table is one config switch (``gm_rl.config`` lists the
rows): each builds with ``make_policy``, runs a step on a synthetic scene, trains with ``SequenceBC``
(sequence mode and single steps), and changes what it claims to change. The last test runs the 2D
token memory in a real ``GM-HiddenBin-v1`` env."""
import math

import pytest
import torch
from tensordict import NonTensorStack
from torchrl.data import Composite, Unbounded

from gm_rl.bc import SequenceBC, cache_episode, collate, sample_steps
from gm_rl.config import get_config
from gm_rl.memory import empty_memory
from gm_rl.modules.decoupled_memory_attention import DecoupledMemoryAttention
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries
from gm_rl.modules.memory_writer import MemoryWriter, object_sizes_of_slots
from gm_rl.modules.target_head import TargetPointer
from gm_rl.modules.text_encoder import TextEncoder
from gm_rl.modules.token_memory import TokenMemory
from gm_rl.modules.uma import UnifiedMemoryAttention
from gm_rl.modules.visual_tokenizer import VisualTokenizer
from gm_rl.policy import find_module, make_policy
from scenes import scene

VARIANTS = {
    "evidence_eta": {"memory.eta_mode": "evidence"},
    "no_soft_existence": {"memory.soft_existence": False},
    "decoupled": {"uma.readout": "decoupled"},
    "token2d_fifo": {"policy.memory_type": "token2d"},
    "token2d_merge": {"policy.memory_type": "token2d", "memory.token_consolidation": "merge"},
    "fixed_eta": {"memory.fixed_eta": 0.3},
}


def policy_config(**overrides):
    return get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128, "policy.horizon": 4,
                                         "memory.token_bank": 16, **overrides})


def memory_module(policy):
    for module in policy.module:
        if isinstance(module, (GaussianMemory, TokenMemory)):
            return module
    raise KeyError("no memory module")


def rollout_step(policy, b=1, size=16, boxes=((0.0, 0.0, 0.1, 0.08),), t=0, memory=None):
    """A rollout tensordict [b] as the env gives it: a synthetic scene plus the policy's state."""
    td = scene(batch=b, views=2, size=size, boxes=boxes)
    td.set(("obs", "proprio"), torch.randn(b, 25))
    td.set(("task", "instruction"), NonTensorStack(*["touch the red box"] * b))
    td.set(("policy", "subtask"), torch.zeros(b, 1, dtype=torch.int64))
    td.set(("policy", "completed"), torch.zeros(b, 1, dtype=torch.bool))
    td.set("step_count", torch.full((b, 1), t, dtype=torch.int64))
    td.set("memory", memory_module(policy).initial_state(b) if memory is None else memory)
    return td


def synthetic_episode(steps=3, size=16):
    """A [T] demo episode: a red box sliding along x under two down-looking cameras."""
    frames = []
    for t in range(steps):
        x = -0.1 + 0.04 * t
        td = scene(batch=1, views=2, size=size, boxes=((x, 0.0, 0.1, 0.08),))[0]
        td.set(("privileged", "segmentation"), td.get(("obs", "segmentation")).clone())
        td.set(("privileged", "object_pose"), torch.tensor([[x, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]]))
        td.set(("obs", "proprio"), torch.randn(25))
        td.set(("task", "subtask"), torch.tensor([int(t >= 1)]))
        td.set(("task", "subtask_done"), torch.tensor([t == 1]))
        td.set("action", torch.rand(7) * 2 - 1)
        frames.append(td)
    ep = torch.stack(frames)
    ep.set(("task", "instruction"), NonTensorStack(*["push the red box"] * steps))
    return ep


def cached(policy):
    try:
        encoder = find_module(policy, GaussianEncoder)
        encoder.generator = torch.Generator().manual_seed(0)
    except KeyError:  # token2d: no Gaussians, no encoder
        encoder = None
    return cache_episode(synthetic_episode(), encoder, find_module(policy, TextEncoder), policy.config.policy.horizon)


# ---------------------------------------------------------------------------------------------
# every variant: a forward step and both BC steps
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_runs_a_step_and_trains(name):
    torch.manual_seed(0)
    cfg = policy_config(**VARIANTS[name])
    policy = make_policy(cfg)
    with torch.no_grad():
        out = policy(rollout_step(policy))
    assert out["action"].shape == (1, 7) and torch.isfinite(out["action"]).all()
    assert out["uma", "z_mem"].shape == (1, cfg.uma.num_read, cfg.uma.llm_dim) and torch.isfinite(out["uma", "z_mem"]).all()
    assert out["next", "memory", "valid"].any()  # the write landed

    episode = cached(policy)
    trainer = SequenceBC(policy, torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=1e-3), tbptt=2)
    before = {k: v.detach().clone() for k, v in memory_module(policy).named_parameters()}
    losses = trainer.step(collate([episode, episode]))
    assert all(math.isfinite(v) for v in losses.values()), losses
    single = trainer.single_step(sample_steps([episode], [0], 2, torch.Generator().manual_seed(0)))
    assert all(math.isfinite(v) for v in single.values()), single
    if cfg.policy.memory_type == "token2d":  # the Gaussian-label losses are not computed for a token bank
        assert losses["update"] == losses["temporal"] == 0.0
    else:
        assert losses["update"] > 0
    after = dict(memory_module(policy).named_parameters())
    if name == "evidence_eta":  # L_action reached the evidence gate through the memory threaded in time
        assert not torch.equal(before["writer.eta_a"], after["writer.eta_a"])
    if name == "decoupled":  # both stacks train
        assert not torch.equal(before["uma.match_layers.0.cross.q.weight"], after["uma.match_layers.0.cross.q.weight"])
        assert not torch.equal(before["uma.read_layers.0.cross.q.weight"], after["uma.read_layers.0.cross.q.weight"])


# ---------------------------------------------------------------------------------------------
# each variant changes what it claims
# ---------------------------------------------------------------------------------------------


def memory_parts(**overrides):
    """Encoder, read queries and GaussianMemory of a small config (as tests/test_memory_modules.py)."""
    torch.manual_seed(2)
    cfg = get_config("tiny").replace(**{
        "memory.capacity": 512, "encoder.live_gaussians": 128, "encoder.max_objects": 4, "uma.dim": 32,
        "uma.layers": 2, "uma.num_read": 4, "uma.llm_dim": 16, "uma.text_dim": 8, **overrides,
    })
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(0)
    return cfg, [enc, ReadQueries(cfg), GaussianMemory(cfg)]


def run(cfg, modules, obs, memory, t):
    b = obs.batch_size[0]
    td = obs.clone()
    td.set("memory", memory)
    td.set("step_count", torch.full((b, 1), t))
    td.set(("task", "subtask"), torch.zeros(b, 1, dtype=torch.int64))
    td.set(("task", "text_embedding"), torch.ones(b, cfg.uma.text_dim))
    for m in modules:
        td = m(td)
    return td


def test_evidence_eta_depends_only_on_the_evidence():
    cfg, modules = memory_parts(**{"memory.eta_mode": "evidence"})
    writer = modules[2].writer
    w = torch.rand(2, 5)
    h1, h2 = torch.randn(2, 5, 32), torch.randn(2, 5, 32)
    t1, t2 = torch.randn(2, 5, 16), torch.randn(2, 5, 16)
    torch.testing.assert_close(writer.gate(h1, w, t1), writer.gate(h2, w, t2))  # not h~, not PE_T
    mlp = MemoryWriter(cfg.memory.__class__(), 32, 16, 8)
    assert not torch.allclose(mlp.gate(h1, w, t1), mlp.gate(h2, w, t2))  # the MLP gate reads them
    # in the module: eta_k = sigma(a log(w_k * |object of k| + eps) + b) on live slots
    memory = run(cfg, modules, scene(), empty_memory(cfg.memory.spec(), 1), 0)["next", "memory"]
    td = run(cfg, modules, scene(boxes=((0.02, 0.0, 0.1, 0.08),)), memory, 1)
    evidence = td["uma", "match"].sum(1) * object_sizes_of_slots(memory)
    expected = torch.sigmoid(writer.eta_a * torch.log(evidence + 1e-6) + writer.eta_b) * memory["valid"]
    torch.testing.assert_close(td["uma", "eta"], expected)
    assert td["uma", "eta"][memory["valid"]].std() > 0  # matched and unmatched slots differ


def test_without_soft_existence_existence_stays_and_nothing_is_pruned():
    first = ((-0.3, -0.3, 0.1, 0.08),)
    results = {}
    for soft in (True, False):
        cfg, modules = memory_parts(**{"memory.soft_existence": soft})
        with torch.no_grad():
            modules[2].writer.gamma.fill_(2.0)  # a strong decay, so the contrast is clear
        memory = run(cfg, modules, scene(boxes=first), empty_memory(cfg.memory.spec(), 1), 0)["next", "memory"]
        td = run(cfg, modules, scene(boxes=()), memory, 1)  # the box is gone: its Gaussians match nothing
        new = td["next", "memory"]
        results[soft] = (memory, new, td)
        # the read stream: log(e) shapes attention only with soft existence
        faded = memory.clone()
        faded.set("existence", torch.where(memory["valid"], torch.full_like(memory["existence"], 0.2), memory["existence"]))
        z = []
        for m in (memory, faded):
            modules[0].generator = torch.Generator().manual_seed(5)  # the same live Gaussians both times
            with torch.no_grad():
                z.append(run(cfg, modules, scene(boxes=first), m, 1)["uma", "z_mem"])
        assert torch.allclose(z[0], z[1]) != soft
    memory, new, td = results[False]
    assert td["uma", "pruned"].item() == 0
    assert new["valid"][memory["valid"]].all()
    torch.testing.assert_close(new["existence"][memory["valid"]], memory["existence"][memory["valid"]])
    memory, new, td = results[True]  # the paper's update decays (and here prunes) the unmatched box
    lost = td["uma", "pruned"].item() > 0
    changed = not torch.allclose(new["existence"][memory["valid"] & new["valid"]], memory["existence"][memory["valid"] & new["valid"]])
    assert lost or changed


def attention_args(seed=0, n_o=3, k=4, n=6, d=32, time_dim=16):
    g = torch.Generator().manual_seed(seed)
    return dict(q_obs=torch.randn(1, n_o, d, generator=g), obs_mask=torch.ones(1, n_o, dtype=torch.bool),
                q_read=torch.randn(1, k, d, generator=g), mem_tokens=torch.randn(1, n, d, generator=g),
                mem_valid=torch.ones(1, n, dtype=torch.bool), time_features=torch.randn(1, n, time_dim, generator=g),
                existence=torch.full((1, n), 0.9), obs_centroid=torch.rand(1, n_o, 3, generator=g) * 0.1,
                mem_centroid=torch.rand(1, n, 3, generator=g) * 0.1)


def test_without_soft_existence_the_attention_ignores_existence():
    torch.manual_seed(0)
    base = attention_args()
    faded = {**base, "existence": torch.tensor([[0.9, 0.1, 0.5, 0.9, 0.01, 0.3]])}
    for cls in (UnifiedMemoryAttention, DecoupledMemoryAttention):
        off = cls(32, 4, 2, 2, 16, 16, 0.1, existence_bias=False).eval()
        on = cls(32, 4, 2, 2, 16, 16, 0.1, existence_bias=True).eval()
        with torch.no_grad():
            torch.testing.assert_close(off(**base)["z_mem"], off(**faded)["z_mem"])
            torch.testing.assert_close(off(**base)["match"], off(**faded)["match"])
            assert not torch.allclose(on(**base)["z_mem"], on(**faded)["z_mem"])


def test_decoupled_streams_do_not_see_each_other_and_unified_ones_do():
    torch.manual_seed(0)
    base, other = attention_args(0), attention_args(1)
    other_obs = {**base, "q_obs": other["q_obs"]}
    other_read = {**base, "q_read": other["q_read"]}
    assert not torch.allclose(base["q_obs"], other["q_obs"]) and not torch.allclose(base["q_read"], other["q_read"])
    decoupled = DecoupledMemoryAttention(32, 4, 2, 2, 16, 16, 0.1).eval()
    unified = UnifiedMemoryAttention(32, 4, 2, 2, 16, 16, 0.1).eval()
    with torch.no_grad():
        a, b, c = (decoupled(**x) for x in (base, other_obs, other_read))
        torch.testing.assert_close(a["z_mem"], b["z_mem"])  # the readout never sees the observation
        torch.testing.assert_close(a["match"], c["match"])  # the matching never sees the read queries
        assert a["match"].shape == (1, 3, 6) and torch.isfinite(a["match"]).all()
        u = [unified(**x) for x in (base, other_obs, other_read)]
        assert not torch.allclose(u[0]["z_mem"], u[1]["z_mem"]) and not torch.allclose(u[0]["match"], u[2]["match"])
        # a frame without object tokens: finite, nothing matched
        empty = decoupled(**{**base, "obs_mask": torch.zeros(1, 3, dtype=torch.bool)})
        assert torch.isfinite(empty["z_mem"]).all() and torch.isfinite(empty["q_obs"]).all() and (empty["match"] == 0).all()


def attention_parameters(preset: str) -> tuple:
    """(unified, decoupled) parameter counts of the memory attention at a preset's sizes."""
    cfg = get_config(preset)
    u, m = cfg.uma, cfg.memory
    args = (u.dim, u.heads, u.layers, u.ffn_mult, 2 * m.time_bands, u.llm_dim, m.match_sigma)
    with torch.device("meta"):  # the paper's sizes would allocate ~200 MB otherwise
        return tuple(sum(p.numel() for p in cls(*args).parameters())
                     for cls in (UnifiedMemoryAttention, DecoupledMemoryAttention))


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_decoupled_parameter_count_matches_unified(preset):
    unified, decoupled = attention_parameters(preset)
    assert abs(decoupled / unified - 1.0) < 0.10, (unified, decoupled)
    if preset == "tiny":  # and the module GaussianMemory builds is that one
        cfg, modules = memory_parts(**{"uma.readout": "decoupled"})
        assert isinstance(modules[2].uma, DecoupledMemoryAttention)


def test_fixed_eta_is_constant_on_live_slots():
    cfg, modules = memory_parts(**{"memory.fixed_eta": 0.3, "memory.eta_mode": "evidence"})  # fixed overrides the mode
    memory = run(cfg, modules, scene(), empty_memory(cfg.memory.spec(), 1), 0)["next", "memory"]
    td = run(cfg, modules, scene(boxes=((0.03, 0.0, 0.1, 0.08),)), memory, 1)
    eta = td["uma", "eta"]
    torch.testing.assert_close(eta[memory["valid"]], torch.full_like(eta[memory["valid"]], 0.3))
    assert (eta[~memory["valid"]] == 0).all()


def test_token2d_policy_without_the_pointer_has_no_gaussians_and_tokenizes_before_its_memory():
    policy = make_policy(policy_config(**VARIANTS["token2d_fifo"], **{"policy.target_head": "mlp"}))
    kinds = [type(m) for m in policy.module]
    assert GaussianEncoder not in kinds and GaussianMemory not in kinds and TargetPointer not in kinds
    assert kinds.index(VisualTokenizer) < kinds.index(TokenMemory)
    assert not [k for k in policy.in_keys if (k[0] if isinstance(k, tuple) else k) in ("privileged", "live")]
    with torch.no_grad():
        td = policy(rollout_step(policy))
        second = policy(rollout_step(policy, t=1, memory=td["next", "memory"]))
    tokens_per_step = 2 * policy.config.policy.visual_grid ** 2  # 2 views x grid^2
    assert td["uma", "memory_size"].item() == tokens_per_step
    assert second["uma", "memory_size"].item() == 2 * tokens_per_step


def test_token2d_policy_with_the_pointer_perceives_gaussians_whose_objects_read_the_bank():
    policy = make_policy(policy_config(**VARIANTS["token2d_fifo"]))  # target_head="pointer", the default
    kinds = [type(m) for m in policy.module]
    assert kinds[0] is GaussianEncoder and GaussianMemory not in kinds
    assert kinds.index(VisualTokenizer) < kinds.index(TokenMemory) < kinds.index(TargetPointer)
    assert ("uma", "q_obs") in memory_module(policy).out_keys
    with torch.no_grad():
        first = policy(rollout_step(policy))
        td = rollout_step(policy, t=1, memory=first["next", "memory"])
        second = policy(td.clone())
        empty = policy(rollout_step(policy, t=1))  # the same frame, nothing in the bank
    n_o = policy.config.encoder.max_objects
    assert second["uma", "q_obs"].shape == (1, n_o, policy.config.uma.dim)
    assert second["uma", "memory_size"].item() == 2 * 2 * policy.config.policy.visual_grid ** 2
    assert not torch.allclose(second["uma", "q_obs"], empty["uma", "q_obs"])  # the objects read what the bank holds
    assert torch.isfinite(second["policy", "target_offset"]).all()
    for switch in ("pointer_goal_memory", "pointer_ghosts"):  # the pointer's cues that read the 3D memory itself
        with pytest.raises(ValueError, match=f"policy.{switch}=False"):
            make_policy(policy_config(**VARIANTS["token2d_fifo"], **{f"policy.{switch}": True,
                                                                   "memory.ghost_capacity": 4}))


def test_bad_variant_values_name_the_field():
    for field, value, name in [("memory.eta_mode", "learned", "MemoryConfig.eta_mode"),
                               ("uma.readout", "qformer", "UMAConfig.readout"),
                               ("policy.memory_type", "3d", "PolicyConfig.memory_type"),
                               ("memory.token_consolidation", "lru", "MemoryConfig.token_consolidation")]:
        with pytest.raises(ValueError, match=rf"{name} must be one of"):
            make_policy(policy_config(**{field: value}))
    with pytest.raises(ValueError, match="UMAConfig.layers must be >= 2"):
        GaussianMemory(policy_config(**{"uma.readout": "decoupled", "uma.layers": 1}))
    # a token2d policy refuses an env that carries the Gaussian memory (built from config.memory alone)
    spec = Composite(obs=Composite(proprio=Unbounded(shape=(25,))), memory=Composite(mean=Unbounded(shape=(4, 3))))
    env = type("Env", (), {"observation_spec": spec})()
    with pytest.raises(KeyError, match="whole Config"):
        make_policy(policy_config(**VARIANTS["token2d_fifo"]), env)


# ---------------------------------------------------------------------------------------------
# the real simulator
# ---------------------------------------------------------------------------------------------


@pytest.mark.sim
@pytest.mark.slow  # ~40 s on a shared 2-core machine, most of it the renderer's start
def test_token2d_rollout_in_hidden_bin():
    from torchrl.modules.utils import get_primers_from_module

    from gm_rl.envs import make_env

    torch.manual_seed(0)
    cfg = policy_config(**VARIANTS["token2d_merge"])
    env = make_env("GM-HiddenBin-v1", cameras="two_view", image_size=32, seed=0, memory=cfg,
                   num_subtasks=2, max_episode_steps=10)
    try:
        policy = make_policy(cfg, env).eval()
        assert ("memory", "token") in get_primers_from_module(policy).primers.keys(True, True)
        with torch.no_grad():
            r = env.rollout(3, policy, break_when_any_done=False)
    finally:
        env.close()
    sizes = r["next", "memory", "valid"].sum(-1)[0].tolist()
    assert sizes == [8, 16, 16]  # 8 tokens a step (2 views x 2 x 2) into 16 entries, then merged
    torch.testing.assert_close(r["memory", "token"][0, 1:], r["next", "memory", "token"][0, :-1])  # carried by step_mdp
    assert torch.isfinite(r["action"]).all() and torch.isfinite(r["next", "memory", "token"]).all()

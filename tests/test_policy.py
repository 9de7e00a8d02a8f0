"""The policy's modules, its losses and sequence-mode BC on small synthetic scenes (no simulator)."""
import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from gm_rl.bc import SequenceBC, action_chunks, cache_episode, collate, sample_steps, stale_subtask_steps
from gm_rl.config import as_dict, config_from_dict, get_config
from gm_rl.losses import moved_bodies, static_bodies, temporal_loss, update_loss
from gm_rl.memory.state import empty_memory
from gm_rl.modules.action_head import CompletionHead, DiffusionActionHead
from gm_rl.modules.backbone import Backbone, CausalTransformer
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.memory_commit import MemoryCommit, write_due
from gm_rl.modules.proprio_encoder import ProprioEncoder
from gm_rl.modules.text_encoder import TextEncoder
from gm_rl.modules.visual_tokenizer import VisualTokenizer
from gm_rl.policy import find_module, make_policy
from scenes import scene


@pytest.fixture(scope="module")
def cfg():
    return get_config("tiny").replace(**{"memory.capacity": 256, "encoder.live_gaussians": 128, "policy.horizon": 4})


def synthetic_episode(steps=6, size=24):
    """A [T] demo episode: a red box sliding along x under two down-looking cameras."""
    frames = []
    for t in range(steps):
        x = -0.1 + 0.04 * t
        td = scene(batch=1, views=2, size=size, boxes=((x, 0.0, 0.1, 0.08),))[0]
        pose = torch.tensor([[x, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]])
        td.set(("privileged", "segmentation"), td.get(("obs", "segmentation")).clone())
        td.set(("privileged", "object_pose"), pose)
        td.set(("obs", "proprio"), torch.randn(25))
        td.set(("task", "subtask"), torch.tensor([int(t >= steps // 2)]))
        td.set(("task", "subtask_done"), torch.tensor([t == steps // 2]))
        td.set("action", torch.rand(7) * 2 - 1)
        frames.append(td)
    ep = torch.stack(frames)
    ep.set(("task", "instruction"), NonTensorStack(*["push the red box"] * (steps // 2) + ["touch the red box"] * (steps - steps // 2)))
    return ep


def test_action_chunks_and_collate_masks():
    actions = torch.arange(5.0).unsqueeze(-1).expand(5, 7)
    chunks, mask = action_chunks(actions, 3)
    assert chunks.shape == (5, 3, 7) and chunks[3, :, 0].tolist() == [3, 4, 4]
    assert mask[3].tolist() == [True, True, False]
    a = TensorDict({"x": torch.ones(2), "mask": torch.ones(2, dtype=torch.bool)}, [2])
    b = TensorDict({"x": torch.ones(4), "mask": torch.ones(4, dtype=torch.bool)}, [4])
    batch = collate([a, b])
    assert batch.shape == (2, 4) and batch["mask"].sum(-1).tolist() == [2, 4]


def test_visual_and_proprio_tokens_shapes_and_errors(cfg):
    td = scene(batch=2, views=3, size=32)
    td.set(("obs", "proprio"), torch.randn(2, 25))
    VisualTokenizer(64, grid=2)(td)
    assert td["policy", "z_2d"].shape == (2, 3 * 4, 64)
    ProprioEncoder(25, 64)(td)
    assert td["policy", "z_s"].shape == (2, 1, 64)
    with pytest.raises(ValueError, match="proprio"):
        ProprioEncoder(30, 64)(td)
    with pytest.raises(ValueError, match="visual"):
        VisualTokenizer(64, backend="resnet")
    VisualTokenizer(64, backend="none")(td)  # no 2D tokens: the backbone reads Z_mem, Z_L and Z_S only
    assert td["policy", "z_2d"].shape == (2, 0, 64)
    backbone = Backbone(64, 384, CausalTransformer(64, 1, 4))
    td.set(("uma", "z_mem"), torch.randn(2, 8, 64))
    td.set(("task", "text_embedding"), torch.randn(2, 384))
    assert torch.isfinite(backbone(td)["policy", "context"]).all()


def test_backbone_is_causal_and_reads_all_streams():
    core = CausalTransformer(32, 2, 4)
    x = torch.randn(2, 6, 32)
    y = core(x)
    x2 = x.clone()
    x2[:, 4] += 1.0
    torch.testing.assert_close(core(x2)[:, :4], y[:, :4])
    bb = Backbone(32, 384, core)
    td = TensorDict({"uma": {"z_mem": torch.randn(2, 8, 32)}, "policy": {"z_2d": torch.randn(2, 4, 32),
                     "z_s": torch.randn(2, 1, 32)}, "task": {"text_embedding": torch.randn(2, 384)}}, [2])
    ctx = bb(td.clone())["policy", "context"]
    td["uma", "z_mem"] = torch.randn(2, 8, 32)  # (a constant shift would vanish in the pre-norm)
    assert ctx.shape == (2, 32) and (ctx - bb(td)["policy", "context"]).abs().max() > 1e-3


def test_diffusion_head_samples_in_range_and_learns_a_fixed_chunk():
    torch.manual_seed(0)
    head = DiffusionActionHead(16, horizon=4, hidden=64, train_steps=100, inference_steps=10)
    ctx = torch.randn(8, 16)
    td = head(TensorDict({"policy": {"context": ctx}}, [8]))
    assert td["policy", "action_chunk"].shape == (8, 4, 7) and td["action"].abs().max() <= 1.0
    target = torch.tensor([0.5, -0.5, 0.2, 0.0, 0.0, 0.0, 1.0]).expand(8, 4, 7)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(300):
        opt.zero_grad()
        head.loss(ctx, target).backward()
        opt.step()
    head.generator = torch.Generator().manual_seed(0)
    sample = head.sample(ctx)
    assert (sample - target).abs().mean() < 0.05


def test_completion_loss_weights_rare_events():
    logit = torch.zeros(4, 1)
    target = torch.tensor([[1.0], [0.0], [0.0], [0.0]])
    assert CompletionHead.loss(logit, target, pos_weight=10.0) > CompletionHead.loss(logit, target, pos_weight=1.0)


def _completion_batch(b: int, generator: torch.Generator) -> tuple[TensorDict, torch.Tensor]:
    """Steps whose completion is "the object is within 3 cm of its goal and the fingers are open",
    with a context of pure noise: only the direct cues tell."""
    obj = torch.rand(b, 3, generator=generator) * 4 - 2  # 0.1 m units
    near = torch.rand(b, generator=generator) < 0.5
    goal = torch.where(near[:, None], obj + torch.randn(b, 3, generator=generator) * 0.1, torch.rand(b, 3, generator=generator) * 4 - 2)
    open_ = torch.rand(b, generator=generator) < 0.5
    proprio = torch.zeros(b, 25)
    proprio[:, 7:9] = torch.where(open_, 0.04, 0.01)[:, None]
    done = (near & open_).float()[:, None]
    td = TensorDict({("policy", "context"): torch.randn(b, 16, generator=generator),
                     ("policy", "target_offset"): torch.cat([obj, goal], -1), ("obs", "proprio"): proprio,
                     ("task", "text_embedding"): torch.randn(b, 8, generator=generator),
                     ("policy", "subtask"): torch.zeros(b, 1, dtype=torch.int64)}, [b])
    return td, done


def test_completion_cues_start_at_zero_and_learn_what_the_context_lacks():
    torch.manual_seed(0)
    plain = CompletionHead(16)
    torch.manual_seed(0)
    head = CompletionHead(16, cues=True, text_dim=8, time_bands=4, t_max=100)
    head.load_state_dict(plain.state_dict(), strict=False)
    test, done = _completion_batch(400, torch.Generator().manual_seed(1))
    torch.testing.assert_close(head(test.clone())["policy", "completion_logit"], plain(test.clone())["policy", "completion_logit"])
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):
        td, label = _completion_batch(128, gen)
        opt.zero_grad()
        CompletionHead.loss(head(td)["policy", "completion_logit"], label, pos_weight=1.0).backward()
        opt.step()
    correct = ((head(test.clone())["policy", "completion_logit"] > 0).float() == done).float().mean()
    assert correct > 0.9
    with pytest.raises(KeyError, match="target_offset"):
        head(test.exclude(("policy", "target_offset")))


def _cached_synthetic_episode(policy, cfg):
    """``synthetic_episode()`` through ``policy``'s frozen encoder and text encoder (seeded), as training caches it."""
    encoder, text = find_module(policy, GaussianEncoder), find_module(policy, TextEncoder)
    encoder.generator = torch.Generator().manual_seed(0)
    return cache_episode(synthetic_episode(), encoder, text, cfg.policy.horizon)


def test_completion_cues_need_the_pointer(cfg):
    with pytest.raises(ValueError, match="completion_cues"):
        make_policy(cfg.replace(**{"policy.completion_cues": True, "policy.target_head": "mlp"}))
    cfg = cfg.replace(**{"policy.completion_cues": True})
    torch.manual_seed(0)
    policy = make_policy(cfg)
    head = find_module(policy, CompletionHead)
    assert ("policy", "target_offset") in head.in_keys
    episodes = [_cached_synthetic_episode(policy, cfg)]
    trainer = SequenceBC(policy, torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=1e-3))
    before = head.cues[-1].weight.detach().clone()
    trainer.single_step(sample_steps(episodes, [0], 8, torch.Generator().manual_seed(0)))
    assert not torch.equal(head.cues[-1].weight, before)  # L_complete reaches the cues in a BC step


def test_goal_memory_cue_trains_only_where_the_memory_is_written(cfg):
    from gm_rl.modules.target_head import TargetPointer

    with pytest.raises(ValueError, match="goal_colour"):
        make_policy(cfg.replace(**{"policy.pointer_goal_memory": True}))
    cfg = cfg.replace(**{"policy.pointer_goal_memory": True, "policy.pointer_goal_colour": True,
                         "policy.pointer_goal_label": True})
    torch.manual_seed(0)
    policy = make_policy(cfg)
    pointer = find_module(policy, TargetPointer)
    assert ("memory", "color") in pointer.in_keys
    episodes = [_cached_synthetic_episode(policy, cfg)]
    head = pointer.goal_memory
    trainer = SequenceBC(policy, torch.optim.SGD(head.parameters(), lr=1.0))
    trainer.single_step(sample_steps(episodes, [0], 8, torch.Generator().manual_seed(0)))
    assert head[-1].weight.grad is None or not head[-1].weight.grad.any()  # an empty memory: no cue, no gradient
    before = head[-1].weight.detach().clone()
    trainer.step(collate(episodes))
    assert not torch.equal(head[-1].weight, before)  # in sequence mode the memory is written and the cue learns


def test_goal_memory_colour_is_taught_the_named_cube_colour_on_single_steps(cfg):
    from gm_rl.modules.target_head import TargetPointer, named_colour

    colours = {"red": (0.85, 0.10, 0.10), "blue": (0.10, 0.25, 0.90)}
    rgb, has = named_colour(["touch the lid of the bin that holds the red cube", "put the blue cube on the red marker",
                             "push the red box", "put the big cube back"], colours)
    assert has.tolist() == [True, True, False, False]
    torch.testing.assert_close(rgb[1], torch.tensor([0.10, 0.25, 0.90]))
    assert not rgb[2:].any()
    with pytest.raises(ValueError, match="pointer_goal_memory"):
        make_policy(cfg.replace(**{"policy.lambda_goal_memory_colour": 1.0}))
    cfg = cfg.replace(**{"policy.pointer_goal_memory": True, "policy.pointer_goal_colour": True,
                         "policy.lambda_goal_memory_colour": 1.0, "policy.pointer_goal_memory_sharpness": 20.0})
    torch.manual_seed(0)
    policy = make_policy(cfg)
    pointer = find_module(policy, TargetPointer)
    assert pointer.goal_memory_sharpness == 20.0
    episode = synthetic_episode()
    t = episode.shape[0]
    episode.set(("task", "instruction"), NonTensorStack(*["touch the lid of the bin that holds the red cube"] * t))
    episode.set(("privileged", "target_pose"), torch.tensor([0.1, 0.2, 0.02, 1, 0, 0, 0]).expand(t, 7))
    episode.set(("privileged", "goal_pos"), torch.tensor([-0.4, 0.0, 0.9]).expand(t, 3))
    encoder, text = find_module(policy, GaussianEncoder), find_module(policy, TextEncoder)
    encoder.generator = torch.Generator().manual_seed(0)
    cached = cache_episode(episode, encoder, text, cfg.policy.horizon, cube_colours=colours)
    assert cached["named_colour_mask"].all() and torch.equal(cached["named_colour"][0], torch.tensor(colours["red"]))
    # the memory is empty on single steps, so only the colour's MSE moves the cue's head: the target
    # term falls by about |red|^2 = 0.74 (the colour starts at zero)
    trainer = SequenceBC(policy, torch.optim.Adam(pointer.goal_memory.parameters(), lr=1e-2))
    batch = sample_steps([cached], [0], 8, torch.Generator().manual_seed(0))
    first = trainer.single_step(batch.clone())["target"]
    for _ in range(60):
        last = trainer.single_step(batch.clone())["target"]
    assert first - last > 0.6


def test_replay_threads_the_memory_through_the_episode(cfg):
    torch.manual_seed(0)
    policy = make_policy(cfg)
    episode = _cached_synthetic_episode(policy, cfg)
    outputs = SequenceBC(policy, optimizer=None).replay(collate([episode]))
    assert len(outputs) == episode.shape[0] and outputs[0].batch_size == torch.Size([1])
    assert not outputs[0]["memory", "valid"].any()  # each step reads the memory committed before it
    assert outputs[-1]["memory", "valid"].any()


def test_memory_commit_every_k_and_at_events_and_off(cfg):
    assert write_due(torch.tensor([0, 1, 2, 3]), torch.tensor([False, True, False, False]), 2).tolist() == [True, True, True, False]
    spec = cfg.memory.spec()
    old, new = empty_memory(spec, 2), empty_memory(spec, 2)
    new["valid"][:, :5] = True
    keys = [("memory", *((k,) if isinstance(k, str) else k)) for k in old.keys(True, True)]
    td = TensorDict({"memory": old, "next": {"memory": new}, "step_count": torch.tensor([[1], [2]]),
                     "policy": {"completion_logit": torch.tensor([[3.0], [-3.0]])}}, [2])
    out = MemoryCommit(keys, every=2)(td.clone())
    assert out["uma", "written"].flatten().tolist() == [True, True]
    assert out["uma", "memory_size"].flatten().tolist() == [5, 5]
    out = MemoryCommit(keys, every=4)(td.clone())
    assert out["uma", "written"].flatten().tolist() == [True, False]  # env 0 by its completion event
    out = MemoryCommit(keys, every=1, enabled=False)(td.clone())
    assert not out["next", "memory", "valid"].any()


def test_update_and_temporal_losses():
    spec = get_config("tiny").memory.spec()
    mem = empty_memory(spec.__class__(capacity=4, feature_dim=spec.feature_dim), 1)
    mem["valid"][:] = True
    mem["label", "body_id"] = torch.tensor([[1, 1, 0, -1]])
    mem["label", "body_coords"] = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [0.3, 0.3, 0.0], [0.0, 0, 0]]])
    pose = torch.tensor([[[0.2, 0.0, 0.05, 1.0, 0, 0, 0]]])
    mem["mean"] = torch.tensor([[[0.2, 0.0, 0.05], [0.21, 0.0, 0.05], [0.3, 0.3, 0.0], [9.0, 9.0, 9.0]]])
    moved = torch.tensor([[True]])
    assert update_loss(mem, pose, moved) < 1e-6  # perfect memory; the robot slot carries no target
    off = mem.clone()
    off["mean"][:, 0, 0] += 0.1
    assert update_loss(off, pose, moved) > update_loss(off, pose, ~moved) > 0  # moved bodies weigh more
    static = static_bodies(pose, pose)
    assert temporal_loss(off, mem, static) > 0 and temporal_loss(mem, mem, static) == 0
    assert moved_bodies(torch.cat([pose, pose + 0.1])).tolist() == [True]


def test_existence_loss_keeps_what_is_on_its_body_and_prunes_stale_copies():
    from gm_rl.losses import existence_loss

    spec = get_config("tiny").memory.spec()
    mem = empty_memory(spec.__class__(capacity=4, feature_dim=spec.feature_dim), 1)
    mem["valid"][:] = True
    mem["label", "body_id"] = torch.tensor([[1, 1, 0, -1]])  # body 1 twice (one stale copy), background, robot
    mem["label", "body_coords"] = torch.zeros(1, 4, 3)
    pose = torch.tensor([[[0.2, 0.0, 0.05, 1.0, 0, 0, 0]]])
    mem["mean"] = torch.tensor([[[0.2, 0.0, 0.05], [0.5, 0.0, 0.05], [0.0, 0.0, 0.0], [9.0, 9.0, 9.0]]])
    mem["t_created"] = torch.tensor([[0, 0, 0, 3]])
    good, bad = mem.clone(), mem.clone()
    good["existence"] = torch.tensor([[0.95, 0.05, 0.95, 0.5]])
    bad["existence"] = torch.tensor([[0.05, 0.95, 0.05, 0.5]])
    assert existence_loss(good, pose) < 0.1 < existence_loss(bad, pose)
    num, den = existence_loss(good, pose, parts=True)
    assert den == 3  # the robot slot carries no label
    mem["t_created"] = torch.tensor([[3, 0, 0, 3]])  # slot 0 inserted at this step: left out
    assert existence_loss(mem, pose, torch.tensor([3]), parts=True)[1] == 2


def test_proposal_loss_scores_the_full_step_of_bodies_in_view():
    from gm_rl.losses import proposal_loss, seen_bodies

    spec = get_config("tiny").memory.spec()
    mem = empty_memory(spec.__class__(capacity=4, feature_dim=spec.feature_dim), 1)
    mem["valid"][:] = True
    mem["label", "body_id"] = torch.tensor([[1, 2, 0, -1]])  # body 1 (moved 10 cm), body 2, background, robot
    mem["label", "body_coords"] = torch.zeros(1, 4, 3)
    pose = torch.tensor([[[0.3, 0.0, 0.05, 1.0, 0, 0, 0], [0.0, 0.4, 0.05, 1.0, 0, 0, 0]]])
    mem["mean"] = torch.tensor([[[0.2, 0.0, 0.05], [0.0, 0.4, 0.05], [0.0, 0.0, 0.0], [9.0, 9.0, 9.0]]])
    moved = torch.tensor([[True, False]])
    # live Gaussians of the background and body 1 (one dropped Gaussian of body 2, one robot Gaussian)
    seen = seen_bodies(torch.tensor([[0, 1, 2, -1]]), torch.tensor([[0, 1, -1, 2]]), 2)
    assert seen.tolist() == [[True, True, False]]
    right = torch.tensor([[[0.1, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    assert proposal_loss(mem, right, pose, moved, seen) < 1e-6  # body 2 is out of view: its wrong step is not scored
    wrong = torch.zeros(1, 4, 3, requires_grad=True)  # the memory as it is: body 1 stays 10 cm behind
    num, den = proposal_loss(mem, wrong, pose, moved, seen, relevance=5.0, parts=True)
    assert den == 6 and torch.isclose(num / den, torch.tensor(0.5 / 6))  # 5 x 10 cm over weights 5 + 1
    (num / den).backward()
    assert wrong.grad[0, 0, 0] < 0 and wrong.grad[0, 1:].abs().sum() == 0  # pushes body 1 forward, nothing else


def test_insertion_labels_mark_what_the_memory_lacks_where_it_is_seen():
    from gm_rl.losses import insertion_labels, insertion_loss

    spec = get_config("tiny").memory.spec()
    mem = empty_memory(spec.__class__(capacity=4, feature_dim=spec.feature_dim), 1)
    mem["valid"][:] = torch.tensor([[True, True, True, False]])
    mem["label", "body_id"] = torch.tensor([[1, 1, 0, 2]])  # body 1 at x = 0.2, the background; slot 3 free
    mem["mean"] = torch.tensor([[[0.2, 0.0, 0.05], [0.21, 0.0, 0.05], [0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]])
    # tokens: body 1 where the memory has it, body 1 moved 20 cm, body 2 (only a free slot holds it), robot,
    # the background seen far from its one memory Gaussian except in a third of it, padding
    group = torch.tensor([[0, 0, 1, 2, 2, 3, 4, 4, 4, -1]])
    body = torch.tensor([[1, 1, 1, 2, 2, -1, 0, 0, 0, 0]])
    live = torch.tensor([[[0.2, 0, 0.05], [0.22, 0, 0.05], [0.4, 0, 0.05], [0.5, 0, 0], [0.5, 0.01, 0], [0.1, 0.1, 0.3],
                          [0.01, 0, 0], [0.3, 0.3, 0], [-0.3, 0.3, 0], [0, 0, 0]]])
    obs_mask = torch.tensor([[True, True, True, True, True, False]])
    label, weight = insertion_labels(group, body, live, obs_mask, mem)
    assert label[0, :3].tolist() == [0.0, 1.0, 1.0]
    assert label[0, 4] == 1.0  # a third covered: new
    assert insertion_labels(group, body, live, obs_mask, mem, min_covered=0.3)[0][0, 4] == 0.0
    assert weight[0].tolist() == [True, True, True, False, True, False]  # the robot and padding carry no label
    robot_label, robot_weight = insertion_labels(group, body, live, obs_mask, mem, robot=True)
    assert robot_label[0, 3] == 0.0 and robot_weight[0, 3]  # the robot labelled "do not insert"
    right = torch.tensor([[0.01, 0.99, 0.99, 0.5, 0.99, 0.5]])
    assert insertion_loss(right, label, weight) < insertion_loss(1 - right, label, weight)
    # weighted by the tokens' live Gaussians: a wrong call on the 3-Gaussian background costs 3x one on body 1 at x = 0.4
    _, by_gaussians = insertion_labels(group, body, live, obs_mask, mem, by_gaussians=True)
    assert by_gaussians[0].tolist() == [2.0, 1.0, 2.0, 0.0, 3.0, 0.0]
    wrong_background = torch.tensor([[0.01, 0.99, 0.99, 0.5, 0.01, 0.5]])
    wrong_moved = torch.tensor([[0.01, 0.01, 0.99, 0.5, 0.99, 0.5]])
    assert insertion_loss(wrong_background, label, weight) == pytest.approx(insertion_loss(wrong_moved, label, weight).item())
    assert insertion_loss(wrong_background, label, by_gaussians) > 2.5 * insertion_loss(wrong_moved, label, by_gaussians)
    # balanced: the tokens to insert (6 Gaussians) scaled to weigh as much as the one not to (2)
    _, balanced = insertion_labels(group, body, live, obs_mask, mem, balanced=True)
    assert balanced[0].tolist() == pytest.approx([2.0, 1 / 3, 2 / 3, 0.0, 1.0, 0.0])
    assert (balanced[0] * label[0]).sum() == pytest.approx((balanced[0] * (1 - label[0])).sum().item())
    one_class = insertion_labels(group, body, live, obs_mask, mem, balanced=True, min_covered=0.0)  # all held
    assert one_class[1][0].tolist() == by_gaussians[0].tolist()  # a step of one class keeps its weights


def test_sequence_bc_lowers_the_loss_on_a_fixed_batch(cfg):
    torch.manual_seed(0)
    policy = make_policy(cfg)
    encoder, text = find_module(policy, GaussianEncoder), find_module(policy, TextEncoder)
    encoder.generator = torch.Generator().manual_seed(0)
    batch = collate([cache_episode(synthetic_episode(), encoder, text, cfg.policy.horizon)] * 2)
    trainer = SequenceBC(policy, torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=1e-3), tbptt=3)

    def loss():
        torch.manual_seed(2)  # the diffusion noise and timesteps the steps train on: a fixed batch
        with torch.no_grad():
            memory, total = empty_memory(cfg.memory.spec(), 2), 0.0
            for t in range(batch.shape[1]):
                td = batch[:, t].clone(False).set("memory", memory).set("step_count", torch.full((2, 1), t))
                losses, memory = trainer.step_losses(trainer.forward_step(td), memory, td["privileged", "object_pose"])
                total += float(losses["action"] + losses["update"])  # (BCE on 1 event in 6 steps first overshoots)
        return total

    before = loss()
    for _ in range(3):
        torch.manual_seed(2)
        trainer.step(batch)
    assert loss() < before


def test_memory_only_bc_trains_the_write_stream_alone(cfg):
    """recipes/memory_fit.py's trainer: the memory terms fall on a sliding box, the heads stay as they were."""
    from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries

    torch.manual_seed(0)
    policy = make_policy(cfg.replace(**{"policy.lambda_insert": 1.0}))
    encoder, text = find_module(policy, GaussianEncoder), find_module(policy, TextEncoder)
    encoder.generator = torch.Generator().manual_seed(0)
    batch = collate([cache_episode(synthetic_episode(), encoder, text, cfg.policy.horizon)] * 2)
    stream = [p for cls in (ReadQueries, GaussianMemory) for p in find_module(policy, cls).parameters()]
    head = find_module(policy, DiffusionActionHead)
    head_before = [p.detach().clone() for p in head.parameters()]
    trainer = SequenceBC(policy, torch.optim.Adam(stream, lr=3e-3), tbptt=3, memory_only=True)
    first = trainer.step(batch)
    for _ in range(6):
        last = trainer.step(batch)
    assert first["action"] == first["complete"] == first["target"] == 0.0  # the heads never ran
    memory_loss = lambda r: r["update"] + r["insert"]  # noqa: E731
    assert memory_loss(last) < memory_loss(first)
    assert all(torch.equal(a, b) for a, b in zip(head_before, head.parameters()))


def test_single_step_bc_lowers_the_loss_and_samples_real_steps(cfg):
    torch.manual_seed(0)
    policy = make_policy(cfg)
    episodes = [_cached_synthetic_episode(policy, cfg)]
    batch = sample_steps(episodes, [0], 8, torch.Generator().manual_seed(0))
    assert batch.shape == (8,) and batch["step_count"].shape == (8, 1)
    for i in range(8):  # each sampled row is the cached step its step_count names
        t = int(batch["step_count"][i])
        torch.testing.assert_close(batch["action_chunk"][i], episodes[0]["action_chunk"][t])
    trainer = SequenceBC(policy, torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=1e-3))
    torch.manual_seed(2)
    before = trainer.single_step(batch)
    for _ in range(5):
        torch.manual_seed(2)  # the same noise each time: a fixed batch
        after = trainer.single_step(batch)
    assert after["action"] < before["action"]
    assert before["update"] == before["temporal"] == 0.0
    assert before["target"] == 0.0  # the synthetic episode has no target labels


def test_single_step_bc_trains_a_classified_gripper(cfg):
    """``policy.prior_gripper="classify"``: the prior's loss, with the gripper's BCE, falls on a fixed batch."""
    c = cfg.replace(**{"policy.action_prior": "pointer", "policy.prior_gripper": "classify"})
    torch.manual_seed(0)
    policy = make_policy(c)
    episodes = [_cached_synthetic_episode(policy, c)]
    batch = sample_steps(episodes, [0], 8, torch.Generator().manual_seed(0))
    trainer = SequenceBC(policy, torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=1e-3))
    torch.manual_seed(2)
    before = trainer.single_step(batch)
    for _ in range(5):
        torch.manual_seed(2)
        after = trainer.single_step(batch)
    assert after["prior"] < before["prior"]


def test_sample_steps_counts_steps_since_the_subtask_began():
    subtask = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2]).reshape(-1, 1)
    episode = TensorDict({("task", "subtask"): subtask, "x": torch.arange(8.0)}, [8])
    batch = sample_steps([episode], [0], 32, torch.Generator().manual_seed(0))
    start = {0: 0, 1: 3, 2: 5}
    for t, since, sub in zip(batch["step_count"].reshape(-1), batch["steps_in_subtask"].reshape(-1),
                             batch["task", "subtask"].reshape(-1)):
        assert int(since) == int(t) - start[int(sub)]


def test_stale_subtask_steps_sets_tau_one_behind_in_the_window():
    subtask = torch.tensor([0, 1, 1, 2, 2, 0, 1, 2]).reshape(-1, 1)
    since = torch.tensor([9, 0, 30, 4, 24, 0, 25, 1]).reshape(-1, 1)
    batch = TensorDict({("task", "subtask"): subtask, "steps_in_subtask": since, "x": torch.arange(8.0)}, [8])
    stale = stale_subtask_steps(batch, share=1.0, window=25)
    assert stale["x"].tolist() == [1.0, 3.0, 4.0, 7.0]  # tau >= 1, fewer than 25 steps into it
    assert stale["task", "subtask"].reshape(-1).tolist() == [0, 1, 1, 1]
    assert batch["task", "subtask"].reshape(-1).tolist() == subtask.reshape(-1).tolist()  # the batch is untouched
    assert stale_subtask_steps(batch, share=0.25, window=25).shape == (2,)  # round(0.25 x 8)
    assert stale_subtask_steps(batch[:1], share=1.0, window=25) is None  # tau 0 only
    with pytest.raises(KeyError, match="steps_in_subtask"):
        stale_subtask_steps(batch.exclude("steps_in_subtask"), 0.5, 25)


def test_stale_subtask_share_teaches_the_head_to_fire_one_sub_task_late(cfg):
    """With the switch the completion head learns to fire where tau lags the true sub-task; its loss
    term then includes those steps."""
    torch.manual_seed(0)
    cfg = cfg.replace(**{"policy.stale_subtask_share": 1.0, "policy.stale_subtask_window": 10})
    policy = make_policy(cfg)
    episodes = [_cached_synthetic_episode(policy, cfg)]
    batch = sample_steps(episodes, [0], 8, torch.Generator().manual_seed(0))
    stale = stale_subtask_steps(batch, 1.0, 10)
    assert stale is not None and (stale["task", "subtask"] == 0).all()
    trainer = SequenceBC(policy, torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=3e-3))

    def stale_logit():
        td = stale.clone()
        td.set("memory", trainer.memory.initial_state(td.shape[0]))
        td.set("write_memory", torch.zeros(td.shape[0], 1, dtype=torch.bool))
        with torch.no_grad():
            return trainer.forward_step(td).get(("policy", "completion_logit")).mean()

    before = stale_logit()
    for _ in range(10):
        torch.manual_seed(2)
        trainer.single_step(batch)
    assert stale_logit() > before + 0.5


LOOKS_AUX = {"policy.pointer_goal_looks": True, "policy.pointer_goal_label": True,
             "policy.pointer_goal_token_dropout": 0.5, "policy.pointer_goal_dropout_aux": True}


@pytest.mark.parametrize("head,switches", [("mlp", {}), ("pointer", {}), ("pointer", LOOKS_AUX)])
def test_target_head_learns_the_grounding_offsets(cfg, head, switches):
    from gm_rl.modules.target_head import target_offsets

    torch.manual_seed(0)
    cfg = cfg.replace(**{"policy.target_head": head, **switches})
    policy = make_policy(cfg)
    encoder, text = find_module(policy, GaussianEncoder), find_module(policy, TextEncoder)
    episode = synthetic_episode()
    t = episode.shape[0]
    episode.set(("privileged", "target_pose"), torch.tensor([0.1, 0.2, 0.02, 1, 0, 0, 0]).expand(t, 7))
    episode.set(("privileged", "goal_pos"), torch.tensor([-0.4, 0.0, 0.9]).expand(t, 3))
    cached = cache_episode(episode, encoder, text, cfg.policy.horizon)
    assert cached["target_slot"].shape == cached["goal_slot"].shape == (t,)  # the pointer's two classification labels
    grasped = torch.tensor([False, True] * (t // 2))
    held = episode.clone().set(("privileged", "goal_pos"), episode.get(("privileged", "object_pose"))[:, 0, :3])
    held = cache_episode(held.set(("privileged", "is_grasped"), grasped), encoder, text, cfg.policy.horizon)  # the goal on the box
    on_box = held["target_slot"] >= 0
    assert on_box.any()
    assert (held["goal_slot"] == held["target_slot"])[on_box & ~grasped].all()  # a touch: the box is its own goal
    assert (held["goal_slot"] != held["target_slot"])[on_box & grasped].all()  # held, it is not
    tcp = episode.get(("obs", "proprio"))[:, -7:-4]
    label = cached["target_offset"]
    torch.testing.assert_close(label[:, :3], ((torch.tensor([0.1, 0.2, 0.02]) - tcp) / 0.1).clamp(-5, 5))
    assert label.abs().max() <= 5.0  # clipped
    torch.testing.assert_close(label, target_offsets(episode.get(("privileged", "target_pose")),
                                                     episode.get(("privileged", "goal_pos")), tcp))
    trainer = SequenceBC(policy, torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=1e-3))
    batch = sample_steps([cached], [0], 8, torch.Generator().manual_seed(0))
    torch.manual_seed(2)
    before = trainer.single_step(batch)
    for _ in range(5):
        torch.manual_seed(2)
        after = trainer.single_step(batch)
    assert before["target"] > 0 and after["target"] < before["target"]


def test_goal_dropout_aux_needs_the_goal_label(cfg):
    with pytest.raises(ValueError, match="pointer_goal_label"):
        make_policy(cfg.replace(**{**LOOKS_AUX, "policy.pointer_goal_label": False}))


def test_policy_never_reads_privileged(cfg):
    policy = make_policy(cfg)
    assert not [k for k in policy.in_keys if (k[0] if isinstance(k, tuple) else k) == "privileged"]


def test_config_round_trip_and_unknown_field(cfg):
    assert as_dict(config_from_dict(as_dict(cfg))) == as_dict(cfg)
    with pytest.raises(KeyError, match="policy.nope"):
        config_from_dict({"policy": {"nope": 1}})
    from gm_rl.config import apply_overrides

    out = apply_overrides(cfg, ["policy.memory=false", "memory.capacity=128", "policy.backbone_path=none"])
    assert out.policy.memory is False and out.memory.capacity == 128 and out.policy.backbone_path is None
    with pytest.raises(ValueError, match="section.field=value"):
        apply_overrides(cfg, ["policy.memory"])


def test_hf_backbone_policy_runs_a_step(cfg):
    policy = make_policy(cfg.replace(**{"policy.backbone": "hf"}))
    td = scene(batch=1, views=2, size=24)
    td.set(("obs", "proprio"), torch.randn(1, 25))
    td.set(("task", "instruction"), NonTensorStack("touch the red box"))
    td.set(("policy", "subtask"), torch.zeros(1, 1, dtype=torch.int64))
    td.set(("policy", "completed"), torch.zeros(1, 1, dtype=torch.bool))
    td.set("step_count", torch.zeros(1, 1, dtype=torch.int64))
    td.set("memory", empty_memory(cfg.memory.spec(), 1))
    with torch.no_grad():
        out = policy(td)
    assert out["action"].shape == (1, 7) and out["next", "memory", "valid"].any()
    assert out["next", "policy", "subtask"].item() == int(out["policy", "completion_logit"].item() > 0)


def test_subtask_tracker_counts_rising_edges():
    from gm_rl.modules.subtask_tracker import SubtaskTracker

    tracker, tau, prev, taus = SubtaskTracker(), torch.zeros(1, 1, dtype=torch.int64), torch.zeros(1, 1, dtype=torch.bool), []
    for logit in [-1.0, 2.0, 3.0, -1.0, 1.0]:
        td = TensorDict({"policy": {"subtask": tau, "completed": prev, "completion_logit": torch.tensor([[logit]])}}, [1])
        td = tracker(td)
        tau, prev = td["next", "policy", "subtask"], td["next", "policy", "completed"]
        taus.append(tau.item())
    assert taus == [0, 1, 1, 1, 2]
    # with the task's sub-task count in the tensordict tau stops at the last sub-task
    tau, prev, taus = torch.zeros(1, 1, dtype=torch.int64), torch.zeros(1, 1, dtype=torch.bool), []
    for logit in [2.0, -1.0, 2.0, -1.0, 2.0]:
        td = TensorDict({"policy": {"subtask": tau, "completed": prev, "completion_logit": torch.tensor([[logit]])},
                         "task": {"num_subtasks": torch.tensor([[2]])}}, [1])
        td = tracker(td)
        tau, prev = td["next", "policy", "subtask"], td["next", "policy", "completed"]
        taus.append(tau.item())
    assert taus == [1, 1, 1, 1, 1]


def test_completion_confirm_advances_once_per_run_of_consecutive_fires():
    from gm_rl.modules.gaussian_memory import memory_primer
    from gm_rl.modules.subtask_tracker import SubtaskTracker

    tracker, taus = SubtaskTracker(confirm=2), []
    tau, prev, streak = torch.zeros(1, 1, dtype=torch.int64), torch.zeros(1, 1, dtype=torch.bool), torch.zeros(1, 1, dtype=torch.int64)
    for logit in [2.0, -1.0, 2.0, 2.0, 2.0, 2.0, -1.0, 2.0, 2.0]:
        td = TensorDict({"policy": {"subtask": tau, "completed": prev, "completion_streak": streak,
                                    "completion_logit": torch.tensor([[logit]])}}, [1])
        td = tracker(td)
        tau, prev, streak = (td["next", "policy", k] for k in ("subtask", "completed", "completion_streak"))
        taus.append(tau.item())
    assert taus == [0, 0, 0, 1, 1, 1, 1, 1, 2]  # a lone fire is ignored; a long run counts once
    with pytest.raises(KeyError, match="completion_streak"):
        tracker(TensorDict({"policy": {"subtask": tau, "completed": prev, "completion_logit": torch.ones(1, 1)}}, [1]))
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="completion_confirm"):
            SubtaskTracker(confirm=bad)
    cfg = get_config("tiny").replace(**{"policy.completion_confirm": 2})
    assert find_module(make_policy(cfg), SubtaskTracker).confirm == 2
    for memory_type in ("gaussian", "token2d"):
        spec = memory_primer(cfg.replace(**{"policy.memory_type": memory_type})).primers
        assert ("policy", "completion_streak") in spec.keys(True)
    assert ("policy", "completion_streak") not in memory_primer(get_config("tiny")).primers.keys(True)


def test_a_completion_threshold_ignores_a_hesitant_head():
    import math

    from gm_rl.modules.memory_commit import MemoryCommit
    from gm_rl.modules.subtask_tracker import SubtaskTracker

    logit = lambda p: math.log(p / (1 - p))  # noqa: E731
    tracker, tau, prev, taus = SubtaskTracker(0.9), torch.zeros(1, 1, dtype=torch.int64), torch.zeros(1, 1, dtype=torch.bool), []
    for p in [0.6, 0.73, 0.2, 0.995, 0.4]:
        td = TensorDict({"policy": {"subtask": tau, "completed": prev, "completion_logit": torch.tensor([[logit(p)]])}}, [1])
        td = tracker(td)
        tau, prev = td["next", "policy", "subtask"], td["next", "policy", "completed"]
        taus.append(tau.item())
    assert taus == [0, 0, 0, 1, 1]  # the early, hesitant fires (p 0.6-0.73) no longer move tau
    policy = make_policy(get_config("tiny").replace(**{"policy.completion_threshold": 0.9}))
    assert find_module(policy, SubtaskTracker).threshold == 0.9
    assert find_module(policy, MemoryCommit).logit_threshold == pytest.approx(logit(0.9))
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="completion_threshold"):
            SubtaskTracker(bad)
        with pytest.raises(ValueError, match="completion_threshold"):
            MemoryCommit([("memory", "mean")], threshold=bad)


def test_a_stored_config_that_predates_a_field_gets_its_legacy_value():
    from gm_rl.modules.target_head import TargetHead

    stored = as_dict(get_config("tiny"))
    del stored["policy"]["lambda_target"], stored["memory"]["tcp_relative"]
    cfg = config_from_dict(stored)
    assert cfg.policy.lambda_target == 0.0 and cfg.memory.tcp_relative is False
    assert not any(isinstance(m, TargetHead) for m in make_policy(cfg).module)
    assert config_from_dict(as_dict(get_config("tiny"))).policy.lambda_target == 1.0

"""The pointer-parameterised action prior and the diffusion head's residual mode."""
import pytest
import torch
from tensordict import TensorDict

from gm_rl.modules.action_head import DiffusionActionHead
from gm_rl.modules.action_prior import GRIPPER_LOGIT, PRIOR, PointerActionPrior, prior_loss


def _td(offset, dim=16, b=None):
    b = offset.shape[0]
    return TensorDict({("policy", "context"): torch.randn(b, dim), ("policy", "target_offset"): offset}, [b])


def test_prior_starts_by_heading_for_the_object_and_saturates_like_the_expert():
    prior = PointerActionPrior(16)
    offset = torch.tensor([[0.3, -2.0, 0.05, 1.0, 1.0, 1.0]])  # object 3 cm ahead, 20 cm right
    out = prior(_td(offset))
    torch.testing.assert_close(out[PRIOR][0, :3], torch.tensor([0.3, -1.0, 0.05]))  # clamp(o_obj)
    torch.testing.assert_close(out["policy", "prior_position"][0], offset[0, :3])
    assert out[PRIOR].shape == (1, 7)


def test_prior_loss_rewards_the_expert_action_and_pushes_back_a_wrong_saturation():
    target = torch.tensor([[1.0, 0.0, -0.5, 0, 0, 0, 1.0]])
    good = target.clone()
    assert prior_loss(good, good[:, :3], target) == 0
    # pre-clamp -3 on an axis whose label is +1: the clamp passes no gradient, the excess term does
    position = torch.tensor([[-3.0, 0.0, -0.5]], requires_grad=True)
    action = torch.cat([position.clamp(-1, 1), target[:, 3:]], -1)
    prior_loss(action, position, target).backward()
    assert position.grad[0, 0] < 0  # descending the loss raises it towards +1
    # far on the right side: saturating is right, no pull back
    position = torch.tensor([[3.0, 0.0, -0.5]], requires_grad=True)
    action = torch.cat([position.clamp(-1, 1), target[:, 3:]], -1)
    loss = prior_loss(action, position, target)
    loss.backward()
    assert loss == 0 and position.grad[0, 0] == 0


def test_prior_learns_a_waypoint_above_the_object():
    """The expert's approach: clamp(o_obj + 1 unit up) — the form the prior can represent exactly."""
    torch.manual_seed(0)
    prior = PointerActionPrior(8)
    opt = torch.optim.Adam(prior.parameters(), lr=3e-3)
    for _ in range(300):
        offset = torch.randn(64, 6) * 2
        target = torch.zeros(64, 7)
        target[:, :3] = (offset[:, :3] + torch.tensor([0, 0, 1.0])).clamp(-1, 1)
        out = prior(_td(offset, dim=8))
        loss = prior_loss(out[PRIOR], out["policy", "prior_position"], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss < 0.01


def test_classified_gripper_acts_saturated_and_its_loss_is_the_bce():
    prior = PointerActionPrior(16, gripper="classify")
    with torch.no_grad():
        prior.net[-1].bias[-1] = -0.01  # a logit just below 0 -> closed
    out = prior(_td(torch.randn(4, 6)))
    assert out[GRIPPER_LOGIT].shape == (4, 1) and GRIPPER_LOGIT in prior.out_keys
    torch.testing.assert_close(out[PRIOR][:, -1], -torch.ones(4))
    target = out[PRIOR].detach().clone()
    target[:, -1] = torch.tensor([1.0, -1.0, 1.0, -1.0])
    logit = torch.tensor([[-0.01], [-0.01], [-0.01], [-0.01]], requires_grad=True)
    loss = prior_loss(out[PRIOR].detach(), out["policy", "prior_position"].detach(), target, gripper_logit=logit)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logit, torch.tensor([[1.0], [0.0], [1.0], [0.0]]))
    torch.testing.assert_close(loss, bce / 7)  # the other six dims are exact
    loss.backward()
    assert (logit.grad[[0, 2]] < 0).all() and (logit.grad[[1, 3]] > 0).all()  # towards open / closed
    with pytest.raises(ValueError, match="gripper must be one of"):
        PointerActionPrior(16, gripper="threshold")


def test_classified_gripper_learns_a_sharp_switch_the_regression_blurs():
    """The expert closes within ~1 cm of the object: a label that flips over a short distance. The
    class keeps the command at +-1 on both sides; the regression's tanh passes through values in between."""
    torch.manual_seed(0)
    fitted = {}
    for mode in ("regress", "classify"):
        prior = PointerActionPrior(8, gripper=mode)
        opt = torch.optim.Adam(prior.parameters(), lr=3e-3)
        for _ in range(300):
            offset = torch.randn(128, 6) * 0.3
            target = torch.zeros(128, 7)
            target[:, :3] = offset[:, :3].clamp(-1, 1)
            target[:, 6] = torch.where(offset[:, :3].norm(dim=-1) < 0.3, -1.0, 1.0)  # closed within 3 cm
            out = prior(_td(offset, dim=8))
            loss = prior_loss(out[PRIOR], out["policy", "prior_position"], target, gripper_logit=out.get(GRIPPER_LOGIT, None))
            opt.zero_grad()
            loss.backward()
            opt.step()
        offset = torch.randn(512, 6) * 0.3
        with torch.no_grad():
            fitted[mode] = (prior(_td(offset, dim=8))[PRIOR][:, 6], torch.where(offset[:, :3].norm(dim=-1) < 0.3, -1.0, 1.0))
    grip, label = fitted["classify"]
    assert grip.abs().eq(1).all() and (grip == label).float().mean() > 0.9
    grip, label = fitted["regress"]
    assert (grip.abs() < 0.9).float().mean() > (fitted["classify"][0].abs() < 0.9).float().mean()


def test_teacher_offsets_train_on_the_labels_and_act_on_the_pointer():
    prior = PointerActionPrior(8, teacher_offsets=True)
    pointer, label = torch.full((2, 6), 0.5), torch.full((2, 6), -0.5)
    td = _td(pointer, dim=8).set("target_offset", label)
    torch.testing.assert_close(prior.train()(td)[PRIOR][:, :3], label[:, :3])  # the initial prior heads for its offsets
    torch.testing.assert_close(prior.eval()(td)[PRIOR][:, :3], pointer[:, :3])
    with pytest.raises(KeyError, match="labelled offsets 'target_offset'"):
        prior.train()(_td(pointer, dim=8))


def test_teacher_offsets_keep_the_prior_from_ignoring_a_noisy_pointer():
    """Beside the cube the true offsets vary by millimetres and the pointer errs by a centimetre. Fitted on
    the pointer's offsets, the regression shrinks its response to them (errors in variables); fitted on
    the labels, it follows a 2 cm offset as the expert does."""
    torch.manual_seed(0)
    response = {}
    for teacher in (False, True):
        prior = PointerActionPrior(8, teacher_offsets=teacher).train()
        opt = torch.optim.Adam(prior.parameters(), lr=3e-3)
        context = torch.zeros(256, 8)
        for _ in range(300):
            true = torch.randn(256, 6) * 0.05
            td = TensorDict({("policy", "context"): context, ("policy", "target_offset"): true + torch.randn(256, 6) * 0.1,
                             "target_offset": true}, [256])
            target = torch.zeros(256, 7)
            target[:, :3] = true[:, :3]  # the expert: clamp(o_obj)
            out = prior(td)
            loss = prior_loss(out[PRIOR], out["policy", "prior_position"], target)
            opt.zero_grad()
            loss.backward()
            opt.step()
        offset = torch.zeros(1, 6)
        offset[0, 1] = 0.2  # the pointer says: 2 cm to the left
        with torch.no_grad():
            response[teacher] = float(prior.eval()(TensorDict({("policy", "context"): torch.zeros(1, 8),
                                                                ("policy", "target_offset"): offset}, [1]))[PRIOR][0, 1])
    assert response[True] > 0.15 and response[False] < 0.1, response


def test_primitives_are_the_experts_own_position_actions():
    """On the true offsets each primitive is the HiddenBin expert's position action of its phase."""
    from gm_rl.envs.experts import primitives as P
    from gm_rl.envs.experts.hidden_bin import touch
    from gm_rl.modules.action_prior import primitive_actions
    from gm_rl.modules.target_head import target_offsets

    torch.manual_seed(0)
    b = 64
    down = torch.tensor([0.0, 1.0, 0.0, 0.0]).expand(b, 4)  # TCP pointing down
    tcp = torch.cat([torch.rand(b, 3) * torch.tensor([0.3, 0.4, 0.2]) + torch.tensor([-0.15, -0.2, 0.02]), down], -1)
    obj = torch.cat([tcp[:, :3] + torch.randn(b, 3) * 0.05, torch.tensor([1.0, 0, 0, 0]).expand(b, 4)], -1)
    goal = tcp[:, :3] + torch.randn(b, 3) * 0.1
    prims = primitive_actions(target_offsets(obj, goal, tcp[:, :3]))
    approach = P.pick_place(tcp, obj, goal, torch.zeros(b, dtype=torch.bool), funnel=True)
    carry = P.pick_place(tcp, obj, goal, torch.ones(b, dtype=torch.bool), funnel=True)
    torch.testing.assert_close(prims[:, 0], approach[:, :3])
    away = (obj[:, :3] - goal).norm(dim=-1) > 0.012  # (at the goal the carry releases)
    torch.testing.assert_close(prims[away, 1], carry[away, :3])
    torch.testing.assert_close(prims[:, 2], touch(tcp, goal, funnel=True)[:, :3])
    assert (prims[:, 3] == torch.tensor([0.0, 0.0, 1.0])).all() and (prims[:, 4] == 0).all()


def test_primitives_prior_learns_to_pick_the_phase():
    """The mixture learns from the context which primitive runs; its action is then the primitive's."""
    from gm_rl.modules.action_prior import primitive_actions

    torch.manual_seed(0)
    prior = PointerActionPrior(8, form="primitives")
    assert "mix" in dict(prior.named_children())
    opt = torch.optim.Adam(prior.parameters(), lr=1e-2)
    for _ in range(200):
        offset = torch.randn(64, 6)
        phase = torch.randint(0, 3, (64,))
        context = torch.nn.functional.one_hot(phase, 8).float()  # the context names the phase
        target = torch.zeros(64, 7)
        target[:, :3] = primitive_actions(offset)[torch.arange(64), phase]
        out = prior(TensorDict({("policy", "context"): context, ("policy", "target_offset"): offset}, [64]))
        loss = prior_loss(out[PRIOR], out["policy", "prior_position"], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss < 0.01
    with pytest.raises(ValueError, match="form must be one of"):
        PointerActionPrior(8, form="waypoints")


@pytest.mark.parametrize("with_prior", [False, True])
def test_diffusion_head_residual_mode_adds_the_prior_back(with_prior):
    torch.manual_seed(0)
    head = DiffusionActionHead(8, horizon=2, action_dim=7, hidden=32, prior_key=PRIOR if with_prior else None)
    td = TensorDict({("policy", "context"): torch.randn(3, 8), PRIOR: torch.full((3, 7), 0.9)}, [3])
    assert (PRIOR in head.in_keys) == with_prior
    head(td)
    chunk = td["policy", "action_chunk"]
    assert chunk.shape == (3, 2, 7) and chunk.abs().max() <= 1.0
    if with_prior:  # an untrained residual of about +-1 around 0.9, clamped at 1
        assert chunk.mean() > 0.3
    if with_prior:  # the prior alone (policy.residual=False): deterministic
        head.sample_residual = False
        torch.testing.assert_close(head(td.clone())["action"], td[PRIOR])
    # the loss is on the residual: a target equal to the prior is a zero residual
    target = td[PRIOR].unsqueeze(1).expand(3, 2, 7)
    loss = head.loss(td["policy", "context"], target, prior=td[PRIOR] if with_prior else None)
    assert torch.isfinite(loss)


def test_make_policy_inserts_the_prior_only_with_the_pointer():
    from gm_rl.config import get_config
    from gm_rl.policy import make_policy

    policy = make_policy(get_config("tiny").replace(**{"policy.action_prior": "pointer"}))
    names = [type(m).__name__ for m in policy.module]
    assert names.index("TargetPointer") < names.index("PointerActionPrior") < names.index("DiffusionActionHead")
    with pytest.raises(ValueError, match="action_prior='pointer'"):
        make_policy(get_config("tiny").replace(**{"policy.action_prior": "pointer", "policy.target_head": "mlp"}))
    with pytest.raises(ValueError, match="action_prior"):
        make_policy(get_config("tiny").replace(**{"policy.action_prior": "waypoint"}))
    with pytest.raises(ValueError, match="PolicyConfig.prior_gripper must be one of"):
        make_policy(get_config("tiny").replace(**{"policy.action_prior": "pointer", "policy.prior_gripper": "sign"}))
    classify = make_policy(get_config("tiny").replace(**{"policy.action_prior": "pointer", "policy.prior_gripper": "classify"}))
    assert [m.gripper for m in classify.module if isinstance(m, PointerActionPrior)] == ["classify"]


def test_a_policy_with_a_prior_starts_from_a_checkpoint_without_one(tmp_path):
    from gm_rl.checkpoint import save_checkpoint
    from gm_rl.config import as_dict, get_config
    from gm_rl.modules.backbone import Backbone
    from gm_rl.policy import find_module, init_from_checkpoint, make_policy

    cfg = get_config("tiny")
    torch.manual_seed(0)
    source = make_policy(cfg)
    save_checkpoint(dict(policy=source.state_dict(), config=as_dict(cfg)), str(tmp_path / "c.pt"))
    torch.manual_seed(1)
    target = make_policy(cfg.replace(**{"policy.action_prior": "pointer"}))
    assert init_from_checkpoint(target, str(tmp_path / "c.pt")) == ["PointerActionPrior"]
    for a, b in zip(find_module(source, Backbone).parameters(), find_module(target, Backbone).parameters()):
        torch.testing.assert_close(a, b)
    wider = make_policy(cfg.replace(**{"uma.llm_dim": 32}))
    with pytest.raises(ValueError, match="does not fit"):
        init_from_checkpoint(wider, str(tmp_path / "c.pt"))
    # a sub-module a config switch adds keeps its init; the rest of its module loads
    related = make_policy(cfg.replace(**{"policy.pointer_relation": True}))
    assert init_from_checkpoint(related, str(tmp_path / "c.pt")) == ["TargetPointer.relation"]
    from gm_rl.modules.target_head import TargetPointer
    torch.testing.assert_close(find_module(related, TargetPointer).query.weight, find_module(source, TargetPointer).query.weight)
    save_checkpoint(dict(policy=related.state_dict(), config=as_dict(cfg.replace(**{"policy.pointer_relation": True}))),
                    str(tmp_path / "r.pt"))
    with pytest.raises(ValueError, match="parameters this policy lacks"):  # the other way round is refused
        init_from_checkpoint(source, str(tmp_path / "r.pt"))


def test_load_parts_puts_a_separately_fitted_write_stream_into_a_policy(tmp_path):
    """``load_parts`` copies only the named entries (a decoupled write stream) and names what does not fit."""
    from gm_rl.checkpoint import save_checkpoint
    from gm_rl.config import as_dict, get_config
    from gm_rl.policy import load_parts, make_policy

    cfg = get_config("tiny").replace(**{"uma.readout": "decoupled"})
    torch.manual_seed(0)
    stream = make_policy(cfg)
    save_checkpoint(dict(policy=stream.state_dict(), config=as_dict(cfg)), str(tmp_path / "s.pt"))
    torch.manual_seed(1)
    policy = make_policy(cfg)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    parts = ["module.3.writer.", "module.3.uma.match"]
    copied = load_parts(policy, str(tmp_path / "s.pt"), parts)
    assert copied and all(any(p in k for p in parts) for k in copied)
    assert any("match_layers" in k for k in copied) and not any("read_layers" in k for k in copied)
    theirs, mine = stream.state_dict(), policy.state_dict()
    for key, value in mine.items():
        expected = theirs[key] if key in copied else before[key]
        torch.testing.assert_close(value, expected, msg=key)
    with pytest.raises(ValueError, match="no entry of its policy's state contains"):
        load_parts(policy, str(tmp_path / "s.pt"), ["module.3.writer.", "no_such_module"])
    wider = make_policy(cfg.replace(**{"uma.eta_hidden": 16}))
    with pytest.raises(ValueError, match="does not fit this policy's"):
        load_parts(wider, str(tmp_path / "s.pt"), ["module.3.writer.mlp_eta"])


def test_dagger_rollouts_take_the_training_overrides():
    import sys

    sys.path.insert(0, "recipes")
    from dagger import learner_overrides

    assert learner_overrides(["--no-wandb", "--set", "policy.residual=False", "--extra-data", "a,b", "--set", "x.y=1"]) \
        == ["policy.residual=False", "x.y=1"]


def test_state_prior_reads_the_state_and_task_not_the_backbone_context():
    from gm_rl.config import get_config
    from gm_rl.modules.action_prior import StateActionPrior
    from gm_rl.policy import find_module, make_policy

    prior = StateActionPrior(8, text_dim=6, time_bands=2, t_max=50, subtask_key=("task", "subtask"))
    assert ("policy", "context") not in prior.in_keys
    td = TensorDict({("policy", "z_s"): torch.randn(3, 1, 8), ("task", "text_embedding"): torch.randn(3, 6),
                     ("task", "subtask"): torch.zeros(3, 1, dtype=torch.int64),
                     ("policy", "target_offset"): torch.randn(3, 6)}, [3])
    out = prior(td)
    # it starts like PointerActionPrior: head for the object
    torch.testing.assert_close(out[PRIOR][:, :3], td["policy", "target_offset"][:, :3].clamp(-1, 1))
    td2 = td.clone().set(("policy", "context"), torch.randn(3, 8))  # a context it must not read
    torch.testing.assert_close(prior(td2)[PRIOR], out[PRIOR])
    # the prior depends on the state: train it to read the sub-task index
    opt = torch.optim.Adam(prior.parameters(), lr=1e-2)
    tau = torch.tensor([[0], [1], [0]])
    td.set(("task", "subtask"), tau)
    target = torch.zeros(3, 7)
    target[:, 6] = tau.reshape(-1).float() * 2 - 1  # gripper: open at sub-task 1, closed at 0
    for _ in range(200):
        out = prior(td)
        loss = prior_loss(out[PRIOR], out["policy", "prior_position"], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert (prior(td)[PRIOR][:, 6] * target[:, 6] > 0.5).all()
    policy = make_policy(get_config("tiny").replace(**{"policy.action_prior": "pointer", "policy.prior_context": "state"}))
    assert isinstance(find_module(policy, PointerActionPrior), StateActionPrior)
    with pytest.raises(ValueError, match="prior_context"):
        make_policy(get_config("tiny").replace(**{"policy.action_prior": "pointer", "policy.prior_context": "images"}))

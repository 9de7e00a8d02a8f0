"""The grounding auxiliary's pure parts: labels, the pointer's slot label and its loss."""
import torch

from gm_rl.modules.target_head import TargetPointer, goal_slot, looks_apart, pointer_loss, target_offsets, target_slot


def test_target_slot_is_the_token_holding_most_of_the_named_object():
    # two objects; object 1 (body 2) is the target; its Gaussians sit mostly in slot 3
    object_pose = torch.tensor([[[0.0, 0, 0, 1, 0, 0, 0], [0.3, 0, 0, 1, 0, 0, 0]]]).expand(2, 2, 7)
    target_pose = object_pose[:, 1]
    body = torch.tensor([[0, 1, 2, 2, 2, 2], [0, 1, 1, 1, 0, 0]])  # step 1: the target is not seen
    group = torch.tensor([[0, 1, 3, 3, 2, -1], [0, 1, 1, 1, 0, 0]])
    assert target_slot(group, body, object_pose, target_pose, 4).tolist() == [3, -1]


def test_target_offsets_are_in_controller_steps_and_clipped():
    out = target_offsets(torch.tensor([0.1, 0.0, 0.0, 1, 0, 0, 0]), torch.tensor([2.0, 0.0, 0.0]), torch.zeros(3))
    torch.testing.assert_close(out, torch.tensor([1.0, 0, 0, 5.0, 0, 0]))


def _three_tokens(centroid, mask, count, group):
    """One frame of 3 object tokens (metres, the TCP at the origin) over 5 live Gaussians."""
    from tensordict import TensorDict

    return TensorDict({
        ("uma", "q_obs"): torch.randn(1, 3, 16), ("objects", "centroid"): torch.tensor([centroid]),
        ("objects", "mask"): torch.tensor([mask]), ("objects", "count"): torch.tensor([count]),
        ("live", "color"): torch.rand(1, 5, 3), ("live", "group"): torch.tensor([group]),
        ("obs", "proprio"): torch.zeros(1, 25), ("task", "text_embedding"): torch.randn(1, 8),
        ("task", "subtask"): torch.zeros(1, 1, dtype=torch.int64),
    }, [1])


def test_pointer_offsets_follow_the_chosen_token_and_the_loss_rewards_the_right_choice():
    torch.manual_seed(0)
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"))
    td = _three_tokens([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [9.0, 9.0, 9.0]], [True, True, False], [4, 9, 0], [0, 0, 1, 1, -1])
    pointer(td)
    att = td["policy", "target_attention"]
    assert att[0, :, 2].abs().max() < 1e-6  # a masked token is never chosen
    expected = att[0, 0, 0] * torch.tensor([1.0, 0, 0]) + att[0, 0, 1] * torch.tensor([0, 2.0, 0])
    torch.testing.assert_close(td["policy", "target_offset"][0, :3], expected)  # correction starts at zero
    assert td["policy", "z_target"].shape == (1, 1, 16)
    label, mask = torch.tensor([[1.0, 0, 0, 0, 0, 0]]), torch.ones(1, dtype=torch.bool)
    right = torch.tensor([[[1.0, 0, 0], [0.5, 0.5, 0]]])
    wrong = torch.tensor([[[0.0, 1.0, 0], [0.5, 0.5, 0]]])
    pred = td["policy", "target_offset"].detach()
    assert pointer_loss(pred, label, right, torch.tensor([0]), mask) < pointer_loss(pred, label, wrong, torch.tensor([0]), mask)
    # no slot label this step: only the regression counts
    torch.testing.assert_close(pointer_loss(pred, label, wrong, torch.tensor([-1]), mask),
                               pointer_loss(pred, label, right, torch.tensor([-1]), mask))


def test_goal_slot_is_the_nearest_valid_token_but_the_excluded_and_none_beyond_the_radius():
    centroid = torch.tensor([[0.0, 0, 0], [0.3, 0, 0.05], [0.31, 0, 0.0], [0.3, 0.0, 0.02]]).expand(4, 4, 3)
    mask = torch.tensor([[True, True, True, True], [True, True, False, True], [True, True, True, True],
                         [True, False, False, False]])
    goal = torch.tensor([0.3, 0.0, 0.02]).expand(4, 3)
    exclude = torch.tensor([-1, -1, 3, -1])  # step 2: token 3 (on the goal point) is the held object
    assert goal_slot(centroid, mask, goal, exclude).tolist() == [3, 3, 2, -1]  # step 3: only token 0, 30 cm away
    assert goal_slot(centroid, mask, goal, exclude, radius=0.5).tolist()[3] == 0


def test_pointer_loss_goal_label_rewards_the_right_goal_token():
    pred, label, mask = torch.zeros(1, 6), torch.zeros(1, 6), torch.ones(1, dtype=torch.bool)
    right = torch.tensor([[[1.0, 0, 0], [0.0, 0.9, 0.1]]])
    wrong = torch.tensor([[[1.0, 0, 0], [0.0, 0.1, 0.9]]])
    slot = torch.tensor([0])
    assert pointer_loss(pred, label, right, slot, mask, goal=torch.tensor([1])) < pointer_loss(
        pred, label, wrong, slot, mask, goal=torch.tensor([1]))
    # without a goal label (None, or -1 this step) the goal pointer's choice costs nothing
    for goal in (None, torch.tensor([-1])):
        torch.testing.assert_close(pointer_loss(pred, label, right, slot, mask, goal=goal),
                                   pointer_loss(pred, label, wrong, slot, mask, goal=goal))


def _twin_scenes(b: int, generator: torch.Generator):
    """b scenes of 3 tokens: two identical-looking cubes (0, 1) and a distinct marker (2) with a
    distinctive q_obs, placed at random; the label is the cube nearer to the marker."""
    from tensordict import TensorDict

    centroid = torch.rand(b, 3, 3, generator=generator) * 0.5
    centroid[..., 2] = 0.02
    q_obs = torch.zeros(b, 3, 16)
    q_obs[:, 2, 0] = 3.0  # the marker, findable by the goal pointer's full-token key
    color = torch.tensor([0.9, 0.1, 0.1]).repeat(b, 6, 1)
    color[:, 4:] = torch.tensor([0.1, 0.9, 0.1])
    td = TensorDict({
        ("uma", "q_obs"): q_obs, ("objects", "centroid"): centroid,
        ("objects", "mask"): torch.ones(b, 3, dtype=torch.bool), ("objects", "count"): torch.full((b, 3), 2),
        ("live", "color"): color, ("live", "group"): torch.tensor([0, 0, 1, 1, 2, 2]).repeat(b, 1),
        ("obs", "proprio"): torch.zeros(b, 25), ("task", "text_embedding"): torch.ones(b, 8),
        ("task", "subtask"): torch.zeros(b, 1, dtype=torch.int64),
    }, [b])
    near = (centroid[:, :2, :2] - centroid[:, 2:, :2]).norm(dim=-1).argmin(-1)
    return td, near


def test_pointer_relation_tells_identical_cubes_apart_by_their_distance_to_the_goal():
    """Looks alone cannot choose between two identical cubes; with ``relation=True`` the object keys
    see each token's distance to the chosen goal and learn "the one nearer to the marker"."""
    accuracy = {}
    for relation in (False, True):
        torch.manual_seed(0)
        pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"),
                                relation=relation)
        optimizer = torch.optim.Adam(pointer.parameters(), lr=1e-2)
        generator = torch.Generator().manual_seed(0)
        for _ in range(300):
            td, near = _twin_scenes(64, generator)
            att = pointer(td)["policy", "target_attention"]
            goal = torch.full_like(near, 2)
            loss = -(att[:, 0].gather(1, near[:, None]) + 1e-6).log().mean() - (att[:, 1, 2] + 1e-6).log().mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        td, near = _twin_scenes(512, torch.Generator().manual_seed(1))
        with torch.no_grad():
            att = pointer(td)["policy", "target_attention"]
        assert (att[:, 1].argmax(-1) == goal[0]).all()  # the goal is found either way
        accuracy[relation] = float((att[:, 0, :2].argmax(-1) == near).float().mean())
    assert accuracy[False] < 0.7 and accuracy[True] > 0.9, accuracy


def test_pointer_relation_starts_as_the_appearance_only_pointer():
    torch.manual_seed(0)
    plain = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"))
    torch.manual_seed(0)
    related = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"), relation=True,
                            goal_looks=True)
    related.load_state_dict(plain.state_dict(), strict=False)
    td, _ = _twin_scenes(4, torch.Generator().manual_seed(0))
    a, b = plain(td.clone()), related(td.clone())
    for key in (("policy", "target_offset"), ("policy", "target_attention"), ("policy", "z_target")):
        torch.testing.assert_close(a[key], b[key])


def test_make_policy_picks_the_grounding_head():
    from gm_rl.config import get_config
    from gm_rl.modules.target_head import TargetHead
    from gm_rl.policy import make_policy

    def heads(**overrides):
        policy = make_policy(get_config("tiny").replace(**overrides))
        return [type(m).__name__ for m in policy.module if isinstance(m, (TargetHead, TargetPointer))]

    assert heads() == ["TargetPointer"]  # the default
    assert heads(**{"policy.target_head": "mlp"}) == ["TargetHead"]
    assert heads(**{"policy.memory_type": "token2d"}) == ["TargetPointer"]  # the frame's objects still are Gaussians
    assert heads(**{"policy.lambda_target": 0.0}) == []


def test_hard_pointer_takes_its_best_token_at_inference_and_keeps_the_softmax_in_training():
    torch.manual_seed(0)
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"), hard=True)
    td = _three_tokens([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.4]], [True, True, True], [4, 9, 3], [0, 0, 1, 2, -1])
    soft = pointer.train()(td.clone())["policy", "target_attention"]
    assert (soft > 0).all() and (soft < 1).all()
    hard = pointer.eval()(td.clone())
    att = hard["policy", "target_attention"]
    torch.testing.assert_close(att.argmax(-1), soft.argmax(-1))
    assert set(att.flatten().tolist()) == {0.0, 1.0}
    centroid = td["objects", "centroid"][0] / 0.1  # the TCP sits at the origin
    torch.testing.assert_close(hard["policy", "target_offset"][0, :3], centroid[soft[0, 0].argmax()])


def test_hue_features_separate_shaded_yellow_from_orange_and_ignore_brightness():
    from gm_rl.modules.target_head import hue_features

    yellow, orange = torch.tensor([0.72, 0.68, 0.26]), torch.tensor([0.76, 0.56, 0.20])  # as rendered
    angle = lambda c: torch.atan2(hue_features(c)[1], hue_features(c)[0])  # noqa: E731
    assert angle(yellow) - angle(orange) > 0.25  # about 16 degrees apart
    torch.testing.assert_close(angle(yellow * 0.6), angle(yellow))  # shading scales brightness, not hue
    grey = hue_features(torch.tensor([0.5, 0.5, 0.5]))
    torch.testing.assert_close(grey, torch.tensor([0.0, 0.0, 0.0, 0.5]))  # no hue without chroma


def _plain_and_switched(**switch):
    """A pointer and one with a zero-initialised switch on, loaded with the first's weights."""
    torch.manual_seed(0)
    plain = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"))
    torch.manual_seed(0)
    switched = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"), **switch)
    switched.load_state_dict(plain.state_dict(), strict=False)
    return plain, switched


def test_hue_switch_starts_as_the_pointer_without_it():
    plain, hued = _plain_and_switched(hue=True)
    td, _ = _twin_scenes(4, torch.Generator().manual_seed(0))
    torch.testing.assert_close(hued(td.clone())["policy", "target_attention"], plain(td.clone())["policy", "target_attention"])


def _three_token_steps(b: int):
    """b random steps with three object tokens of two Gaussians each, tau 0."""
    from tensordict import TensorDict

    return TensorDict({
        ("uma", "q_obs"): torch.randn(b, 3, 16) * 3, ("objects", "centroid"): torch.rand(b, 3, 3),
        ("objects", "mask"): torch.ones(b, 3, dtype=torch.bool), ("objects", "count"): torch.full((b, 3), 2),
        ("live", "color"): torch.rand(b, 6, 3), ("live", "group"): torch.tensor([0, 0, 1, 1, 2, 2]).repeat(b, 1),
        ("obs", "proprio"): torch.zeros(b, 25), ("task", "text_embedding"): torch.randn(b, 8),
        ("task", "subtask"): torch.zeros(b, 1, dtype=torch.int64),
    }, [b])


def test_goal_token_dropout_drops_the_token_term_of_a_share_of_training_samples_only():
    import pytest

    with pytest.raises(ValueError, match="goal_looks"):
        TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_token_dropout=0.5)
    torch.manual_seed(0)
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"),
                            goal_looks=True, goal_token_dropout=0.5)
    b = 400
    td = _three_token_steps(b)
    # the looks term starts at zero, so a dropped sample's goal keys are all zero: a uniform goal attention
    uniform = lambda: (pointer(td.clone())["policy", "target_attention"][:, 1] - 1 / 3).abs().amax(-1) < 1e-6  # noqa: E731
    share = uniform().float().mean()
    assert 0.4 < share < 0.6
    pointer.eval()
    assert not uniform().any()


def test_goal_dropout_aux_feeds_the_looks_only_goal_to_a_loss_and_drops_nothing_that_acts():
    import pytest

    with pytest.raises(ValueError, match="goal_token_dropout"):
        TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_looks=True, goal_dropout_aux=True)
    torch.manual_seed(0)
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"),
                            goal_looks=True, goal_token_dropout=0.5, goal_dropout_aux=True)
    b = 200
    td = _three_token_steps(b)
    out = pointer(td.clone())
    # the looks start at zero: the looks-only goal is uniform, the acting goal never is
    torch.testing.assert_close(out["policy", "goal_attention_looks"], torch.full((b, 3), 1 / 3))
    assert ((out["policy", "target_attention"][:, 1] - 1 / 3).abs().amax(-1) > 1e-6).all()
    pointer.eval()
    assert ("policy", "goal_attention_looks") not in pointer(td.clone()).keys(True)
    # its cross-entropy joins the pointer loss times the weight
    pred, label, mask = torch.zeros(b, 6), torch.zeros(b, 6), torch.ones(b, dtype=torch.bool)
    goal = torch.zeros(b, dtype=torch.int64)
    args = (pred, label, out["policy", "target_attention"], None, mask)
    base = pointer_loss(*args, goal=goal)
    with_looks = pointer_loss(*args, goal=goal, goal_looks=out["policy", "goal_attention_looks"], looks_weight=0.5)
    torch.testing.assert_close(with_looks - base, torch.tensor(0.5 * torch.log(torch.tensor(3.0)).item()), atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="goal labels"):
        pointer_loss(*args, goal_looks=out["policy", "goal_attention_looks"])


def test_looks_apart_keeps_a_goal_only_where_no_other_token_looks_like_it():
    colour = torch.tensor([[[0.9, 0.1, 0.1], [0.5, 0.5, 0.5], [0.5, 0.5, 0.52], [0.1, 0.9, 0.1]]]).repeat(4, 1, 1)
    centroid = torch.zeros(4, 4, 3)
    mask = torch.ones(4, 4, dtype=torch.bool)
    slot = torch.tensor([0, 1, 3, -1])  # a red marker, one of two grey bins, a green token, no label
    assert looks_apart(colour, centroid, mask, slot).tolist() == [True, False, True, False]
    mask[:, 2] = False  # its twin out of view: the grey bin is now the only grey token
    assert looks_apart(colour, centroid, mask, slot).tolist() == [True, True, True, False]
    centroid[:, 3, 2] = 0.0  # a green cube at table height beside a green marker: height tells them apart
    colour[:, 0] = torch.tensor([0.1, 0.9, 0.1])
    centroid[:, 0, 2] = 0.03
    assert looks_apart(colour, centroid, mask, torch.tensor([3, 3, 3, 3])).all()


def _colour_scenes(b: int, generator: torch.Generator):
    """b scenes of 3 tokens with 3 of 4 palette colours at random places (2 live Gaussians each) and a
    text embedding naming one of the scene's colours: the goal is the token of that colour."""
    from tensordict import TensorDict

    palette = torch.tensor([[0.85, 0.3, 0.3], [0.3, 0.75, 0.4], [0.3, 0.5, 0.85], [0.9, 0.65, 0.25]])
    picks = torch.stack([torch.randperm(4, generator=generator)[:3] for _ in range(b)])  # [b,3]
    goal = torch.randint(3, (b,), generator=generator)
    named = picks.gather(1, goal[:, None]).squeeze(1)
    text = torch.nn.functional.one_hot(named, 8).float() + 0.05 * torch.randn(b, 8, generator=generator)
    td = TensorDict({
        ("uma", "q_obs"): torch.randn(b, 3, 16, generator=generator), ("objects", "centroid"): torch.rand(b, 3, 3, generator=generator),
        ("objects", "mask"): torch.ones(b, 3, dtype=torch.bool), ("objects", "count"): torch.full((b, 3), 2),
        ("live", "color"): palette[picks].repeat_interleave(2, dim=1), ("live", "group"): torch.tensor([0, 0, 1, 1, 2, 2]).repeat(b, 1),
        ("obs", "proprio"): torch.zeros(b, 25), ("task", "text_embedding"): text,
        ("task", "subtask"): torch.zeros(b, 1, dtype=torch.int64),
    }, [b])
    return td, goal


def _fit_goal(pointer, head, scenes, steps: int = 150):
    """Fit ``head``'s parameters alone on the goal cross-entropy over ``scenes(64, generator)`` batches."""
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        td, label = scenes(64, gen)
        att = pointer(td)["policy", "target_attention"][:, 1]
        loss = -(att.gather(1, label[:, None]) + 1e-6).log().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_goal_colour_learns_the_named_colour_on_new_layouts_and_starts_without_effect():
    plain, pointer = _plain_and_switched(goal_colour=True)
    test, goal = _colour_scenes(300, torch.Generator().manual_seed(1))
    torch.testing.assert_close(pointer(test.clone())["policy", "target_attention"], plain(test.clone())["policy", "target_attention"])
    _fit_goal(pointer, pointer.goal_colour, _colour_scenes)  # only the colour match learns
    chosen = pointer(test.clone())["policy", "target_attention"][:, 1].argmax(-1)
    assert (chosen == goal).float().mean() > 0.9


def test_goal_colour_standardises_the_instruction_with_the_training_statistics():
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_colour=True)
    emb = torch.randn(50, 8) * 0.01 + 3.0  # near-identical sentence embeddings
    pointer.set_text_statistics(emb)
    torch.testing.assert_close(pointer.text_mean, emb.mean(0))
    standard = (emb - pointer.text_mean) / pointer.text_std
    torch.testing.assert_close(standard.std(0), torch.ones(8))
    TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100).set_text_statistics(emb)  # no colour head: nothing to set


def test_a_goal_colour_checkpoint_without_text_statistics_loads_as_unstandardised():
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_colour=True)
    old = {k: v for k, v in pointer.state_dict().items() if not k.startswith("text_")}
    fresh = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_colour=True)
    fresh.set_text_statistics(torch.randn(20, 8))
    fresh.load_state_dict(old)  # strict: the statistics are filled in
    assert torch.equal(fresh.text_mean, torch.zeros(8)) and torch.equal(fresh.text_std, torch.ones(8))


def test_memory_colour_cue_finds_the_wanted_colour_under_a_token_only():
    from gm_rl.modules.target_head import memory_colour_cue

    lids = torch.tensor([[[0.05, 0.17, 0.075], [0.05, -0.17, 0.075]]])  # [1,2,3]
    red, grey = [0.8, 0.1, 0.1], [0.6, 0.6, 0.6]
    mean = torch.tensor([[[0.05, 0.17, 0.08], [0.05, -0.17, 0.08], [0.07, 0.15, 0.03], [0.05, -0.17, 0.3]]])
    colour = torch.tensor([[grey, grey, red, red]])  # the red cube in the left bin; a red Gaussian far above the right lid
    want = torch.tensor([red])
    cue = memory_colour_cue(mean, colour, torch.ones(1, 4), lids, want)
    assert cue[0, 0] > 0.4 and cue[0, 1] < 0.1  # the right lid's share comes from its grey Gaussian alone
    gone = memory_colour_cue(mean, colour, torch.tensor([[1.0, 1.0, 0.0, 1.0]]), lids, want)  # the cube's Gaussian pruned
    assert gone[0, 0] < 0.1


def _hidden_cube_scenes(b: int, generator: torch.Generator):
    """b scenes of two identical lid tokens (same looks, same UMA token) and a memory holding a cube of
    the named colour (one of 4) under one of them, grey Gaussians over both: the goal is that lid."""
    from tensordict import TensorDict

    palette = torch.tensor([[0.85, 0.3, 0.3], [0.3, 0.75, 0.4], [0.3, 0.5, 0.85], [0.9, 0.65, 0.25]])
    named = torch.randint(4, (b,), generator=generator)
    goal = torch.randint(2, (b,), generator=generator)
    y = 0.15 + 0.04 * torch.rand(b, 2, generator=generator)
    lids = torch.stack([torch.full((b,), 0.06), y[:, 0], torch.full((b,), 0.075)], -1)
    lids = torch.stack([lids, lids * torch.tensor([1.0, -1.0, 1.0])], 1)  # [b,2,3]: left and right
    lids[:, 1, 1] = -y[:, 1]
    cube = lids.gather(1, goal.view(b, 1, 1).expand(b, 1, 3)).squeeze(1) + torch.tensor([0.01, -0.01, -0.045])
    mean = torch.stack([lids[:, 0], lids[:, 1], cube], 1)  # [b,3,3]
    colour = torch.stack([torch.full((b, 3), 0.6), torch.full((b, 3), 0.6), palette[named]], 1)
    text = torch.nn.functional.one_hot(named, 8).float() + 0.05 * torch.randn(b, 8, generator=generator)
    token = torch.randn(b, 1, 16, generator=generator).expand(b, 2, 16)
    td = TensorDict({
        ("uma", "q_obs"): token, ("objects", "centroid"): lids,
        ("objects", "mask"): torch.ones(b, 2, dtype=torch.bool), ("objects", "count"): torch.full((b, 2), 2),
        ("live", "color"): torch.full((b, 4, 3), 0.6), ("live", "group"): torch.tensor([0, 0, 1, 1]).repeat(b, 1),
        ("obs", "proprio"): torch.zeros(b, 25), ("task", "text_embedding"): text,
        ("task", "subtask"): torch.zeros(b, 1, dtype=torch.int64),
        ("memory", "mean"): mean, ("memory", "color"): colour, ("memory", "existence"): torch.full((b, 3), 0.9),
        ("memory", "valid"): torch.ones(b, 3, dtype=torch.bool),
    }, [b])
    return td, goal


def test_goal_memory_learns_which_lid_hides_the_named_cube_and_starts_near_the_pointer_without_it():
    import pytest

    with pytest.raises(ValueError, match="goal_colour"):
        TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_memory=True)
    torch.manual_seed(0)
    plain = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"), goal_colour=True)
    pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"), goal_colour=True,
                            goal_memory=True)
    pointer.load_state_dict(plain.state_dict(), strict=False)
    test, goal = _hidden_cube_scenes(300, torch.Generator().manual_seed(1))
    att = pointer(test.clone())["policy", "target_attention"][:, 1]
    torch.testing.assert_close(att, plain(test.clone())["policy", "target_attention"][:, 1], atol=0.03, rtol=0)
    empty = test.clone()
    empty.set(("memory", "valid"), torch.zeros(300, 3, dtype=torch.bool))  # an empty memory: no cue at all
    torch.testing.assert_close(pointer(empty)["policy", "target_attention"], plain(empty.clone())["policy", "target_attention"])
    plain_choice = plain(test.clone())["policy", "target_attention"][:, 1].argmax(-1)
    assert ((plain_choice == goal).float().mean() - 0.5).abs() < 0.15  # the lids alone: chance
    _fit_goal(pointer, pointer.goal_memory, _hidden_cube_scenes)  # only the memory cue learns
    chosen = pointer(test.clone())["policy", "target_attention"][:, 1].argmax(-1)
    assert (chosen == goal).float().mean() > 0.9


def test_goal_memory_colour_taught_by_its_label_gets_no_gradient_from_the_goal():
    for labelled in (False, True):
        torch.manual_seed(0)
        pointer = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"), goal_colour=True,
                                goal_memory=True, goal_memory_colour_label=labelled)
        with torch.no_grad():  # a colour already off zero, so that both outputs carry a gradient
            pointer.goal_memory[-1].bias[:3] = 0.5
        td, goal = _hidden_cube_scenes(64, torch.Generator().manual_seed(0))
        att = pointer(td)["policy", "target_attention"][:, 1]
        (-(att.gather(1, goal[:, None]) + 1e-6).log().mean()).backward()
        gate = pointer.goal_memory_gate[-1].bias.grad if labelled else pointer.goal_memory[-1].bias.grad[3:]
        assert gate.abs().sum() > 0  # the gate learns from the goal either way
        # labelled: a gate of its own, so no shared layer through which the goal's loss moves the colour
        assert all(p.grad is None or not p.grad.any() for p in pointer.goal_memory.parameters()) == labelled


def test_a_cue_with_its_own_gate_loads_the_colour_of_a_shared_cue():
    shared = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_colour=True, goal_memory=True)
    with torch.no_grad():
        shared.goal_memory[-1].bias.copy_(torch.tensor([0.1, 0.2, 0.3, 0.4]))
    own = TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, goal_colour=True, goal_memory=True,
                        goal_memory_colour_label=True)
    missing, _ = own.load_state_dict(shared.state_dict(), strict=False)
    assert [k for k in missing if not k.startswith("goal_memory_gate.")] == []
    torch.testing.assert_close(own.goal_memory[-1].bias, torch.tensor([0.1, 0.2, 0.3]))



def test_carried_belief_is_the_best_previous_log_probability_nearby_floored_and_none_across_subtasks():
    from gm_rl.modules.target_head import carried_belief

    centroid = torch.tensor([[[0.0, 0, 0], [0.2, 0, 0], [0.5, 0, 0]]]).expand(2, 3, 3)
    prev = torch.tensor([[[0.01, 0, 0], [0.0, 0.015, 0], [0.21, 0, 0]]]).expand(2, 3, 3)  # token 2 is new
    log_prob = torch.tensor([[[-3.0, -1.0, -0.5], [-0.1, -20.0, -2.0]]]).expand(2, 2, 3)  # [B,P=2,M=3]
    out = carried_belief(centroid, prev, log_prob, torch.tensor([True, False]), radius=0.025, floor=-5.0)
    torch.testing.assert_close(out[0], torch.tensor([[-1.0, -0.5, -5.0], [-0.1, -2.0, -5.0]]))  # best match; new: the floor
    assert out[1].abs().sum() == 0  # the sub-task changed: no history


def _belief_state(td, prev_log_prob, subtask):
    """``td`` with the filter's state: last step's tokens where this step's are, the pointers'
    log-probabilities [B,2,N_o] over them, chosen in tau ``subtask``."""
    td = td.clone()
    td.set(("policy", "pointer_belief"), prev_log_prob)
    td.set(("policy", "pointer_belief_centroid"), td["objects", "centroid"].clone())
    td.set(("policy", "pointer_belief_subtask"), torch.full((td.shape[0], 1), subtask))
    return td


def test_filtered_pointer_weighs_its_previous_belief_at_inference_and_leaves_training_alone():
    torch.manual_seed(0)
    kw = dict(dim=16, text_dim=8, time_bands=4, t_max=100, subtask_key=("task", "subtask"), hard=True)
    plain, filtered = TargetPointer(**kw), TargetPointer(**kw, filter=0.9, filter_radius=0.03)
    filtered.load_state_dict(plain.state_dict())
    td, _ = _twin_scenes(8, torch.Generator().manual_seed(1))
    free = plain.eval()(td.clone())
    choice = free["policy", "target_attention"].argmax(-1)  # [8,2]
    twin = 1 - choice[:, 0]  # the identical cube the pointer did not choose
    # a belief sure of the twin (and of the goal it chose): the twin is kept
    sure = torch.full((8, 2, 3), -10.0)
    sure[torch.arange(8), 0, twin] = 0.0
    sure[torch.arange(8), 1, choice[:, 1]] = 0.0
    out = filtered.eval()(_belief_state(td, sure, 0))
    assert torch.equal(out["policy", "target_attention"].argmax(-1)[:, 0], twin)
    # the next step's state: this step's tokens and the posterior, in this tau
    torch.testing.assert_close(out["next", "policy", "pointer_belief_centroid"], td["objects", "centroid"])
    assert out["next", "policy", "pointer_belief_subtask"].tolist() == [[0]] * 8
    post = out["next", "policy", "pointer_belief"]
    assert post.shape == (8, 2, 3) and torch.equal(post.argmax(-1)[:, 0], twin) and (post <= 0).all()
    # an even belief adds nothing; a belief from another sub-task (or -1, none) is ignored
    even = torch.full((8, 2, 3), -1.0)
    torch.testing.assert_close(filtered(_belief_state(td, even, 0))["policy", "target_offset"], free["policy", "target_offset"])
    assert torch.equal(filtered(_belief_state(td, sure, -1))["policy", "target_attention"].argmax(-1), choice)
    # in training, and on a batch without the state (demonstration steps): the plain pointer
    sticky_train = filtered.train()(_belief_state(td, sure, 0))["policy", "target_attention"]
    torch.testing.assert_close(sticky_train, plain.train()(td.clone())["policy", "target_attention"])
    torch.testing.assert_close(filtered.eval()(td.clone())["policy", "target_attention"], free["policy", "target_attention"])


def test_filtered_pointer_rejects_a_weight_outside_0_1_or_a_radius_of_0():
    kw = dict(dim=16, text_dim=8, time_bands=4, t_max=100)
    for bad, match in (({"filter": -0.1}, "pointer_filter"), ({"filter": 1.0}, "pointer_filter"),
                       ({"filter": 0.5, "filter_radius": 0.0}, "pointer_filter_radius")):
        try:
            TargetPointer(**kw, **bad)
        except ValueError as err:
            assert match in str(err)
        else:
            raise AssertionError(f"{bad} was accepted")


def test_object_colour_learns_the_named_colour_from_its_own_cross_entropy_and_starts_without_effect():
    """The colour-only object attention (written in training) is fitted on the object's token; the
    acting object choice then follows the named colour on new layouts."""
    from gm_rl.modules.target_head import pointer_loss

    plain, pointer = _plain_and_switched(goal_colour=True, object_colour=True)
    test, named = _colour_scenes(300, torch.Generator().manual_seed(1))
    torch.testing.assert_close(pointer(test.clone())["policy", "target_attention"], plain(test.clone())["policy", "target_attention"])
    opt = torch.optim.Adam(pointer.object_colour.parameters(), lr=1e-2)  # only the colour match learns
    gen, every = torch.Generator().manual_seed(0), torch.ones(64, dtype=torch.bool)
    for _ in range(150):
        td, slot = _colour_scenes(64, gen)
        out = pointer.train()(td)
        args = (out["policy", "target_offset"], td["policy", "target_offset"].detach(), out["policy", "target_attention"], slot, every)
        looks = out["policy", "object_attention_looks"]
        loss = pointer_loss(*args, object_looks=looks, object_looks_weight=2.0)
        ce = -(looks.gather(1, slot[:, None]) + 1e-6).log().mean()
        torch.testing.assert_close(loss, pointer_loss(*args) + 2.0 * ce)  # the colour match's own term, weighted
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = pointer.eval()(test.clone())
    assert ("policy", "object_attention_looks") not in out.keys(True)  # (training only)
    assert (out["policy", "target_attention"][:, 0].argmax(-1) == named).float().mean() > 0.9


def test_object_colour_needs_the_goal_colour_statistics():
    try:
        TargetPointer(dim=16, text_dim=8, time_bands=4, t_max=100, object_colour=True)
    except ValueError as err:
        assert "goal_colour" in str(err)
    else:
        raise AssertionError("object_colour without goal_colour was accepted")


def test_pointer_keys_follow_its_switches():
    kw = dict(dim=16, text_dim=8, time_bands=4, t_max=100, goal_colour=True)
    cue = TargetPointer(**kw, goal_memory=True)
    assert ("policy", "goal_memory_colour") in cue.out_keys and ("memory", "mean") in cue.in_keys
    assert not any(k[0] == "next" for k in cue.out_keys)
    both = TargetPointer(**kw, goal_memory=True, object_colour=True, filter=0.5)
    assert ("policy", "goal_memory_colour") in both.out_keys and ("policy", "object_attention_looks") in both.out_keys
    assert ("next", "policy", "pointer_belief") in both.out_keys and ("policy", "pointer_belief_subtask") in both.in_keys

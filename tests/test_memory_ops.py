"""Memory state and its tensor operations (gm_rl.memory)."""

import pytest
import torch
from tensordict import TensorDict

from gm_rl.memory import (
    MemoryCheckError,
    MemorySpec,
    cap,
    check_memory,
    cov_vec6,
    covariance,
    empty_memory,
    gather_objects,
    insert,
    match_evidence,
    memory_specs,
    num_live,
    object_centroid_of_slots,
    prune,
    quat_to_rotmat,
    retired_slots,
    soft_aggregate,
    soft_displacement,
    surface_displacement,
    update_existence,
    update_positions,
)

B, N, F = 2, 8, 4


def make_new(m, b=B, f=F, object_id=None, mask=None, gen=None, existence=None):
    g = gen if gen is not None else torch.Generator().manual_seed(0)
    td = TensorDict(
        mean=torch.randn(b, m, 3, generator=g),
        log_scale=torch.randn(b, m, 3, generator=g) * 0.1 - 4.0,
        quat=torch.randn(b, m, 4, generator=g),
        opacity=torch.rand(b, m, 1, generator=g),
        color=torch.rand(b, m, 3, generator=g),
        feature=torch.randn(b, m, f, generator=g),
        object_id=object_id if object_id is not None else torch.zeros(b, m, dtype=torch.long),
        mask=mask if mask is not None else torch.ones(b, m, dtype=torch.bool),
        batch_size=[b],
    )
    if existence is not None:
        td["existence"] = existence
    return td


@pytest.fixture
def spec():
    return MemorySpec(capacity=N, feature_dim=F)


# ------------------------------------------------------------------ state


def test_empty_memory_and_specs(spec):
    mem = empty_memory(spec, B)
    assert mem.batch_size == torch.Size([B])
    assert mem["mean"].shape == (B, N, 3) and mem["feature"].shape == (B, N, F)
    assert mem["label", "body_coords"].shape == (B, N, 3)
    assert not mem["valid"].any() and (mem["existence"] == 0).all() and (mem["object_id"] == -1).all()
    assert torch.equal(mem["quat"], torch.tensor([1.0, 0, 0, 0]).expand(B, N, 4))
    specs = memory_specs(spec, B)
    assert specs.is_in(mem)
    check_memory(mem, spec)
    # any leading batch shape
    mem2 = empty_memory(spec, (2, 3))
    assert memory_specs(spec, (2, 3)).is_in(mem2)
    check_memory(mem2, spec)
    # without labels
    spec_nl = MemorySpec(N, F, label=False)
    mem3 = empty_memory(spec_nl, B)
    assert "label" not in mem3.keys()
    assert memory_specs(spec_nl, B).is_in(mem3)
    check_memory(mem3, spec_nl)


def test_memory_specs_dtypes(spec):
    specs = memory_specs(spec, B)
    assert specs["t_created"].dtype == torch.int64
    assert specs["object_id"].dtype == torch.int64
    assert specs["valid"].dtype == torch.bool
    assert specs["label", "body_id"].dtype == torch.int64
    assert specs["feature"].shape == (B, N, F)


def test_check_memory_errors_name_key(spec):
    mem = empty_memory(spec, B)
    bad = mem.clone()
    bad["mean"] = torch.zeros(B, N, 2)
    with pytest.raises(MemoryCheckError, match="'mean'.*shape"):
        check_memory(bad, spec)
    bad = mem.clone()
    bad["t_created"] = bad["t_created"].float()
    with pytest.raises(MemoryCheckError, match="'t_created'.*dtype"):
        check_memory(bad, spec)
    bad = mem.clone()
    del bad["existence"]
    with pytest.raises(MemoryCheckError, match="'existence'.*missing"):
        check_memory(bad, spec)
    bad = mem.clone()
    del bad["label", "body_id"]
    with pytest.raises(MemoryCheckError, match="'label/body_id'"):
        check_memory(bad, spec)
    bad = mem.clone()
    bad["extra"] = torch.zeros(B, N)
    with pytest.raises(MemoryCheckError, match="extra"):
        check_memory(bad, spec)
    # NaN in a valid slot is an error, in a free slot it is not
    mem2, _ = insert(mem, make_new(3), t=0, subtask=0)
    m = mem2["mean"].clone()
    m[0, 5] = float("nan")  # slot 5 is free
    mem2["mean"] = m
    check_memory(mem2, spec)
    m = m.clone()
    m[1, 1] = float("nan")  # valid
    mem2["mean"] = m
    with pytest.raises(MemoryCheckError, match="'mean'.*NaN"):
        check_memory(mem2, spec)


# ------------------------------------------------------------------ geometry


def test_cov_vec6_matches_full_matrix():
    g = torch.Generator().manual_seed(1)
    log_scale = torch.randn(B, N, 3, generator=g)
    quat = torch.randn(B, N, 4, generator=g)
    r = quat_to_rotmat(quat)
    eye = torch.eye(3).expand(B, N, 3, 3)
    assert torch.allclose(r @ r.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(r), torch.ones(B, N), atol=1e-5)
    s = torch.diag_embed(torch.exp(log_scale))
    sigma = r @ s @ s.transpose(-1, -2) @ r.transpose(-1, -2)
    assert torch.allclose(covariance(log_scale, quat), sigma, atol=1e-5)
    v = cov_vec6(log_scale, quat)
    assert v.shape == (B, N, 6)
    expect = torch.stack(
        [sigma[..., 0, 0], sigma[..., 0, 1], sigma[..., 0, 2], sigma[..., 1, 1], sigma[..., 1, 2], sigma[..., 2, 2]], -1
    )
    assert torch.allclose(v, expect, atol=1e-5)
    # identity rotation: diagonal = exp(2 log_scale)
    v0 = cov_vec6(log_scale, torch.tensor([1.0, 0, 0, 0]).expand(B, N, 4))
    assert torch.allclose(v0[..., [0, 3, 5]], torch.exp(2 * log_scale), atol=1e-5)
    assert torch.allclose(v0[..., [1, 2, 4]], torch.zeros(B, N, 3), atol=1e-6)


# ------------------------------------------------------------------ insertion


def test_insert_into_free_slots_then_replace_lowest(spec):
    mem = empty_memory(spec, B)
    new = make_new(5, object_id=torch.tensor([[0, 0, 1, 1, 2], [3, 3, 3, 3, 3]]))
    mem, k = insert(mem, new, t=3, subtask=1)
    assert k.tolist() == [5, 5]
    assert num_live(mem).tolist() == [5, 5]
    assert mem["valid"][:, :5].all() and not mem["valid"][:, 5:].any()
    assert torch.equal(mem["mean"][:, :5], new["mean"])
    assert (mem["t_created"][:, :5] == 3).all() and (mem["t_modified"][:, :5] == 3).all()
    assert (mem["subtask"][:, :5] == 1).all()
    assert torch.allclose(mem["existence"][:, :5], torch.full((B, 5), 0.5))
    # fresh object ids: batch 0 has 3 distinct labels -> 0,1,2; batch 1 has one -> 0
    assert mem["object_id"][0, :5].tolist() == [0, 0, 1, 1, 2]
    assert mem["object_id"][1, :5].tolist() == [0, 0, 0, 0, 0]
    assert (mem["label", "body_id"][:, :5] == -1).all()
    check_memory(mem, spec)

    # distinct existences, then insert 5 more: 3 go to free slots, 2 replace the lowest
    e = torch.tensor([[0.9, 0.2, 0.8, 0.3, 0.7, 0, 0, 0], [0.4, 0.6, 0.1, 0.95, 0.5, 0, 0, 0]])
    mem["existence"] = e
    new2 = make_new(5, object_id=torch.full((B, 5), 7), gen=torch.Generator().manual_seed(5))
    snapshot = mem.clone()
    mem2, k2, src = insert(mem, new2, t=4, subtask=2, return_index=True)
    assert (mem == snapshot).all()  # the input memory is not modified
    assert k2.tolist() == [5, 5]
    assert num_live(mem2).tolist() == [N, N]
    assert src[0].tolist() == [-1, 3, -1, 4, -1, 0, 1, 2]  # free 5,6,7 then lowest e: slot 1 (0.2), slot 3 (0.3)
    assert src[1].tolist() == [4, -1, 3, -1, -1, 0, 1, 2]  # slot 2 (0.1) <- 3, slot 0 (0.4) <- 4
    assert torch.equal(mem2["mean"][0, 1], new2["mean"][0, 3])
    assert torch.equal(mem2["mean"][0, 0], mem["mean"][0, 0])  # kept
    assert mem2["t_created"][0].tolist() == [3, 4, 3, 4, 3, 4, 4, 4]
    # fresh id = max existing + 1
    assert mem2["object_id"][0].tolist() == [0, 3, 1, 3, 2, 3, 3, 3]
    assert mem2["object_id"][1].tolist() == [1, 0, 1, 0, 0, 1, 1, 1]
    check_memory(mem2, spec)


def test_insert_respects_mask_matched_ids_labels_and_max_live(spec):
    mem = empty_memory(spec, B)
    mask = torch.tensor([[True, False, True, False], [False, False, False, False]])
    new = make_new(4, mask=mask, object_id=torch.tensor([[5, 5, 6, 6], [0, 0, 0, 0]]))
    new["label"] = TensorDict(
        body_id=torch.full((B, 4), 9, dtype=torch.long), body_coords=torch.ones(B, 4, 3), batch_size=[B]
    )
    mem, k = insert(mem, new, t=0, subtask=0)
    assert k.tolist() == [2, 0]
    assert torch.equal(mem["mean"][0, :2], new["mean"][0, [0, 2]])
    assert mem["object_id"][0, :2].tolist() == [0, 1]
    assert (mem["label", "body_id"][0, :2] == 9).all() and (mem["label", "body_id"][0, 2:] == -1).all()
    assert not mem["valid"][1].any()
    # matched ids are reused, unmatched get fresh ones
    new2 = make_new(3, object_id=torch.tensor([[0, 1, 1], [0, 1, 2]]))
    matched = torch.tensor([[1, -1, -1], [-1, -1, -1]])
    mem, k = insert(mem, new2, t=1, subtask=0, matched_object_id=matched)
    assert mem["object_id"][0, :5].tolist() == [0, 1, 1, 2, 2]
    assert mem["object_id"][1, :3].tolist() == [0, 1, 2]
    # t and subtask per batch, [B, 1] shaped like ("task", "subtask")
    mem, _ = insert(mem, make_new(1), t=torch.tensor([7, 8]), subtask=torch.tensor([[2], [3]]))
    assert mem["t_created"][0, 5].item() == 7 and mem["t_created"][1, 3].item() == 8
    assert mem["subtask"][0, 5].item() == 2 and mem["subtask"][1, 3].item() == 3
    # max_live below capacity
    mem, k = insert(empty_memory(spec, B), make_new(6), t=0, subtask=0, max_live=4)
    assert k.tolist() == [4, 4] and num_live(mem).tolist() == [4, 4]
    mem, k = insert(mem, make_new(2), t=1, subtask=0, max_live=4)
    assert k.tolist() == [2, 2] and num_live(mem).tolist() == [4, 4]
    # more candidates than slots: priority decides
    pri = torch.arange(12.0).expand(B, 12)
    new3 = make_new(12)
    mem, k, src = insert(empty_memory(spec, B), new3, t=0, subtask=0, priority=pri, return_index=True)
    assert k.tolist() == [N, N]
    assert sorted(src[0].tolist()) == list(range(4, 12))
    # nothing to insert
    mem2, k = insert(mem, make_new(0), t=0, subtask=0)
    assert k.tolist() == [0, 0] and (mem2 == mem).all()


def test_insert_cap_never_exceeded_fuzz():
    spec = MemorySpec(capacity=16, feature_dim=2, label=False)
    g = torch.Generator().manual_seed(0)
    mem = empty_memory(spec, B)
    total = 0
    for step in range(200):
        m = int(torch.randint(1, 24, (1,), generator=g))
        mask = torch.rand(B, m, generator=g) < 0.6
        oid = torch.randint(0, 4, (B, m), generator=g)
        before = num_live(mem)
        max_live = None if step % 3 else int(torch.randint(1, 17, (1,), generator=g))
        mem, k = insert(mem, make_new(m, f=2, object_id=oid, mask=mask, gen=g), t=step, subtask=0, max_live=max_live)
        limit = 16 if max_live is None else max_live
        live = num_live(mem)
        assert (live <= limit).all()
        assert (k == torch.minimum(mask.sum(-1), torch.full_like(k, limit))).all()
        if max_live is None:
            assert (live == torch.clamp(before + k, max=16)).all()
        mem = mem.set("existence", torch.where(mem["valid"], torch.rand(B, 16, generator=g), mem["existence"]))
        if step % 7 == 0:
            mem, _ = prune(mem, 0.3)
        assert (mem["object_id"][mem["valid"]] >= 0).all()
        total += int(k.sum())
        if step % 25 == 0:
            check_memory(mem, spec)
    assert total > 0


def test_insert_is_differentiable(spec):
    new = make_new(3)
    feat = new["feature"].clone().requires_grad_(True)
    ex = torch.full((B, 3), 0.7, requires_grad=True)
    new["feature"] = feat
    new["existence"] = ex
    mem, _ = insert(empty_memory(spec, B), new, t=0, subtask=0)
    (mem["feature"].sum() + mem["existence"].sum()).backward()
    assert torch.equal(feat.grad, torch.ones_like(feat))
    assert torch.equal(ex.grad, torch.ones_like(ex))


# ------------------------------------------------------------------ updates


def test_update_positions_moves_valid_only_and_grads_flow(spec):
    mem, _ = insert(empty_memory(spec, B), make_new(5), t=0, subtask=0)
    disp = torch.randn(B, N, 3)
    disp[:, 2] = 0.0  # slot 2 is valid but does not move
    eta = torch.full((B, N), 0.5, requires_grad=True)
    touched = torch.zeros(B, N, dtype=torch.bool)
    touched[0, 2] = True
    touched[0, 7] = True  # free: not stamped
    out = update_positions(mem, disp, eta, t=9, touched=touched)
    v = mem["valid"]
    expect = mem["mean"] + 0.5 * disp * v.unsqueeze(-1)
    assert torch.allclose(out["mean"], expect)
    assert torch.equal(out["mean"][:, 5:], mem["mean"][:, 5:])
    assert out["t_modified"][0].tolist() == [9, 9, 9, 9, 9, 0, 0, 0]
    assert out["t_modified"][1].tolist() == [9, 9, 0, 9, 9, 0, 0, 0]
    assert torch.equal(mem["t_modified"], torch.zeros(B, N, dtype=torch.long))  # input untouched
    out["mean"].sum().backward()
    grad = eta.grad
    assert torch.allclose(grad, disp.sum(-1) * v)
    assert (grad[:, 5:] == 0).all()


def test_soft_aggregate_and_displacement():
    g = torch.Generator().manual_seed(2)
    no = 3
    a = torch.softmax(torch.randn(B, no, N, generator=g), dim=-1)
    mu_obs = torch.randn(B, no, 3, generator=g)
    w = match_evidence(a)
    assert torch.allclose(w, a.sum(1))
    agg = soft_aggregate(a, mu_obs)
    manual = torch.einsum("bjk,bjd->bkd", a, mu_obs) / (w.unsqueeze(-1) + 1e-6)
    assert torch.allclose(agg, manual)
    mean = torch.randn(B, N, 3, generator=g)
    lit = soft_displacement(a, mu_obs, mean, literal=True)
    eta = torch.rand(B, N, generator=g).unsqueeze(-1)
    # literal eq. (update)
    assert torch.allclose(mean + eta * lit, (1 - eta) * mean + eta * agg, atol=1e-6)
    cen = soft_displacement(a, mu_obs, mean)
    manual = torch.einsum("bjk,bjkd->bkd", a, mu_obs.unsqueeze(2) - mean.unsqueeze(1)) / (w.unsqueeze(-1) + 1e-6)
    assert torch.allclose(cen, manual, atol=1e-6)
    # no evidence -> no displacement (the literal form would pull towards 0)
    z = soft_displacement(torch.zeros(B, no, N), mu_obs, mean)
    assert torch.allclose(z, torch.zeros_like(z))


def test_update_existence_matches_equation_and_is_monotone():
    g = torch.Generator().manual_seed(3)
    e = torch.rand(B, N, generator=g) * 0.98 + 0.01
    w = torch.rand(B, N, generator=g) * 2
    gamma = 0.7
    out = update_existence(e, w, gamma)
    expect = torch.sigmoid(torch.log(e / (1 - e)) + gamma * torch.log(w + 1e-6))
    assert torch.allclose(out, expect.clamp(1e-4, 1 - 1e-4), atol=1e-6)
    # monotone in w (gamma > 0), decays for w < 1, grows for w > 1
    ws = torch.linspace(0, 3, 50)
    es = update_existence(torch.full((50,), 0.5), ws, 1.0)
    assert (es[1:] >= es[:-1]).all()
    assert (es[ws < 0.99] < 0.5).all() and (es[ws > 1.01] > 0.5).all()
    # clamped, finite even for e = 0 / 1 and w = 0
    ext = update_existence(torch.tensor([0.0, 1.0, 0.5]), torch.tensor([0.0, 100.0, 0.0]), 5.0)
    assert torch.isfinite(ext).all() and (ext >= 1e-4).all() and (ext <= 1 - 1e-4).all()
    # gradients reach gamma and w
    gam = torch.tensor(0.5, requires_grad=True)
    wr = w.clone().requires_grad_(True)
    update_existence(e, wr, gam).sum().backward()
    assert gam.grad is not None and torch.isfinite(gam.grad) and gam.grad.abs() > 0
    assert (wr.grad > 0).all()


def test_update_existence_visibility_mask():
    g = torch.Generator().manual_seed(4)
    e = torch.rand(B, N, generator=g) * 0.9 + 0.05
    w = torch.rand(B, N, generator=g) * 0.1
    vis = torch.rand(B, N, generator=g) < 0.5
    out = update_existence(e, w, 1.0, visibility_mask=vis)
    assert torch.equal(out[~vis], e[~vis])
    full = update_existence(e, w, 1.0)
    assert torch.allclose(out[vis], full[vis])
    valid = torch.ones(B, N, dtype=torch.bool)
    valid[:, -2:] = False
    out2 = update_existence(e, w, 1.0, visibility_mask=vis, valid=valid)
    assert torch.equal(out2[:, -2:], e[:, -2:])


# ------------------------------------------------------------------ prune / cap


def test_prune_frees_and_resets(spec):
    mem, _ = insert(empty_memory(spec, B), make_new(6, object_id=torch.arange(6).expand(B, 6)), t=2, subtask=1)
    mem["existence"] = torch.tensor([[0.05, 0.5, 0.09, 0.1, 0.9, 0.2, 0, 0], [0.5] * 6 + [0, 0]])
    out, k = prune(mem, threshold=0.1)
    assert k.tolist() == [2, 0]
    assert out["valid"][0].tolist() == [False, True, False, True, True, True, False, False]
    empty = empty_memory(spec, B)
    for key in out.keys(include_nested=True, leaves_only=True):
        assert torch.equal(out[key][0, [0, 2]], empty[key][0, [0, 2]]), key
        assert torch.equal(out[key][0, [1, 3]], mem[key][0, [1, 3]]), key
    assert torch.equal(out[1].to_dict()["mean"], mem[1]["mean"])
    assert num_live(out).tolist() == [4, 6]
    check_memory(out, spec)
    assert memory_specs(spec, B).is_in(out)


def test_retired_slots_are_the_pruned_and_the_reused_ones(spec):
    mem, _ = insert(empty_memory(spec, B), make_new(6), t=2, subtask=0)
    mem["existence"] = torch.tensor([[0.05, 0.5, 0.05, 0.5, 0.5, 0.5, 0, 0], [0.5] * 6 + [0, 0]])
    pruned, _ = prune(mem, threshold=0.1)
    assert retired_slots(mem, pruned).tolist() == [[True, False, True] + [False] * 5, [False] * 8]
    # the next write reuses a freed slot: the Gaussian that was there is still gone
    after, _ = insert(pruned, make_new(1), t=3, subtask=0)
    assert int(after["valid"][0].sum()) == 5 and int(after["valid"][1].sum()) == 7
    gone = retired_slots(mem, after)
    assert gone[0].tolist() == [True, False, True] + [False] * 5 and not gone[1].any()
    assert not retired_slots(after, after).any()


def test_cap_keeps_highest_existence(spec):
    mem, _ = insert(empty_memory(spec, B), make_new(7), t=0, subtask=0)
    e = torch.tensor([[0.3, 0.9, 0.1, 0.5, 0.7, 0.2, 0.6, 0], [0.5] * 7 + [0]])
    mem["existence"] = e
    out, k = cap(mem, 3)
    assert k.tolist() == [4, 4]
    assert out["valid"][0].tolist() == [False, True, False, False, True, False, True, False]
    assert out["valid"][1].tolist() == [True, True, True, False, False, False, False, False]  # ties: lowest index kept
    assert (num_live(out) <= 3).all()
    out2, k2 = cap(mem, 100)
    assert k2.tolist() == [0, 0] and torch.equal(out2["valid"], mem["valid"])
    check_memory(out, spec)


# ------------------------------------------------------------------ objects


def test_gather_objects_and_slot_centroids(spec):
    oid = torch.tensor([[4, 4, 1, 9, 1, 4], [2, 2, 2, 2, 2, 2]])
    mem, _ = insert(empty_memory(spec, B), make_new(6, object_id=oid), t=0, subtask=0)
    mean = mem["mean"]
    # memory ids: batch 0 labels {1,4,9} -> {0,1,2}: [1,1,0,2,0,1]
    assert mem["object_id"][0, :6].tolist() == [1, 1, 0, 2, 0, 1]
    cen, count, ids, mask = gather_objects(mem, 4)
    assert cen.shape == (B, 4, 3) and count.shape == (B, 4)
    assert ids[0].tolist() == [0, 1, 2, -1] and ids[1].tolist() == [0, -1, -1, -1]
    assert count[0].tolist() == [2, 3, 1, 0] and count[1].tolist() == [6, 0, 0, 0]
    assert mask[0].tolist() == [True, True, True, False]
    assert torch.allclose(cen[0, 0], mean[0, [2, 4]].mean(0))
    assert torch.allclose(cen[0, 1], mean[0, [0, 1, 5]].mean(0))
    assert torch.allclose(cen[0, 2], mean[0, 3])
    assert torch.allclose(cen[1, 0], mean[1, :6].mean(0))
    assert (cen[0, 3] == 0).all()
    # truncated to max_objects (lowest ids kept)
    cen2, count2, ids2, _ = gather_objects(mem, 2)
    assert ids2[0].tolist() == [0, 1] and torch.allclose(cen2[0], cen[0, :2])
    # per-slot centroid
    sc = object_centroid_of_slots(mem)
    assert sc.shape == (B, N, 3)
    assert torch.allclose(sc[0, 0], cen[0, 1]) and torch.allclose(sc[0, 2], cen[0, 0])
    assert torch.allclose(sc[0, 3], cen[0, 2])
    assert (sc[:, 6:] == 0).all()
    # centroids are differentiable in mean
    m = mem["mean"].clone().requires_grad_(True)
    mem["mean"] = m
    object_centroid_of_slots(mem).sum().backward()
    assert torch.isfinite(m.grad).all() and (m.grad[:, 6:] == 0).all() and (m.grad[:, :6] > 0).all()


def test_ops_support_extra_batch_dims():
    spec = MemorySpec(capacity=8, feature_dim=3)
    mem = empty_memory(spec, (2, 3))
    g = torch.Generator().manual_seed(7)
    new = TensorDict(
        mean=torch.randn(2, 3, 4, 3, generator=g),
        log_scale=torch.zeros(2, 3, 4, 3),
        quat=torch.tensor([1.0, 0, 0, 0]).expand(2, 3, 4, 4).clone(),
        opacity=torch.ones(2, 3, 4, 1),
        color=torch.ones(2, 3, 4, 3),
        feature=torch.ones(2, 3, 4, 3),
        object_id=torch.tensor([0, 0, 1, 1]).expand(2, 3, 4).clone(),
        mask=torch.ones(2, 3, 4, dtype=torch.bool),
        batch_size=[2, 3],
    )
    mem, k = insert(mem, new, t=torch.arange(6).reshape(2, 3), subtask=0)
    assert k.shape == (2, 3) and (k == 4).all()
    assert mem["t_created"][1, 2, 0].item() == 5
    mem = update_positions(mem, torch.ones(2, 3, 8, 3), torch.full((2, 3, 8), 0.1), t=1)
    cen, count, ids, mask = gather_objects(mem, 3)
    assert cen.shape == (2, 3, 3, 3) and (count[..., :2] == 2).all()
    mem, _ = cap(mem, 3)
    assert (num_live(mem) == 3).all()
    check_memory(mem, spec)


def _plane(n: int = 6, spacing: float = 0.02, z: float = 0.0) -> torch.Tensor:
    """An n x n grid of points [n*n, 3] metres."""
    g = torch.arange(n, dtype=torch.float32) * spacing
    x, y = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([x.flatten(), y.flatten(), torch.full((n * n,), z)], -1)


def test_surface_displacement_keeps_a_partly_hidden_body_and_follows_a_moved_one():
    table, cube = _plane(6), _plane(3, 0.01, z=0.3)
    mem = torch.cat([table, cube]).unsqueeze(0)  # [1, 45, 3]: object 0 the table, object 1 the cube
    group = torch.cat([torch.zeros(36, dtype=torch.long), torch.ones(9, dtype=torch.long)]).unsqueeze(0)
    shift = torch.tensor([0.004, -0.003, 0.002])  # less than half the cube's 1 cm spacing
    seen_table = table[:18]  # the arm hides half of the table
    live = torch.cat([seen_table, cube + shift]).unsqueeze(0)
    token = torch.cat([torch.zeros(18, dtype=torch.long), torch.ones(9, dtype=torch.long)]).unsqueeze(0)
    a = torch.zeros(1, 2, 45)
    a[0, 0, :36], a[0, 1, 36:] = 1 / 36, 1 / 9  # token 0 matches the table, token 1 the cube
    d = surface_displacement(a, live, token, mem, group)
    assert d[0, :36].abs().max() < 1e-6  # the table stays where it is
    torch.testing.assert_close(d[0, 36:], shift.expand(9, 3), atol=1e-5, rtol=0)  # the cube follows
    # the centroid form drags the half-seen table by the change of its centroid (3 rows of 2 cm)
    centroid = torch.stack([seen_table.mean(0), (cube + shift).mean(0)]).unsqueeze(0)
    anchor = object_centroid_of_slots(TensorDict(
        {"mean": mem, "object_id": group, "valid": torch.ones(1, 45, dtype=torch.bool)}, batch_size=[1]))
    assert soft_displacement(a, centroid, anchor)[0, :36].norm(dim=-1).min() > 0.02


def test_surface_displacement_is_zero_on_free_slots_and_without_a_match():
    mem = _plane(3).unsqueeze(0)
    group = torch.tensor([[0] * 5 + [-1] * 4])  # four free slots
    live = (mem + 0.003)[:, :5]
    token = torch.tensor([[0, 0, 0, -1, -1]])  # two live Gaussians belong to no token
    a = torch.zeros(1, 1, 9)
    a[0, 0, :5] = 0.2
    d = surface_displacement(a, live, token, mem, group)
    assert torch.all(d[0, 5:] == 0) and torch.isfinite(d).all()
    assert torch.all(surface_displacement(torch.zeros_like(a), live, token, mem, group) == 0)
    mem.requires_grad_(True)  # the memory means carry the gradient (L_update reaches them through d)
    surface_displacement(a, live, token, mem, group).sum().backward()
    assert mem.grad is not None and mem.grad.abs().sum() > 0


def test_novel_live_needs_a_near_memory_gaussian_of_the_same_colour():
    from gm_rl.memory import novel_live

    memory = empty_memory(MemorySpec(capacity=4, feature_dim=2), 1)
    memory["mean"][0, :2] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    memory["color"][0, :2] = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    memory["valid"][0, :2] = True
    live = torch.tensor([[[0.01, 0.0, 0.0], [0.01, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    colour = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.9], [0.0, 0.0, 1.0]]])
    ok = torch.tensor([[True, True, True, True, False]])
    out = novel_live(live, colour, ok, memory, radius=0.02, colour_tol=0.2)
    # held; same place, other colour; too far; held; not a candidate
    assert out.tolist() == [[False, True, True, False, False]]
    memory["valid"][0, 0] = False  # a free slot covers nothing
    assert novel_live(live, colour, ok, memory, radius=0.02, colour_tol=0.2).tolist() == [[True, True, True, False, False]]

"""The ghost bank (gm_rl.memory.ghosts): what the memory's write retired, one entry per object."""
import pytest
import torch
from tensordict import TensorDict

from gm_rl.memory import (
    MemorySpec,
    cap,
    check_memory,
    chroma,
    empty_memory,
    insert,
    keep_ghosts,
    memory_specs,
    prune,
    vanished_ghosts,
)
from gm_rl.memory.ops import reset_slots

RED, GREEN, BLUE, GREY = (0.8, 0.1, 0.1), (0.1, 0.8, 0.1), (0.1, 0.1, 0.8), (0.5, 0.5, 0.52)


def objects(*groups, batch=(1,)):
    """New Gaussians [*batch, M]: one object per (colour, [(x, y, z), ...]) group, local label = group index."""
    mean = torch.tensor([p for _, pts in groups for p in pts], dtype=torch.float32)
    color = torch.tensor([c for c, pts in groups for _ in pts], dtype=torch.float32)
    label = torch.tensor([i for i, (_, pts) in enumerate(groups) for _ in pts])
    m = mean.shape[0]
    b = tuple(batch)
    return TensorDict(
        mean=mean.expand(b + (m, 3)), log_scale=torch.full(b + (m, 3), -4.0), quat=torch.tensor([1.0, 0, 0, 0]).expand(b + (m, 4)),
        opacity=torch.ones(b + (m, 1)), color=color.expand(b + (m, 3)), feature=torch.zeros(b + (m, 2)),
        object_id=label.expand(b + (m,)), mask=torch.ones(b + (m,), dtype=torch.bool), batch_size=b,
    )


def spec(ghosts=4, capacity=16):
    return MemorySpec(capacity=capacity, feature_dim=2, label=False, ghosts=ghosts)


def retire(memory, slots):
    """``memory`` with the slots [*B, N] bool pruned (existence set to 0 there)."""
    gone = memory.clone()
    gone.set("existence", torch.where(slots, torch.zeros(()), memory.get("existence")))
    return prune(gone, threshold=0.1)[0]


def test_empty_bank_keys_specs_and_bad_size():
    s = spec(ghosts=3)
    mem = empty_memory(s, (2,))
    bank = mem["ghost"]
    assert bank["mean"].shape == (2, 3, 3) and bank["valid"].shape == (2, 3) and not bank["valid"].any()
    assert (bank["object_id"] == -1).all() and bank["count"].dtype == torch.int64
    check_memory(mem, s)
    assert memory_specs(s, 2).is_in(mem)
    assert "ghost" not in empty_memory(spec(ghosts=0), 2).keys()
    with pytest.raises(ValueError, match="ghost_capacity"):
        MemorySpec(capacity=4, feature_dim=2, ghosts=-1)


def test_a_retired_coloured_object_enters_the_bank_and_grey_does_not():
    s = spec()
    mem, _ = insert(empty_memory(s, 1), objects((RED, [(0, 0, 0), (0.02, 0, 0)]), (GREY, [(1, 0, 0)]),
                                                (GREEN, [(0, 1, 0)])), t=2, subtask=0)
    after = retire(mem, mem["object_id"] <= 1)  # the red and the grey object leave
    out = keep_ghosts(mem, after, t=5)
    bank = out["ghost"]
    assert bank["valid"][0].tolist() == [True, False, False, False]
    assert torch.allclose(bank["mean"][0, 0], torch.tensor([0.01, 0, 0]))
    assert torch.allclose(bank["color"][0, 0], torch.tensor(RED))
    assert (bank["count"][0, 0], bank["t_created"][0, 0], bank["t_retired"][0, 0], bank["object_id"][0, 0]) == (2, 2, 5, 0)
    assert torch.equal(out["valid"], after["valid"]) and not after["ghost", "valid"].any()  # the inputs are not written
    check_memory(out, s)
    assert chroma(torch.tensor([GREY, RED])).tolist() == pytest.approx([0.02, 0.7])


def test_an_object_that_fades_over_several_writes_keeps_one_entry():
    s = spec()
    mem, _ = insert(empty_memory(s, 1), objects((BLUE, [(0, 0, 0), (0.1, 0, 0), (0.2, 0, 0)])), t=0, subtask=0)
    first = retire(mem, torch.tensor([[True] + [False] * 15]))
    step1 = keep_ghosts(mem, first, t=3)
    second = retire(step1, torch.tensor([[False, True, True] + [False] * 13]))
    step2 = keep_ghosts(step1, second, t=7)
    bank = step2["ghost"]
    assert bank["valid"][0].sum() == 1
    assert torch.allclose(bank["mean"][0, 0], torch.tensor([0.1, 0, 0]))  # the running mean of all three
    assert (bank["count"][0, 0], bank["t_created"][0, 0], bank["t_retired"][0, 0]) == (3, 0, 7)


def test_a_full_bank_keeps_the_earliest_created_objects():
    """G = 2, three objects created at t = 0, 1, 2 retire latest first: the two earliest stay."""
    s = spec(ghosts=2)
    mem = empty_memory(s, 1)
    for t, colour in enumerate((RED, GREEN, BLUE)):
        mem, _ = insert(mem, objects((colour, [(t, 0, 0)])), t=t, subtask=0)
    for t, oid in ((3, 2), (4, 1), (5, 0)):
        after = retire(mem, mem["object_id"] == oid)
        mem = keep_ghosts(mem, after, t=t)
    bank = mem["ghost"]
    assert sorted(bank["object_id"][0].tolist()) == [0, 1] and bank["valid"].all()
    assert sorted(bank["t_created"][0].tolist()) == [0, 1]
    # a later object retiring into the full bank is not kept
    mem, _ = insert(mem, objects((RED, [(5, 5, 0)])), t=6, subtask=0)
    later = keep_ghosts(mem, retire(mem, mem["valid"]), t=7)
    assert torch.equal(later["ghost"].to_dict()["object_id"], mem["ghost"].to_dict()["object_id"])


def test_slot_operations_leave_the_bank_alone():
    s = spec()
    mem, _ = insert(empty_memory(s, 1), objects((RED, [(0, 0, 0)]), (GREEN, [(1, 0, 0), (1, 0.01, 0)])), t=0, subtask=0)
    mem = keep_ghosts(mem, retire(mem, mem["object_id"] == 0), t=1)
    bank = mem["ghost"].clone()
    for out in (reset_slots(mem, mem["valid"]), cap(mem, 1)[0], prune(mem, 0.9)[0],
                insert(mem, objects((BLUE, [(2, 0, 0)])), t=2, subtask=0)[0]):
        for key in bank.keys(leaves_only=True):
            assert torch.equal(out["ghost", key], bank[key]), key


def test_vanished_ghosts_are_those_no_live_gaussian_of_their_colour_covers():
    s = spec()
    mem, _ = insert(empty_memory(s, 1), objects((RED, [(0, 0, 0)]), (GREEN, [(1, 0, 0)])), t=0, subtask=0)
    mem = keep_ghosts(mem, retire(mem, mem["valid"]), t=1)
    assert vanished_ghosts(mem)[0, :2].tolist() == [True, True] and not vanished_ghosts(mem)[0, 2:].any()
    # a green Gaussian back where the green object was covers its ghost; a blue one where red was does not
    back, _ = insert(mem, objects((GREEN, [(1.01, 0, 0)]), (BLUE, [(0, 0, 0)])), t=2, subtask=0)
    red_first = int(back["ghost", "object_id"][0, 0]) == 0
    assert vanished_ghosts(back)[0, :2].tolist() == ([True, False] if red_first else [False, True])


def test_since_retired_a_returning_cube_does_not_cover_its_ghost_but_an_older_marker_does():
    s = spec()
    # a red cube at the origin (created t=0) and a red marker at x=1 (created t=0); the write retires
    # the cube and one of the marker's pieces at t=3
    mem, _ = insert(empty_memory(s, 1), objects((RED, [(0, 0, 0)]), (RED, [(1, 0, 0), (1.01, 0, 0)])), t=0, subtask=0)
    gone = mem["valid"] & ((mem["object_id"] == 0) | (mem["mean"][..., 0] > 1.005))
    mem = keep_ghosts(mem, retire(mem, gone), t=3)
    valid = mem["ghost", "valid"][0]
    assert valid.sum() == 2
    cube = int((mem["ghost", "mean"][0, :, 0].abs() < 0.5).logical_and(valid).nonzero()[0])
    # the marker's remaining (older) Gaussian covers the marker's ghost under both rules
    for rule in (False, True):
        vanished = vanished_ghosts(mem, since_retired=rule)[0]
        assert vanished[cube] and vanished.sum() == 1
    # the cube comes back at t=6: its new Gaussians cover its ghost only under the default rule
    back, _ = insert(mem, objects((RED, [(0.005, 0, 0)])), t=6, subtask=0)
    assert not vanished_ghosts(back)[0, cube]
    assert vanished_ghosts(back, since_retired=True)[0, cube]
    assert not (vanished_ghosts(back, since_retired=True)[0] & ~valid).any()  # free entries never count


def test_keep_ghosts_over_extra_batch_dims_and_per_batch_steps():
    s = spec()
    mem, _ = insert(empty_memory(s, (2, 3)), objects((RED, [(0, 0, 0)]), batch=(2, 3)), t=0, subtask=0)
    slots = torch.zeros(2, 3, 16, dtype=torch.bool)
    slots[1, 2, 0] = True  # only one batch element retires its object
    out = keep_ghosts(mem, retire(mem, slots), t=torch.arange(6).reshape(2, 3))
    valid = out["ghost", "valid"]
    assert valid.shape == (2, 3, 4) and valid.sum() == 1 and valid[1, 2, 0]
    assert int(out["ghost", "t_retired"][1, 2, 0]) == 5
    check_memory(out, s)


def test_gaussian_memory_writes_the_bank_when_a_box_is_lifted_away():
    """The geometric write on a synthetic scene: a red box lifted away retires its Gaussians, and the
    bank holds one red entry where the box's top was (``("next","memory","ghost",...)``)."""
    import sys

    sys.path.insert(0, "tests")
    from scenes import scene
    from test_memory_modules import run, small_config

    from gm_rl.modules.gaussian_encoder import GaussianEncoder
    from gm_rl.modules.gaussian_memory import GaussianMemory, ReadQueries

    torch.manual_seed(0)
    cfg = small_config(**{"memory.write_rule": "geometric", "memory.capacity": 1024, "encoder.live_gaussians": 256,
                          "memory.novelty_radius": 0.15, "memory.ghost_capacity": 8})
    enc = GaussianEncoder(cfg.encoder, cfg.memory.feature_dim)
    enc.generator = torch.Generator().manual_seed(0)
    modules = [enc, ReadQueries(cfg), GaussianMemory(cfg)]
    memory = empty_memory(cfg.memory.spec(), 1)
    for t in range(4):
        memory = run(modules, scene(boxes=((0.0, 0.0, 0.05, 0.05),)), memory, t, cfg)["next", "memory"]
    assert not memory["ghost", "valid"].any() or not (chroma(memory["ghost", "color"]) > 0.3).any()
    for t in range(4, 6):
        memory = run(modules, scene(boxes=()), memory, t, cfg)["next", "memory"]
    bank = memory["ghost"]
    red = bank["valid"] & (bank["color"][..., 0] > 0.5) & (bank["color"][..., 1] < 0.3)
    assert red.sum() == 1
    assert (bank["mean"][red][0, :2].abs() < 0.05).all() and abs(float(bank["mean"][red][0, 2]) - 0.05) < 0.02
    assert vanished_ghosts(memory)[red].all()
    check_memory(memory, cfg.memory.spec())

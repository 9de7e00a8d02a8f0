"""The 2D token memory (MemoryVLA-style bank, ``policy.memory_type="token2d"``): the bank ops on their
own, then ``TokenMemory`` on synthetic tokens (no simulator)."""
import pytest
import torch
from tensordict import TensorDict

from gm_rl.config import get_config
from gm_rl.modules.token_memory import TokenMemory, empty_bank, push_fifo, push_merge, token_memory_primer


def bank(b=1, s=4, d=3):
    e = empty_bank(b, s, d)
    return e["token"], e["time"], e["valid"]


def tokens_of(*values, d=3):
    """[1, M, d] tokens whose entries are all ``value``."""
    return torch.stack([torch.full((d,), float(v)) for v in values]).unsqueeze(0)


def firsts(tokens, valid):
    """The first coordinate of each live entry, in slot order."""
    return tokens[0, valid[0], 0].tolist()


# ---------------------------------------------------------------------------------------------
# bank ops
# ---------------------------------------------------------------------------------------------


def test_fifo_keeps_the_newest_entries_in_chronological_order():
    tok, time, valid = bank(s=4)
    ones = torch.ones(1, 3, dtype=torch.bool)
    tok, time, valid, ins, ev = push_fifo(tok, time, valid, tokens_of(1, 2, 3), torch.tensor([0]), ones)
    assert firsts(tok, valid) == [1, 2, 3] and ins.tolist() == [3] and ev.tolist() == [0]
    tok, time, valid, ins, ev = push_fifo(tok, time, valid, tokens_of(4, 5, 6), torch.tensor([1]), ones)
    assert firsts(tok, valid) == [3, 4, 5, 6]  # 1 and 2, the oldest, are gone
    assert time[0].tolist() == [0, 1, 1, 1] and ins.tolist() == [3] and ev.tolist() == [2]
    assert valid.all()


def test_fifo_pushes_only_the_masked_tokens_and_zeros_free_entries():
    tok, time, valid = bank(b=2, s=3)
    new = torch.arange(1.0, 3.0).view(1, 2, 1).expand(2, 2, 3)
    mask = torch.tensor([[True, False], [False, False]])
    tok, time, valid, ins, ev = push_fifo(tok, time, valid, new, torch.tensor([5, 5]), mask)
    assert valid.tolist() == [[True, False, False], [False, False, False]]
    assert ins.tolist() == [1, 0] and tok[0, 0, 0] == 1 and (tok[0, 1:] == 0).all() and (tok[1] == 0).all()
    assert time.tolist() == [[5, 0, 0], [0, 0, 0]]


def test_fifo_is_pure_and_differentiable():
    tok, time, valid = bank(s=2)
    new = tokens_of(1, 2, 3).requires_grad_(True)
    before = tok.clone()
    out, *_ = push_fifo(tok, time, valid, new, torch.tensor([0]), torch.ones(1, 3, dtype=torch.bool))
    out.sum().backward()
    assert torch.equal(tok, before)
    assert new.grad[0, :, 0].tolist() == [0.0, 1.0, 1.0]  # the first token was evicted


def test_merge_fills_free_entries_then_averages_into_the_most_similar():
    tok, time, valid = bank(s=2, d=2)
    a, b = torch.tensor([[[1.0, 0.0]]]), torch.tensor([[[0.0, 1.0]]])
    one = torch.ones(1, 1, dtype=torch.bool)
    tok, time, valid, ins, merged = push_merge(tok, time, valid, a, torch.tensor([0]), one)
    tok, time, valid, ins, merged = push_merge(tok, time, valid, b, torch.tensor([1]), one)
    assert valid.all() and ins.tolist() == [1] and merged.tolist() == [0]
    near_b = torch.tensor([[[0.2, 1.0]]])  # closer to b (cosine) than to a
    tok, time, valid, ins, merged = push_merge(tok, time, valid, near_b, torch.tensor([7]), one)
    assert ins.tolist() == [0] and merged.tolist() == [1] and valid.sum() == 2
    torch.testing.assert_close(tok[0, 0], torch.tensor([1.0, 0.0]))  # a untouched
    torch.testing.assert_close(tok[0, 1], torch.tensor([0.1, 1.0]))  # (b + near_b) / 2
    assert time[0].tolist() == [0, 7]  # the merged entry was refreshed


def test_merge_within_one_push_and_gradients_reach_both_tokens():
    tok, time, valid = bank(s=1, d=2)
    new = torch.tensor([[[1.0, 0.0], [3.0, 0.0]]], requires_grad=True)
    out, time, valid, ins, merged = push_merge(tok, time, valid, new, torch.tensor([0]), torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(out[0, 0], torch.tensor([2.0, 0.0]))
    assert ins.tolist() == [1] and merged.tolist() == [1]
    out.sum().backward()
    torch.testing.assert_close(new.grad, torch.full((1, 2, 2), 0.5))


def test_merge_skips_unmasked_tokens():
    tok, time, valid = bank(s=2, d=2)
    out = push_merge(tok, time, valid, torch.ones(1, 3, 2), torch.tensor([0]), torch.zeros(1, 3, dtype=torch.bool))
    assert not out[2].any() and out[3].tolist() == [0] and out[4].tolist() == [0]


# ---------------------------------------------------------------------------------------------
# the module
# ---------------------------------------------------------------------------------------------


def small(**overrides):
    return get_config("tiny").replace(**{"uma.dim": 32, "uma.llm_dim": 16, "uma.num_read": 4, "memory.token_bank": 6,
                                         "policy.memory_type": "token2d", **overrides})


def step(module, memory, t, z_2d, write=True):
    b = z_2d.shape[0]
    td = TensorDict({"policy": {"z_2d": z_2d}, "uma": {"read_queries": torch.randn(b, 4, 32)}, "memory": memory,
                     "step_count": torch.full((b, 1), t), "write_memory": torch.full((b, 1), write)}, [b])
    return module(td)


@pytest.mark.parametrize("consolidation", ["fifo", "merge"])
def test_token_memory_reads_writes_and_stays_bounded(consolidation):
    torch.manual_seed(0)
    module = TokenMemory(small(**{"memory.token_consolidation": consolidation}))
    memory = module.initial_state(2)
    sizes = []
    for t in range(4):
        td = step(module, memory, t, torch.randn(2, 4, 16))
        assert td["uma", "z_mem"].shape == (2, 4, 16) and torch.isfinite(td["uma", "z_mem"]).all()
        memory = td["next", "memory"]
        sizes.append(int(memory["valid"][0].sum()))
    assert sizes == [4, 6, 6, 6]  # 4 tokens a step into 6 entries
    if consolidation == "fifo":  # the bank holds the last step's 4 tokens and 2 of the one before
        assert memory["time"][0].tolist() == [2, 2, 3, 3, 3, 3]
    else:
        assert (memory["time"][0] >= 0).all() and td["uma", "pruned"][0] == 4  # all 4 merged
    # no write where write_memory is False
    td = step(module, memory, 4, torch.randn(2, 4, 16), write=False)
    assert torch.equal(td["next", "memory", "token"], memory["token"])


def test_token_memory_reads_the_bank_and_its_age():
    torch.manual_seed(0)
    module = TokenMemory(small()).eval()
    z = torch.randn(1, 4, 16)
    empty = module.initial_state(1)
    full = step(module, empty, 0, z)["next", "memory"]
    with torch.no_grad():
        read_empty = step(module, empty, 1, z, write=False)["uma", "z_mem"]
        queries = torch.randn(1, 4, 32)
        td = lambda mem, t: TensorDict({"policy": {"z_2d": z}, "uma": {"read_queries": queries}, "memory": mem,  # noqa: E731
                                        "step_count": torch.full((1, 1), t)}, [1])
        a, b, c = (module(td(m, t))["uma", "z_mem"] for m, t in ((full, 1), (full, 9), (empty, 1)))
    assert not torch.allclose(a, c)  # the stored tokens are read
    assert not torch.allclose(a, b)  # and their age (PE_T) matters
    assert torch.isfinite(read_empty).all()


def test_primer_and_bad_config():
    cfg = small()
    primer = token_memory_primer(cfg)
    keys = set(primer.primers.keys(True, True))
    assert {("memory", "token"), ("memory", "time"), ("memory", "valid"), ("policy", "subtask")} <= keys
    assert primer.primers["memory", "token"].shape[-2:] == (6, 32)
    assert set(TokenMemory(cfg).make_tensordict_primer().primers.keys(True, True)) == keys
    # memory_primer (what make_env(..., memory=cfg) installs) gives the bank for this variant
    from gm_rl.modules.gaussian_memory import memory_primer

    assert set(memory_primer(cfg).primers.keys(True, True)) == keys
    with pytest.raises(ValueError, match=r"MemoryConfig.token_consolidation must be one of \['fifo', 'merge'\]"):
        TokenMemory(small(**{"memory.token_consolidation": "lru"}))
    with pytest.raises(ValueError, match="MemoryConfig.token_bank"):
        TokenMemory(small(**{"memory.token_bank": 0}))
    module = TokenMemory(cfg)
    with pytest.raises(ValueError, match=r"\('memory','token'\) must be"):
        step(module, empty_bank(1, 5, 32), 0, torch.randn(1, 4, 16))
    with pytest.raises(KeyError, match="whole Config"):
        module(TensorDict({"policy": {"z_2d": torch.randn(1, 4, 16)}, "step_count": torch.zeros(1, 1)}, [1]))

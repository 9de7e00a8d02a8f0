"""Hugging Face adapters (``hf_backbone``, ``hf_vision``, ``clip_text``) on tiny random models; no downloads."""
import string

import pytest
import torch

from gm_rl.modules.clip_text import embed_clip_text, load_clip_text
from gm_rl.modules.hf_backbone import HFCausalLM, tiny_llama_config
from gm_rl.modules.hf_vision import HFVisionTower, tiny_dinov2_config, tiny_siglip_config

DIM = 16


@pytest.fixture
def lm():
    torch.manual_seed(0)
    return HFCausalLM(tiny_llama_config(), dim=DIM, lora_rank=4)


def test_causal_lm_shape_and_trainable_params(lm):
    assert lm(torch.randn(2, 5, DIM)).shape == (2, 5, DIM)
    trainable = [n for n, p in lm.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n or n.startswith(("in_proj.", "out_proj.")) for n in trainable)
    assert any("lora_" in n for n in trainable)
    full = HFCausalLM(tiny_llama_config(), dim=DIM, lora_rank=None)
    assert all(p.requires_grad for p in full.parameters())


def test_causal_lm_lora_trains(lm):
    torch.manual_seed(1)
    x, y = torch.randn(2, 5, DIM), torch.randn(2, 5, DIM)
    opt = torch.optim.Adam([p for p in lm.parameters() if p.requires_grad], lr=1e-2)
    lora_b = {n: p.detach().clone() for n, p in lm.named_parameters() if "lora_B" in n}
    losses = []
    for _ in range(20):
        loss = torch.nn.functional.mse_loss(lm(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    params = dict(lm.named_parameters())
    assert any(not torch.equal(params[n], v) for n, v in lora_b.items())
    assert losses[-1] < losses[0]


def test_causal_lm_is_causal(lm):
    x = torch.randn(1, 5, DIM)
    x2 = x.clone()
    x2[:, 4] += 1.0
    with torch.no_grad():
        a, b = lm(x), lm(x2)
    torch.testing.assert_close(a[:, :4], b[:, :4])
    assert not torch.allclose(a[:, 4], b[:, 4])


def test_causal_lm_bad_input(lm):
    with pytest.raises(ValueError, match=f"{DIM}"):
        lm(torch.randn(2, 5, DIM + 1))
    with pytest.raises(ValueError, match=f"{DIM}"):
        lm(torch.randn(5, DIM))


def test_missing_paths_raise(tmp_path):
    missing = str(tmp_path / "nope")
    for build in (lambda: HFCausalLM(missing, dim=DIM), lambda: HFVisionTower(missing, dim=DIM),
                  lambda: load_clip_text(missing)):
        with pytest.raises(FileNotFoundError, match="nope"):
            build()


@pytest.mark.parametrize("config, patches", [(tiny_dinov2_config, 16 + 1), (tiny_siglip_config, 16)])
def test_vision_tower(config, patches):
    torch.manual_seed(0)
    tower = HFVisionTower(config(), dim=DIM)
    images = torch.rand(2, 3, 48, 40)  # not the model's 32x32: the tower resizes
    tokens = tower(images)
    assert tokens.shape == (2, patches, DIM)  # (32/8)^2 patches, plus CLS for DINOv2
    tokens.square().mean().backward()
    assert all(p.grad is None and not p.requires_grad for p in tower.tower.parameters())
    assert tower.proj.weight.grad is not None and tower.proj.weight.grad.abs().sum() > 0


def _save_tiny_clip(folder):
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    # transformers 5's CLIPTokenizer takes the vocab/merges themselves (not file paths).
    words = ["<|startoftext|>", "<|endoftext|>", "th", "the</w>"]
    chars = list(string.ascii_lowercase) + [c + "</w>" for c in string.ascii_lowercase]
    vocab = {t: i for i, t in enumerate(words + chars)}
    tokenizer = CLIPTokenizer(vocab=vocab, merges=[("t", "h"), ("th", "e</w>")])
    config = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                            num_attention_heads=2, projection_dim=24, max_position_embeddings=77,
                            bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                            pad_token_id=tokenizer.pad_token_id)
    torch.manual_seed(0)
    CLIPTextModelWithProjection(config).save_pretrained(folder)
    tokenizer.save_pretrained(folder)


def test_clip_text(tmp_path):
    _save_tiny_clip(tmp_path)
    tokenizer, model = load_clip_text(str(tmp_path))
    assert not any(p.requires_grad for p in model.parameters()) and not model.training
    emb = embed_clip_text(tokenizer, model, ["pick the cube", "open the drawer " * 40])  # 2nd is > 77 tokens
    assert emb.shape == (2, 24)
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(2))
    again = embed_clip_text(tokenizer, model, ["pick the cube"])
    torch.testing.assert_close(again[0], emb[0], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(emb[0], emb[1])


def test_text_encoder_uses_a_local_clip_folder(tmp_path):
    from gm_rl.modules.text_encoder import TextEncoder

    _save_tiny_clip(tmp_path)
    enc = TextEncoder(str(tmp_path))
    emb = enc.embed(["touch the red lid", "touch the red lid", "put the cube in the bin"])
    assert emb.shape == (3, enc.dim)
    torch.testing.assert_close(emb[0], emb[1])
    with pytest.raises(FileNotFoundError, match="nope"):
        TextEncoder(str(tmp_path / "nope")).embed(["x"])

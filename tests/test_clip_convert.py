"""OpenAI / open_clip text-tower checkpoints convert to CLIPTextModelWithProjection exactly.

The reference below is an independent implementation of OpenAI CLIP's `encode_text`
(model.py: token + positional embedding, pre-LN residual blocks with a causal mask and
QuickGELU, ln_final, the state at argmax(ids) = <|endoftext|>, @ text_projection),
written against the OpenAI state-dict names directly.
"""
from __future__ import annotations

import math

import pytest
import torch

from vlp.core.errors import VLPError
from pipeline.clip_convert import convert_openai_text_tower, load_checkpoint_state_dict, text_tower_dims
from pipeline.embed import EncodeConfig, encode_texts
from pipeline.lm_loading import load_lm
from pipeline.lm_registry import LMSpec, get_spec
from pipeline.tokenizers import load_clip_tokenizer

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")

W, LAYERS, HEADS, CTX, VOCAB, PROJ = 64, 2, 4, 77, 49408, 48
SPEC = LMSpec(id="clip-convert-test", arch="clip", width=W, layers=LAYERS, heads=HEADS, proj=PROJ, vocab=VOCAB,
              max_length=CTX, tokenizer="clip-bpe", pooling="eot", normalize=False)
PROMPTS = [
    "a car 12.5 m ahead, moving left at 3.1 m/s",
    "The ego car goes straight; future: (1.0, 0.0), (2.1, 0.1), (3.3, 0.2).",
    "pedestrian",
    "a truck's trailer at x=-4.25 m, y=7.00 m; it'll stop!",
]


def openai_text_state_dict(seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    r = lambda *s, std=0.05: torch.randn(*s, generator=g) * std  # noqa: E731
    sd = {
        "token_embedding.weight": r(VOCAB, W, std=0.1),
        "positional_embedding": r(CTX, W, std=0.1),
        "ln_final.weight": 1 + r(W, std=0.1),
        "ln_final.bias": r(W),
        "text_projection": r(W, PROJ, std=W**-0.5),
        "logit_scale": torch.tensor(math.log(100.0)),
        "visual.conv1.weight": r(8, 3, 4, 4),  # vision tower: ignored
    }
    for i in range(LAYERS):
        p = f"transformer.resblocks.{i}."
        sd |= {
            p + "ln_1.weight": 1 + r(W, std=0.1), p + "ln_1.bias": r(W),
            p + "attn.in_proj_weight": r(3 * W, W, std=W**-0.5), p + "attn.in_proj_bias": r(3 * W),
            p + "attn.out_proj.weight": r(W, W, std=W**-0.5), p + "attn.out_proj.bias": r(W),
            p + "ln_2.weight": 1 + r(W, std=0.1), p + "ln_2.bias": r(W),
            p + "mlp.c_fc.weight": r(4 * W, W, std=W**-0.5), p + "mlp.c_fc.bias": r(4 * W),
            p + "mlp.c_proj.weight": r(W, 4 * W, std=(4 * W) ** -0.5), p + "mlp.c_proj.bias": r(W),
        }
    return sd


def reference_encode_text(sd: dict, ids: torch.Tensor, heads: int) -> torch.Tensor:
    """OpenAI CLIP encode_text. ids (B, 77) padded with 0 -> (B, P)."""
    B, T = ids.shape
    x = sd["token_embedding.weight"][ids] + sd["positional_embedding"][:T]  # (B, T, W)
    mask = torch.full((T, T), float("-inf")).triu(1)  # (T, T) causal
    ln = lambda t, p: torch.nn.functional.layer_norm(t, (t.shape[-1],), sd[p + ".weight"], sd[p + ".bias"], 1e-5)  # noqa: E731
    dh = W // heads
    for i in range(LAYERS):
        p = f"transformer.resblocks.{i}."
        h = ln(x, p + "ln_1")
        qkv = h @ sd[p + "attn.in_proj_weight"].T + sd[p + "attn.in_proj_bias"]  # (B, T, 3W)
        q, k, v = (t.reshape(B, T, heads, dh).transpose(1, 2) for t in qkv.split(W, dim=-1))  # (B, H, T, dh)
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dh) + mask, dim=-1) @ v  # (B, H, T, dh)
        a = a.transpose(1, 2).reshape(B, T, W)  # (B, T, W)
        x = x + a @ sd[p + "attn.out_proj.weight"].T + sd[p + "attn.out_proj.bias"]
        h = ln(x, p + "ln_2") @ sd[p + "mlp.c_fc.weight"].T + sd[p + "mlp.c_fc.bias"]  # (B, T, 4W)
        h = h * torch.sigmoid(1.702 * h)  # QuickGELU
        x = x + h @ sd[p + "mlp.c_proj.weight"].T + sd[p + "mlp.c_proj.bias"]
    x = ln(x, "ln_final")  # (B, T, W)
    return x[torch.arange(B), ids.argmax(dim=-1)] @ sd["text_projection"]  # (B, P)


def openai_ids(texts) -> torch.Tensor:
    """clip.tokenize: [sot] + ids + [eot], zero-padded to 77."""
    tok = load_clip_tokenizer()
    ids, _, _ = tok.encode_batch(texts, max_length=CTX)
    out = torch.zeros(len(texts), CTX, dtype=torch.long)
    for r, seq in enumerate(ids):
        out[r, : len(seq)] = torch.tensor(seq)
    return out


def test_dims_are_read_from_tensor_shapes():
    dims = text_tower_dims(openai_text_state_dict(), heads=HEADS)
    assert dims == dict(width=W, vocab=VOCAB, context=CTX, layers=LAYERS, heads=HEADS, proj=PROJ, mlp=4 * W)
    assert text_tower_dims(openai_text_state_dict())["heads"] == W // 64  # OpenAI's rule when not given


def test_key_map_splits_in_proj_and_transposes_projection():
    sd = openai_text_state_dict()
    hf, _ = convert_openai_text_tower(sd, heads=HEADS)
    w = sd["transformer.resblocks.1.attn.in_proj_weight"]
    assert torch.equal(hf["text_model.encoder.layers.1.self_attn.k_proj.weight"], w[W:2 * W])
    assert torch.equal(hf["text_model.encoder.layers.1.mlp.fc2.weight"], sd["transformer.resblocks.1.mlp.c_proj.weight"])
    assert torch.equal(hf["text_model.final_layer_norm.bias"], sd["ln_final.bias"])
    assert torch.equal(hf["text_projection.weight"], sd["text_projection"].T)
    assert not any(k.startswith("visual") or "logit_scale" in k for k in hf)


def test_converted_model_matches_independent_openai_text_tower(tmp_path):
    sd = openai_text_state_dict()
    path = tmp_path / "tiny-openai-state-dict.pt"
    torch.save({"state_dict": {"module." + k: v for k, v in sd.items()}}, path)  # open_clip/DDP-style nesting
    lm = load_lm(SPEC, weights=path)
    ids = openai_ids(PROMPTS)
    with torch.no_grad():
        ref = reference_encode_text(sd, ids, HEADS)  # (B, P)
        ours_77 = lm.model(input_ids=ids).text_embeds  # padded to 77 as OpenAI
    assert (ours_77 - ref).abs().max().item() <= 1e-5
    # our encoder path (length buckets, dynamic padding) gives the same vectors
    ours, n_tokens, _ = encode_texts(lm, PROMPTS, EncodeConfig(batch_tokens=64))
    assert (torch.from_numpy(ours) - ref).abs().max().item() <= 1e-5
    assert list(n_tokens) == [int((row != 0).sum()) for row in ids]


class _Block(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.ln_1 = torch.nn.LayerNorm(W)
        self.attn = torch.nn.MultiheadAttention(W, HEADS)
        self.ln_2 = torch.nn.LayerNorm(W)
        self.mlp = torch.nn.ModuleDict({"c_fc": torch.nn.Linear(W, 4 * W), "c_proj": torch.nn.Linear(4 * W, W)})


class _Transformer(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.resblocks = torch.nn.ModuleList([_Block() for _ in range(LAYERS)])


class _OpenAITextTower(torch.nn.Module):
    """Module with OpenAI CLIP's parameter names, to write a TorchScript `.pt` archive like OpenAI's."""

    def __init__(self):
        super().__init__()
        self.token_embedding = torch.nn.Embedding(VOCAB, W)
        self.positional_embedding = torch.nn.Parameter(torch.zeros(CTX, W))
        self.transformer = _Transformer()
        self.ln_final = torch.nn.LayerNorm(W)
        self.text_projection = torch.nn.Parameter(torch.zeros(W, PROJ))

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        return self.ln_final(self.token_embedding(ids) + self.positional_embedding) @ self.text_projection


def test_torchscript_archive_loads_and_matches(tmp_path):
    sd = openai_text_state_dict(seed=1)
    sd = {k: v for k, v in sd.items() if not k.startswith("visual") and k != "logit_scale"}
    m = _OpenAITextTower()
    m.load_state_dict(sd)
    path = tmp_path / "RN-tiny.pt"
    torch.jit.script(m).save(str(path))
    assert set(load_checkpoint_state_dict(path)) == set(sd)
    lm = load_lm(SPEC, weights=path)
    ids = openai_ids(PROMPTS)
    with torch.no_grad():
        diff = (lm.model(input_ids=ids).text_embeds - reference_encode_text(sd, ids, HEADS)).abs().max().item()
    assert diff <= 1e-5
    assert lm.weights.kind == "checkpoint" and len(lm.weights.sha256) == 64


def test_wrong_tensor_shape_is_named(tmp_path):
    sd = openai_text_state_dict()
    sd["transformer.resblocks.1.mlp.c_fc.weight"] = torch.zeros(4 * W, W + 1)
    torch.save(sd, tmp_path / "bad.pt")
    with pytest.raises(VLPError, match=r"transformer\.resblocks\.1\.mlp\.c_fc\.weight.*\(256, 65\)"):
        load_lm(SPEC, weights=tmp_path / "bad.pt")


def test_checkpoint_of_another_size_is_refused_for_the_spec(tmp_path):
    torch.save(openai_text_state_dict(), tmp_path / "tiny.pt")
    with pytest.raises(VLPError, match=r"token_embedding\.weight gives width 64.*clip-rn101 expects 512"):
        load_lm(get_spec("clip-rn101"), weights=tmp_path / "tiny.pt")


def test_not_a_clip_checkpoint(tmp_path):
    torch.save({"foo.weight": torch.zeros(2)}, tmp_path / "x.pt")
    with pytest.raises(VLPError, match="token_embedding.weight"):
        load_lm(SPEC, weights=tmp_path / "x.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(VLPError, match="cannot read checkpoint"):
        load_lm(SPEC, weights=tmp_path / "garbage.pt")

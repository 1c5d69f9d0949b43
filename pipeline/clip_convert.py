"""OpenAI / open_clip CLIP text tower -> `transformers.CLIPTextModelWithProjection`.

Key map (OpenAI `model.py` names on the left; open_clip uses the same names,
optionally under `text.` for CustomTextCLIP and `module.` from DDP):

    token_embedding.weight            -> text_model.embeddings.token_embedding.weight
    positional_embedding              -> text_model.embeddings.position_embedding.weight
    transformer.resblocks.i.ln_1.*    -> text_model.encoder.layers.i.layer_norm1.*
    transformer.resblocks.i.attn.in_proj_{weight,bias}
                                      -> ...layers.i.self_attn.{q,k,v}_proj.{weight,bias} (split in 3)
    transformer.resblocks.i.attn.out_proj.*  -> ...layers.i.self_attn.out_proj.*
    transformer.resblocks.i.ln_2.*    -> ...layers.i.layer_norm2.*
    transformer.resblocks.i.mlp.c_fc.*   -> ...layers.i.mlp.fc1.*
    transformer.resblocks.i.mlp.c_proj.* -> ...layers.i.mlp.fc2.*
    ln_final.*                        -> text_model.final_layer_norm.*
    text_projection (W, P)            -> text_projection.weight (P, W) = text_projection.T

Dims come from the tensors' shapes (width, vocab, context, layers, projection);
heads are not visible in shapes: OpenAI's rule `width // 64` unless given.
Vision-tower keys (`visual.*`), `logit_scale` and buffers (`attn_mask`) are ignored.
"""
from __future__ import annotations

import re
import zipfile
from pathlib import Path

from vlp.core.errors import VLPError

_BLOCK = re.compile(r"^transformer\.resblocks\.(\d+)\.(.+)$")


def load_checkpoint_state_dict(path: str | Path) -> dict:
    """State dict of an OpenAI `.pt` TorchScript archive, or of a `torch.save`d / safetensors state dict."""
    import torch

    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return dict(load_file(str(path)))
    is_jit = False
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
        # TorchScript archives hold compiled code (`<root>/code/...`); plain torch.save zips do not.
        is_jit = any("/code/" in n for n in names)
    try:
        if is_jit:
            import warnings

            with warnings.catch_warnings():  # torch.jit is deprecated, but OpenAI's release files are TorchScript
                warnings.simplefilter("ignore", DeprecationWarning)
                sd = torch.jit.load(str(path), map_location="cpu").state_dict()
        else:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a user error here
        raise VLPError(f"cannot read checkpoint {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
    for key in ("state_dict", "model", "module"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    if not isinstance(sd, dict):
        raise VLPError(f"checkpoint {path}: expected a state dict or a TorchScript CLIP model, got {type(sd).__name__}")
    return dict(sd)


def _strip_prefixes(sd: dict) -> dict:
    out = {}
    for k, v in sd.items():
        if k.startswith("module."):
            k = k[len("module."):]
        out[k] = v
    if not any(k.startswith("transformer.resblocks.") for k in out) and any(k.startswith("text.transformer.") for k in out):
        out = {k[len("text."):]: v for k, v in out.items() if k.startswith("text.")}
    return out


def text_tower_dims(sd: dict, heads: int | None = None, source: str = "checkpoint") -> dict:
    """Dims of the OpenAI-format text tower in `sd`, read from tensor shapes."""
    sd = _strip_prefixes(sd)
    for key in ("token_embedding.weight", "positional_embedding", "ln_final.weight", "text_projection"):
        if key not in sd:
            raise VLPError(f"{source}: no tensor {key!r}; not an OpenAI/open_clip CLIP text tower")
    vocab, width = tuple(sd["token_embedding.weight"].shape)
    ctx = sd["positional_embedding"].shape[0]
    blocks = sorted({int(m.group(1)) for k in sd if (m := _BLOCK.match(k))})
    if not blocks or blocks != list(range(len(blocks))):
        raise VLPError(f"{source}: transformer.resblocks.* are missing or not numbered 0..N-1")
    tp = sd["text_projection"]
    if tp.ndim != 2 or tp.shape[0] != width:
        raise VLPError(f"{source}: text_projection has shape {tuple(tp.shape)}, expected ({width}, P)")
    heads = heads or max(1, width // 64)
    if width % heads:
        raise VLPError(f"{source}: width {width} is not divisible by {heads} heads")
    mlp = sd["transformer.resblocks.0.mlp.c_fc.weight"].shape[0] if "transformer.resblocks.0.mlp.c_fc.weight" in sd else 4 * width
    return dict(width=width, vocab=vocab, context=ctx, layers=len(blocks), heads=heads, proj=tp.shape[1], mlp=mlp)


def convert_openai_text_tower(sd: dict, heads: int | None = None, source: str = "checkpoint"):
    """-> (hf_state_dict for CLIPTextModelWithProjection, dims). Every tensor's shape is checked."""
    sd = _strip_prefixes(sd)
    dims = text_tower_dims(sd, heads=heads, source=source)
    W, M = dims["width"], dims["mlp"]

    def take(key, shape):
        if key not in sd:
            raise VLPError(f"{source}: missing tensor {key!r}")
        t = sd[key]
        if tuple(t.shape) != tuple(shape):
            raise VLPError(f"{source}: tensor {key!r} has shape {tuple(t.shape)}, expected {tuple(shape)}")
        return t.detach().float().clone()

    out = {
        "text_model.embeddings.token_embedding.weight": take("token_embedding.weight", (dims["vocab"], W)),
        "text_model.embeddings.position_embedding.weight": take("positional_embedding", (dims["context"], W)),
        "text_model.final_layer_norm.weight": take("ln_final.weight", (W,)),
        "text_model.final_layer_norm.bias": take("ln_final.bias", (W,)),
        "text_projection.weight": take("text_projection", (W, dims["proj"])).T.contiguous(),  # (P, W)
    }
    for i in range(dims["layers"]):
        src, dst = f"transformer.resblocks.{i}.", f"text_model.encoder.layers.{i}."
        w = take(src + "attn.in_proj_weight", (3 * W, W))  # rows: q | k | v
        b = take(src + "attn.in_proj_bias", (3 * W,))
        for j, name in enumerate(("q_proj", "k_proj", "v_proj")):
            out[dst + f"self_attn.{name}.weight"] = w[j * W:(j + 1) * W].clone()
            out[dst + f"self_attn.{name}.bias"] = b[j * W:(j + 1) * W].clone()
        out[dst + "self_attn.out_proj.weight"] = take(src + "attn.out_proj.weight", (W, W))
        out[dst + "self_attn.out_proj.bias"] = take(src + "attn.out_proj.bias", (W,))
        for a, h in (("ln_1", "layer_norm1"), ("ln_2", "layer_norm2")):
            out[dst + f"{h}.weight"] = take(src + f"{a}.weight", (W,))
            out[dst + f"{h}.bias"] = take(src + f"{a}.bias", (W,))
        out[dst + "mlp.fc1.weight"] = take(src + "mlp.c_fc.weight", (M, W))
        out[dst + "mlp.fc1.bias"] = take(src + "mlp.c_fc.bias", (M,))
        out[dst + "mlp.fc2.weight"] = take(src + "mlp.c_proj.weight", (W, M))
        out[dst + "mlp.fc2.bias"] = take(src + "mlp.c_proj.bias", (W,))
    return out, dims


def check_dims_against_spec(dims: dict, spec, source: str) -> None:
    """Refuse weights whose shapes do not match the spec, naming the tensor that shows it."""
    checks = [
        ("width", spec.width, "token_embedding.weight", "dim 1"),
        ("vocab", spec.vocab, "token_embedding.weight", "dim 0"),
        ("context", spec.max_length, "positional_embedding", "dim 0"),
        ("layers", spec.layers, "transformer.resblocks.*", "count"),
        ("proj", spec.proj, "text_projection", "dim 1"),
        ("mlp", spec.mlp_ratio * spec.width, "transformer.resblocks.0.mlp.c_fc.weight", "dim 0"),
    ]
    for name, want, tensor, where in checks:
        if want is not None and dims[name] != want:
            raise VLPError(
                f"{source}: tensor {tensor} gives {name} {dims[name]} ({where}), but --lm {spec.id} expects {want}"
            )


def build_clip_config(spec, dims: dict | None = None):
    """`CLIPTextConfig` for a spec (dims from a checkpoint override nothing: they were checked equal)."""
    from transformers import CLIPTextConfig

    return CLIPTextConfig(
        vocab_size=spec.vocab,
        hidden_size=spec.width,
        intermediate_size=spec.mlp_ratio * spec.width,
        projection_dim=spec.proj or spec.width,
        num_hidden_layers=spec.layers,
        num_attention_heads=spec.heads,
        max_position_embeddings=spec.max_length,
        hidden_act=spec.act,
        layer_norm_eps=1e-5,
        bos_token_id=49406,
        eos_token_id=49407,  # pooled at the first <|endoftext|>
        pad_token_id=0,
    )


def clip_model_from_openai(sd: dict, spec, source: str = "checkpoint"):
    """A `CLIPTextModelWithProjection` (fp32, eval) holding the converted OpenAI text tower."""
    from transformers import CLIPTextModelWithProjection

    hf_sd, dims = convert_openai_text_tower(sd, heads=spec.heads, source=source)
    check_dims_against_spec(dims, spec, source)
    model = CLIPTextModelWithProjection(build_clip_config(spec))
    missing, unexpected = model.load_state_dict(hf_sd, strict=False)
    missing = [k for k in missing if not k.endswith("position_ids")]
    if missing or unexpected:
        raise VLPError(f"{source}: conversion left tensors unset {missing[:3]} / unused {unexpected[:3]}")
    return model.eval()

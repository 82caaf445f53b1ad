"""umT5 encoder checkpoints -> our tree (forewam_jax/umt5.py), WAN_SPEC.md §4.3.

Layouts, detected from the keys:
* `wan`: `models_t5_umt5-xxl-enc-bf16.pth` (token_embedding, blocks.{i}.attn.q, ..., norm).
* `transformers`: a `UMT5EncoderModel` state dict / `text_encoder/` safetensors (shared or
  encoder.embed_tokens, encoder.block.{i}.layer.0.SelfAttention.q, ..., encoder.final_layer_norm).
"""

from __future__ import annotations

import re

import numpy as np

from forewam_jax.umt5 import UMT5Config
from forewam_jax.weights.common import load_tree
from forewam_jax.weights.io import Checkpoint, CheckpointError, open_checkpoint

# our path (without the layer axis) <- wan suffix, transformers suffix, needs transpose
_BLOCK = {
    ("norm1", "scale"): ("norm1.weight", "layer.0.layer_norm.weight", False),
    ("attn", "q", "kernel"): ("attn.q.weight", "layer.0.SelfAttention.q.weight", True),
    ("attn", "k", "kernel"): ("attn.k.weight", "layer.0.SelfAttention.k.weight", True),
    ("attn", "v", "kernel"): ("attn.v.weight", "layer.0.SelfAttention.v.weight", True),
    ("attn", "o", "kernel"): ("attn.o.weight", "layer.0.SelfAttention.o.weight", True),
    ("pos_embedding", "embedding"): ("pos_embedding.embedding.weight",
                                     "layer.0.SelfAttention.relative_attention_bias.weight", False),
    ("norm2", "scale"): ("norm2.weight", "layer.1.layer_norm.weight", False),
    ("ffn", "gate", "kernel"): ("ffn.gate.0.weight", "layer.1.DenseReluDense.wi_0.weight", True),
    ("ffn", "fc1", "kernel"): ("ffn.fc1.weight", "layer.1.DenseReluDense.wi_1.weight", True),
    ("ffn", "fc2", "kernel"): ("ffn.fc2.weight", "layer.1.DenseReluDense.wo.weight", True),
}
_TOP = {
    ("token_embedding", "embedding"): (("token_embedding.weight",), ("shared.weight", "encoder.embed_tokens.weight")),
    ("norm", "scale"): (("norm.weight",), ("encoder.final_layer_norm.weight",)),
}
_BLOCK_RE = {"wan": re.compile(r"^blocks\.(\d+)\.(.+)$"), "transformers": re.compile(r"^encoder\.block\.(\d+)\.(.+)$")}


def detect_t5_layout(keys) -> str:
    keys = list(keys)
    if any(k.startswith("blocks.") for k in keys) and "token_embedding.weight" in keys:
        return "wan"
    if any(k.startswith("encoder.block.") for k in keys):
        return "transformers"
    raise CheckpointError(f"unrecognised umT5 checkpoint layout (first keys {keys[:5]})")


def _find(ckpt, names):
    for n in names:
        if n in ckpt:
            return ckpt[n]
    return None


def infer_t5_config(ckpt: Checkpoint, layout: str) -> UMT5Config:
    col = 0 if layout == "wan" else 1
    emb = _find(ckpt, _TOP[("token_embedding", "embedding")][col])
    rx = _BLOCK_RE[layout]
    layers = {int(m.group(1)) for k in ckpt if (m := rx.match(k))}
    pre = "blocks.0." if layout == "wan" else "encoder.block.0."
    q = _find(ckpt, [pre + _BLOCK[("attn", "q", "kernel")][col]])
    rel = _find(ckpt, [pre + _BLOCK[("pos_embedding", "embedding")][col]])
    ff = _find(ckpt, [pre + _BLOCK[("ffn", "gate", "kernel")][col]])
    if emb is None or q is None or rel is None or ff is None or not layers:
        raise CheckpointError(f"{ckpt.path}: umT5 checkpoint ({layout} layout) lacks the embedding or block 0; "
                              f"first keys {list(ckpt)[:5]}")
    heads = rel.shape[1]
    return UMT5Config(vocab_size=emb.shape[0], d_model=emb.shape[1], num_heads=heads, d_kv=q.shape[0] // heads,
                      d_ff=ff.shape[0], num_layers=max(layers) + 1, num_buckets=rel.shape[0])


def convert_t5(path_or_ckpt, *, dtype=None, cfg: UMT5Config | None = None) -> tuple[dict, dict]:
    """-> (params as nested np.ndarray, info {"config": UMT5Config, "layout", "source", "files",
    "format", "num_params"}). Keeps the checkpoint dtype (bf16 stays bf16) unless `dtype` is given.
    Raises CheckpointError naming the file and every missing/unexpected/bad key."""
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, Checkpoint) else open_checkpoint(path_or_ckpt)
    layout = detect_t5_layout(ckpt.keys())
    cfg = cfg or infer_t5_config(ckpt, layout)
    col = 0 if layout == "wan" else 1
    n = cfg.num_layers
    shapes = {
        ("norm1", "scale"): (cfg.d_model,), ("norm2", "scale"): (cfg.d_model,),
        ("attn", "q", "kernel"): (cfg.d_model, cfg.inner), ("attn", "k", "kernel"): (cfg.d_model, cfg.inner),
        ("attn", "v", "kernel"): (cfg.d_model, cfg.inner), ("attn", "o", "kernel"): (cfg.inner, cfg.d_model),
        ("pos_embedding", "embedding"): (cfg.num_buckets, cfg.num_heads),
        ("ffn", "gate", "kernel"): (cfg.d_model, cfg.d_ff), ("ffn", "fc1", "kernel"): (cfg.d_model, cfg.d_ff),
        ("ffn", "fc2", "kernel"): (cfg.d_ff, cfg.d_model),
    }
    expected = {("blocks",) + p: (n,) + s for p, s in shapes.items()}
    expected[("token_embedding", "embedding")] = (cfg.vocab_size, cfg.d_model)
    expected[("norm", "scale")] = (cfg.d_model,)
    transposed = {("blocks",) + p for p, v in _BLOCK.items() if v[2]}
    by_suffix = {v[col]: ("blocks",) + p for p, v in _BLOCK.items()}
    top = {name: p for p, v in _TOP.items() for name in v[col]}
    rx = _BLOCK_RE[layout]

    def assign(key):
        if key in top:
            return top[key], None, lambda a: a
        m = rx.match(key)
        if m and m.group(2) in by_suffix:
            p = by_suffix[m.group(2)]
            return p, int(m.group(1)), (lambda a: a.T) if p in transposed else (lambda a: a)
        return None

    def shape_of(shape, path):
        return tuple(shape[::-1]) if path in transposed else tuple(shape)

    tree = load_tree(ckpt, assign, expected, {p for p in expected if p[0] == "blocks"}, n,
                     f"umT5 ({layout} layout)", dtype=dtype, shape_of=shape_of)
    info = {"config": cfg, "layout": layout, "source": ckpt.path, "files": list(ckpt.files), "format": ckpt.format,
            "num_params": int(sum(int(np.prod(s)) for s in expected.values()))}
    return tree, info

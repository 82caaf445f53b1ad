"""Instruction text -> DiT context: tokenizer, umT5 encoder, the Wan context rule, and a cache.

    python -m forewam_jax.text embed --t5 models_t5_umt5-xxl-enc-bf16.pth --tokenizer google/umt5-xxl \
        --instructions instructions.txt --out contexts.safetensors
    python -m forewam_jax.text embed --fallback-dim 32 --instructions instructions.txt --out ctx.safetensors

Wan context rule (WAN_SPEC §4.5): encode the 512-token padded prompt with its mask, keep the first
seq_len = sum(mask) rows (real tokens including </s>); `model.build_context` zero-pads back to 512.

The *fallback* encoder (`TextEncoder.fallback`) is NOT a language model: a byte-level tokenizer and a
tiny umT5 with random weights frozen by a fixed seed. It only keeps small presets runnable without the
5.7B-parameter umT5-XXL; contexts it makes are labelled `encoder=fallback-...` in every cache file.
"""

from __future__ import annotations

import argparse
import html
import json
import os
import re
import sys
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from forewam_jax.umt5 import UMT5Config, init_umt5, umt5_encode

PAD_ID, EOS_ID, UNK_ID = 0, 1, 2


def clean_text(text: str) -> str:
    """Wan's prompt cleaning: ftfy (if installed), html-unescape twice, strip, collapse whitespace."""
    try:
        import ftfy

        text = ftfy.fix_text(text)
    except ImportError:
        pass
    text = html.unescape(html.unescape(text)).strip()
    return re.sub(r"\s+", " ", text)


class Tokenizer:
    """umT5 tokenizer from the user's files: a sentencepiece `spiece.model`, or a `tokenizer.json`
    (transformers/tokenizers format), or a folder holding either. Never downloads."""

    def __init__(self, encode_fn, name: str):
        self._encode = encode_fn
        self.name = name

    @classmethod
    def from_path(cls, path: str | os.PathLike) -> "Tokenizer":
        p = Path(path)
        if p.is_dir():
            for cand in ("spiece.model", "tokenizer.json"):
                if (p / cand).exists():
                    return cls.from_path(p / cand)
            raise FileNotFoundError(f"tokenizer folder {p} holds neither spiece.model nor tokenizer.json")
        if not p.exists():
            raise FileNotFoundError(f"tokenizer file {p} does not exist")
        if p.suffix == ".model":
            try:
                import sentencepiece as spm
            except ImportError as e:
                raise ImportError(f"reading {p} needs the sentencepiece package: pip install sentencepiece") from e
            sp = spm.SentencePieceProcessor(model_file=str(p))
            return cls(lambda t: list(sp.encode(t)), f"sentencepiece:{p.name}")
        if p.suffix == ".json":
            try:
                from tokenizers import Tokenizer as HFTokenizer
            except ImportError as e:
                raise ImportError(f"reading {p} needs the tokenizers package: pip install tokenizers") from e
            tok = HFTokenizer.from_file(str(p))
            # Special tokens are appended below, once, for both back ends.
            return cls(lambda t: [i for i in tok.encode(t, add_special_tokens=False).ids], f"tokenizers:{p.name}")
        raise ValueError(f"unknown tokenizer file {p}: expected spiece.model or tokenizer.json")

    @classmethod
    def bytes(cls) -> "Tokenizer":
        """Byte-level fallback: id = byte + 3 (0 pad, 1 eos, 2 unk)."""
        return cls(lambda t: [b + 3 for b in t.encode("utf-8")], "bytes")

    def __call__(self, texts: Sequence[str], max_length: int = 512) -> tuple[np.ndarray, np.ndarray]:
        """-> ids, mask [N, max_length] int32: cleaned text, </s> appended, truncated, zero-padded."""
        ids = np.zeros((len(texts), max_length), np.int32)
        mask = np.zeros((len(texts), max_length), np.int32)
        for i, t in enumerate(texts):
            toks = self._encode(clean_text(t))[: max_length - 1] + [EOS_ID]
            ids[i, : len(toks)] = toks
            mask[i, : len(toks)] = 1
        return ids, mask


class TextEncoder:
    """Thin stateful shell: tokenizer + umT5 parameters -> per-instruction context rows."""

    def __init__(self, params: dict, cfg: UMT5Config, tokenizer: Tokenizer, name: str, dtype=jnp.float32):
        self.params, self.cfg, self.tokenizer, self.name, self.dtype = params, cfg, tokenizer, name, dtype
        self._fn = jax.jit(lambda p, i, m: umt5_encode(p, i, m, cfg, dtype))

    @classmethod
    def fallback(cls, text_dim: int, seed: int = 0) -> "TextEncoder":
        """NOT a language model (see module docstring): byte tokenizer + tiny random frozen umT5."""
        cfg = UMT5Config(vocab_size=259, d_model=text_dim, num_heads=2, d_kv=16, d_ff=2 * text_dim,
                         num_layers=2, max_length=128)
        return cls(init_umt5(cfg, jax.random.key(seed)), cfg, Tokenizer.bytes(),
                   f"fallback-bytes-umt5-d{text_dim}-seed{seed}")

    @classmethod
    def from_checkpoint(cls, t5_path: str, tokenizer_path: str, dtype: str | None = None) -> "TextEncoder":
        from forewam_jax.weights.t5 import convert_t5

        params, info = convert_t5(t5_path, dtype=dtype)
        cfg = info["config"]
        compute = jnp.bfloat16 if params["norm"]["scale"].dtype == jnp.bfloat16 else jnp.float32
        return cls(params, cfg, Tokenizer.from_path(tokenizer_path), f"umt5:{Path(t5_path).name}", compute)

    def encode(self, texts: Sequence[str], batch_size: int = 16) -> list[np.ndarray]:
        """-> one float32 array [seq_len_i, d_model] per text (the Wan context rule's cut)."""
        ids, mask = self.tokenizer(texts, self.cfg.max_length)
        lengths = mask.sum(1)
        out: list[np.ndarray] = []
        for s in range(0, len(texts), batch_size):
            sl = slice(s, s + batch_size)
            # Real-token outputs do not depend on how much padding follows (masked keys, relative
            # positions), so encode at the batch's length rounded up to 32: fewer compilations.
            l = min(self.cfg.max_length, int(-(-lengths[sl].max() // 32) * 32))
            h = np.asarray(self._fn(self.params, jnp.asarray(ids[sl, :l]), jnp.asarray(mask[sl, :l])))
            out += [h[i, :n] for i, n in enumerate(lengths[sl])]
        return out


# ---------------------------------------------------------------------------------------------
# Cache file: safetensors with one tensor per instruction and the texts in the metadata.


def pad_contexts(contexts: Sequence[np.ndarray], max_len: int) -> np.ndarray:
    """Per-instruction contexts ``[L_i, d]`` -> one zero-padded float32 batch ``[B, L, d]``, each row
    cut at ``max_len`` and L the longest kept row."""
    rows = [np.asarray(c, np.float32)[:max_len] for c in contexts]
    out = np.zeros((len(rows), max(r.shape[0] for r in rows), rows[0].shape[-1]), np.float32)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def save_context_cache(path: str | os.PathLike, texts: Sequence[str], contexts: Sequence[np.ndarray],
                       encoder_name: str) -> None:
    from safetensors.numpy import save_file

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tensors = {f"ctx_{i:06d}": np.ascontiguousarray(c, np.float32) for i, c in enumerate(contexts)}
    save_file(tensors, str(tmp), metadata={"texts": json.dumps(list(texts)), "encoder": encoder_name})
    os.replace(tmp, path)  # atomic: a crash never leaves a half-written cache


def load_context_cache(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], str]:
    """-> ({instruction: context [len, d]}, encoder name)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="np") as f:
        meta = f.metadata() or {}
        if "texts" not in meta:
            raise ValueError(f"{path} is not a forewam context cache (no 'texts' metadata)")
        texts = json.loads(meta["texts"])
        return {t: f.get_tensor(f"ctx_{i:06d}") for i, t in enumerate(texts)}, meta.get("encoder", "?")


def _read_instructions(path: str) -> list[str]:
    text = Path(path).read_text()
    if path.endswith(".json"):
        items = json.loads(text)
        if not isinstance(items, list) or not all(isinstance(t, str) for t in items):
            raise ValueError(f"{path}: expected a JSON list of strings")
        return items
    return [line.strip() for line in text.splitlines() if line.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forewam_jax.text")
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("embed", help="compute the umT5 context of a list of instructions once")
    e.add_argument("--t5", help="models_t5_umt5-xxl-enc-bf16.pth or a transformers text_encoder/ folder")
    e.add_argument("--tokenizer", help="spiece.model, tokenizer.json, or a folder holding one")
    e.add_argument("--fallback-dim", type=int, help="use the labelled random fallback encoder of this width")
    e.add_argument("--instructions", required=True, help="text file (one per line) or JSON list")
    e.add_argument("--out", required=True, help="output .safetensors")
    e.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args(argv)
    texts = list(dict.fromkeys(_read_instructions(args.instructions)))  # unique, in order
    if args.fallback_dim:
        enc = TextEncoder.fallback(args.fallback_dim)
    elif args.t5 and args.tokenizer:
        enc = TextEncoder.from_checkpoint(args.t5, args.tokenizer)
    else:
        ap.error("give --t5 and --tokenizer, or --fallback-dim")
    contexts = []
    for s in range(0, len(texts), args.batch_size):
        contexts += enc.encode(texts[s:s + args.batch_size], args.batch_size)
        print(f"embedded {len(contexts)}/{len(texts)} instructions", file=sys.stderr, flush=True)
    save_context_cache(args.out, texts, contexts, enc.name)
    print(f"wrote {args.out} ({len(texts)} instructions, encoder {enc.name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

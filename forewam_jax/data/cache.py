"""Caches so the training loop reads only arrays: VAE latents per clip start, text contexts per instruction.

    cache = build_latent_cache(files, "cache/latents", config, vae_params, start_stride=1)
    cache = open_latent_cache("cache/latents", config, vae_params)   # ValueError if built otherwise
    z, z_t32 = cache.read("pick_up_..._demo", demo=0, rows=[0, 5])    # float32
    build_text_cache(files, "cache/text.safetensors", TextEncoder.fallback(config.video.text_dim))
    contexts = load_text_cache("cache/text.safetensors", config)      # {instruction: [L, text_dim]}

Latents: for each demo and each start t in ``valid_starts(T, spec, start_stride)`` (clips.py: every
``start_stride``-th step, ends clamped), ``z[row]`` = VAE(frames t, t+4, ..., t+32 of agentview | eye-in-hand
side by side) -> [1+F, lh, lw, 16] and ``z_t32[row]`` = VAE(frame t+32 alone) -> [lh, lw, 16], the exact
path of ``forewam_jax.policy.encode_current`` (uint8 -> [-1, 1] -> Wan VAE posterior mean, normalised).
Stored images whose size differs from ``config.image_size`` are resized first (cv2 INTER_AREA when
shrinking, INTER_LINEAR when enlarging; uint8 like the env renders them).

Layout::

    <dir>/cache_meta.json                    format, preset, geometry key, VAE fingerprint, start_stride,
                                             dtype, per dataset file: demo lengths
    <dir>/<file stem>/demo_<i>.z.npy         [n_starts, 1+F, lh, lw, 16] float16 (or float32)
    <dir>/<file stem>/demo_<i>.z_t32.npy     [n_starts, lh, lw, 16]

``.npy`` per demo so readers memory-map them and touch only the rows of a batch. Every file is written
atomically; a rebuild with the same key reuses demos already present (resumable); a cache built with
another preset/geometry or other VAE weights is rejected with a ValueError saying which.
Size: (1 + F + 1) * lh * lw * 16 * 2 bytes per start: 196 KiB for the paper's preset (224 x 448 frame,
28 x 56 latents), 48 KiB for ``small`` (128 x 256), 1 KiB for ``tiny``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from forewam_jax.data.clips import ClipSpec, clip_indices, valid_starts
from forewam_jax.data.hdf5 import Dataset, list_dataset_files, read_dataset

__all__ = ["build_latent_cache", "open_latent_cache", "LatentCache", "make_clip_encoder", "resize_views",
           "vae_fingerprint", "cache_key", "build_text_cache", "load_text_cache", "CACHE_FORMAT"]

CACHE_FORMAT = "forewam-latent-cache/1"
META = "cache_meta.json"


def resize_views(images: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """uint8 [..., h, w, 3] -> uint8 [..., H, W, 3] (no-op when equal)."""
    h, w = images.shape[-3:-1]
    if (h, w) == tuple(hw):
        return images
    import cv2

    interp = cv2.INTER_AREA if hw[0] <= h and hw[1] <= w else cv2.INTER_LINEAR
    flat = images.reshape(-1, h, w, 3)
    out = np.stack([cv2.resize(x, (hw[1], hw[0]), interpolation=interp) for x in flat])
    return out.reshape(images.shape[:-3] + (hw[0], hw[1], 3))


def vae_fingerprint(vae_params) -> str:
    """sha256 over the VAE's leaves (paths, dtypes, shapes, bytes)."""
    import jax

    h = hashlib.sha256()
    for path, leaf in sorted(jax.tree_util.tree_flatten_with_path(vae_params)[0], key=lambda x: jax.tree_util.keystr(x[0])):
        a = np.asarray(leaf)
        h.update(jax.tree_util.keystr(path).encode())
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:32]


def cache_key(config) -> dict:
    """What the latents depend on besides the weights."""
    spec = ClipSpec.from_config(config)
    return json.loads(json.dumps({"preset": config.name, "vae": dataclasses.asdict(config.vae), "image_size": list(config.image_size),
            "num_views": config.num_views, "num_video_frames": config.num_video_frames, "stride": spec.stride,
            "latent_hw": list(config.latent_hw), "compute_dtype": config.dtype}))


def make_clip_encoder(config, vae_params, batch_size: int = 8):
    """-> encode(frames uint8 [B, K, V, H, W, 3], t32 uint8 [B, V, H, W, 3]) -> (z [B, 1+F, lh, lw, 16],
    z_t32 [B, lh, lw, 16]) float32 numpy, jitted once for ``batch_size`` (smaller B is padded)."""
    import jax.numpy as jnp

    params = {"vae": vae_params}
    fn = _clip_encoder_fn(config)

    def run(frames, t32):
        n = frames.shape[0]
        zs, z32s = [], []
        for s in range(0, n, batch_size):
            f, t = frames[s:s + batch_size], t32[s:s + batch_size]
            m = f.shape[0]
            if m < batch_size:
                f = np.concatenate([f, np.repeat(f[-1:], batch_size - m, 0)])
                t = np.concatenate([t, np.repeat(t[-1:], batch_size - m, 0)])
            z, z32 = fn(params, jnp.asarray(f), jnp.asarray(t))
            zs.append(np.asarray(z)[:m])
            z32s.append(np.asarray(z32)[:m])
        return np.concatenate(zs), np.concatenate(z32s)

    return run


@functools.lru_cache(maxsize=None)
def _clip_encoder_fn(config):
    import jax
    import jax.numpy as jnp

    from forewam_jax.policy import encode_current, images_to_frame
    from forewam_jax.vae import encode

    @jax.jit
    def fn(p, frames, t32):
        b, k = frames.shape[:2]
        x = images_to_frame(frames.reshape((b * k,) + frames.shape[2:]))  # [b*k, 1, H, V*W, 3]
        x = x.reshape((b, k) + x.shape[2:])
        z = encode(p["vae"], config.vae, x, dtype=jnp.dtype(config.dtype))
        return z, encode_current(p, t32, config)[:, 0]

    return fn


def _save_npy(path: Path, a: np.ndarray) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        np.save(f, a)
    os.replace(tmp, path)


def _write_meta(root: Path, meta: dict) -> None:
    tmp = root / (META + f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, root / META)


def _check_meta(root: Path, meta: dict, config, fingerprint: str | None) -> None:
    if meta.get("format") != CACHE_FORMAT:
        raise ValueError(f"{root}: not a {CACHE_FORMAT} latent cache (format {meta.get('format')!r})")
    want = cache_key(config)
    have = meta.get("key", {})
    if have != want:
        diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
        raise ValueError(f"{root}: latent cache was built for preset {have.get('preset')!r}, this model is "
                         f"{want['preset']!r}; differing fields: " +
                         ", ".join(f"{k}={have.get(k)!r} (need {want.get(k)!r})" for k in diff))
    if fingerprint is not None and meta.get("vae_fingerprint") != fingerprint:
        raise ValueError(f"{root}: latent cache was built with other VAE weights (fingerprint "
                         f"{meta.get('vae_fingerprint')} != {fingerprint}); rebuild it")


def build_latent_cache(files, out_dir, config, vae_params, *, start_stride: int = 1, dtype: str = "float16",
                       batch_size: int = 8, progress: bool = True) -> "LatentCache":
    """Encode every clip start of every demo of ``files`` (folder, file or list) once; resumable."""
    if isinstance(files, (str, os.PathLike)):
        files = list_dataset_files(files)
    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype {dtype!r}: expected 'float16' or 'float32'")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    fp = vae_fingerprint(vae_params)
    meta = {"format": CACHE_FORMAT, "key": cache_key(config), "vae_fingerprint": fp, "start_stride": int(start_stride),
            "dtype": dtype, "files": {}}
    if (root / META).exists():
        old = json.loads((root / META).read_text())
        _check_meta(root, old, config, fp)
        if old.get("start_stride") != start_stride or old.get("dtype") != dtype:
            raise ValueError(f"{root}: existing cache has start_stride={old.get('start_stride')} dtype="
                             f"{old.get('dtype')}; asked for {start_stride}/{dtype}: use another folder")
        meta["files"] = old.get("files", {})
    spec = ClipSpec.from_config(config)
    enc = make_clip_encoder(config, vae_params, batch_size)
    hw = tuple(config.image_size)
    from tqdm import tqdm

    datasets = [f if isinstance(f, Dataset) else read_dataset(f) for f in files]
    total = sum(len(ds) for ds in datasets)
    bar = tqdm(total=total, desc="latent cache", unit="demo", disable=not progress, file=sys.stderr)
    for ds in datasets:
        stem = ds.path.stem
        (root / stem).mkdir(exist_ok=True)
        prev = meta["files"].get(stem)
        if prev is not None and prev.get("lengths") != ds.lengths.tolist():
            raise ValueError(f"{root}: cached {stem} has demo lengths {prev.get('lengths')}, {ds.path} has "
                             f"{ds.lengths.tolist()}: the dataset changed, rebuild the cache")
        for d in ds:
            pz, pt = root / stem / f"demo_{d.index}.z.npy", root / stem / f"demo_{d.index}.z_t32.npy"
            if pz.exists() and pt.exists():
                bar.update(1)
                continue
            starts = valid_starts(d.length, spec, start_stride=start_stride)
            idx = [clip_indices(d.length, int(s), spec) for s in starts]
            need = sorted({int(i) for _, _, fi, t in idx for i in list(fi) + [t]})
            pos = {t: j for j, t in enumerate(need)}
            imgs = resize_views(d.images(need), hw)  # [n_need, V, H, W, 3]
            frames = np.stack([imgs[[pos[int(i)] for i in fi]] for _, _, fi, _ in idx])
            t32 = np.stack([imgs[pos[t]] for _, _, _, t in idx])
            z, z32 = enc(frames, t32)
            _save_npy(pz, z.astype(dtype))
            _save_npy(pt, z32.astype(dtype))
            bar.update(1)
        meta["files"][stem] = {"path": str(ds.path), "lengths": ds.lengths.tolist(), "language": ds.language}
        _write_meta(root, meta)
    bar.close()
    for ds, f in zip(datasets, files):
        if not isinstance(f, Dataset):
            ds.close()
    return LatentCache(root, meta)


class LatentCache:
    """Read side of a latent cache (memory-mapped .npy per demo)."""

    def __init__(self, root: Path, meta: dict):
        self.root, self.meta = Path(root), meta
        self.start_stride = int(meta["start_stride"])
        self._mm: dict = {}

    def has(self, stem: str) -> bool:
        return stem in self.meta["files"]

    def lengths(self, stem: str) -> list[int]:
        if stem not in self.meta["files"]:
            raise ValueError(f"{self.root}: latent cache has no entry for {stem!r} (has "
                             f"{sorted(self.meta['files'])[:5]}...): build it for this dataset")
        return self.meta["files"][stem]["lengths"]

    def _arr(self, stem: str, demo: int, which: str):
        k = (stem, demo, which)
        if k not in self._mm:
            p = self.root / stem / f"demo_{demo}.{which}.npy"
            if not p.exists():
                raise ValueError(f"{p}: missing from the latent cache (interrupted build? run it again)")
            self._mm[k] = np.load(p, mmap_mode="r")
        return self._mm[k]

    def read(self, stem: str, demo: int, rows) -> tuple[np.ndarray, np.ndarray]:
        """rows: indices into the demo's starts (start = row * start_stride) -> float32 z, z_t32."""
        rows = np.asarray(rows, np.int64)
        return (np.asarray(self._arr(stem, demo, "z")[rows], np.float32),
                np.asarray(self._arr(stem, demo, "z_t32")[rows], np.float32))

    def nbytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.rglob("*.npy"))


def open_latent_cache(path, config, vae_params=None) -> LatentCache:
    """Open and validate (preset/geometry always; VAE weights when ``vae_params`` is given)."""
    root = Path(path)
    if not (root / META).exists():
        raise ValueError(f"{root}: no {META} (not a latent cache, or its build never finished a file)")
    meta = json.loads((root / META).read_text())
    _check_meta(root, meta, config, None if vae_params is None else vae_fingerprint(vae_params))
    return LatentCache(root, meta)


# ------------------------------------------------------------------------------------------------
# text contexts


def build_text_cache(files, out_path, encoder, *, batch_size: int = 16) -> Path:
    """Embed each distinct instruction of ``files`` once; forewam_jax.text's safetensors cache format."""
    from forewam_jax.text import save_context_cache

    if isinstance(files, (str, os.PathLike)):
        files = list_dataset_files(files)
    texts = []
    for f in files:
        ds = f if isinstance(f, Dataset) else read_dataset(f)
        texts.append(ds.language)
        if not isinstance(f, Dataset):
            ds.close()
    texts = list(dict.fromkeys(texts))
    ctx = encoder.encode(texts, batch_size)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    save_context_cache(out_path, texts, ctx, encoder.name)
    return out_path


def load_text_cache(path, config=None, texts: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """{instruction: float32 [L, text_dim]}; ValueError if the width differs from ``config`` or an
    instruction of ``texts`` is missing."""
    from forewam_jax.text import load_context_cache

    if not Path(path).exists():
        raise ValueError(f"{path}: no text-context cache (python -m forewam_jax.data text ...)")
    ctx, enc = load_context_cache(path)
    if config is not None:
        for t, c in ctx.items():
            if c.ndim != 2 or c.shape[1] != config.video.text_dim:
                raise ValueError(f"{path}: context of {t!r} has shape {c.shape} (encoder {enc}); preset "
                                 f"{config.name!r} needs [L, {config.video.text_dim}]")
    missing = [t for t in (texts or ()) if t not in ctx]
    if missing:
        raise ValueError(f"{path}: no context for instruction(s) {missing[:3]} (encoder {enc}); rebuild it")
    return ctx

"""Deterministic, shuffling, resumable, sharded training batches from demonstrations (no TensorFlow).

    loader = DemoLoader(config, "data/libero_object", batch_size=8, latent_cache="cache/latents",
                        text_cache="cache/text.safetensors", seed=0)
    batch = next(loader)      # {"z", "z_t32", "text_context", "proprio", "actions", "action_pad", "example_id"}
    state = loader.state(); ...; loader.restore(state)    # what forewam_jax.train.loop checkpoints

Examples: every (file, demo, start) of the latent cache's starts (clips.py: ``start_stride`` apart, ends
clamped). Batch k of process p: epoch e = k // steps_per_epoch, perm_e = numpy
``default_rng([seed, e]).permutation(num_examples)``; the epoch is cut into ``process_count`` disjoint
contiguous slices of ``num_examples // process_count`` (p takes slice p), and batch j of the epoch is
rows ``j*B .. (j+1)*B`` of that slice; the remainder (< process_count * B examples) is dropped that
epoch (it differs every epoch). So a batch is a pure function of (seed, k, p, count): ``restore`` only
sets k, and a resumed run sees the same batches as an uninterrupted one.

Contents (float32): z [B, 1+F, lh, lw, 16] and z_t32 [B, lh, lw, 16] from the cache (or encoded on the
fly from the images when ``vae_params`` is given instead of a cache); text_context [B, L, text_dim]
zero-padded to the longest instruction of the dataset (a fixed shape: one compilation); proprio [B, 8] at
t and actions [B, H, 7] (normalised with the dataset's norm_stats.json, mode "mean_std" by default); and
action_pad [B, H] (steps past the demo's end, whose action repeats the last one). ``la_code`` is not
made here (the training loop's teacher computes it from z[:, 0] and z_t32).

A background thread prepares up to ``prefetch`` batches ahead and, when ``sharding`` is given, places
them with ``jax.device_put`` (``jax.make_array_from_process_local_data`` when process_count > 1).
"""

from __future__ import annotations

import os
import queue
import sys
import threading
from pathlib import Path

import numpy as np

from forewam_jax.data.cache import LatentCache, load_text_cache, make_clip_encoder, open_latent_cache, resize_views
from forewam_jax.data.clips import ClipSpec, clip_indices, compute_stats, load_stats, normalize, valid_starts, STATS_FILE
from forewam_jax.data.hdf5 import Dataset, list_dataset_files, read_dataset
from forewam_jax.text import pad_contexts

__all__ = ["DemoLoader"]

_MODEL_KEYS = ("z", "z_t32", "text_context", "proprio", "actions", "action_pad")


class DemoLoader:
    def __init__(self, config, files, batch_size: int, *, latent_cache=None, vae_params=None, text_cache=None,
                 text_contexts: dict | None = None, stats="auto", norm_mode: str = "mean_std", seed: int = 0,
                 process_index: int = 0, process_count: int = 1, prefetch: int = 2, sharding=None,
                 start_stride: int | None = None):
        if not 0 <= process_index < process_count:
            raise ValueError(f"process_index {process_index} not in [0, process_count={process_count})")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.cfg, self.b, self.seed = config, int(batch_size), int(seed)
        self.pi, self.pc = int(process_index), int(process_count)
        self.prefetch, self.sharding, self.norm_mode = max(1, int(prefetch)), sharding, norm_mode
        self.spec = ClipSpec.from_config(config)
        root = files if isinstance(files, (str, os.PathLike)) else None
        paths = list_dataset_files(files) if root is not None else list(files)
        self.datasets = [p if isinstance(p, Dataset) else read_dataset(p) for p in paths]

        # latents
        self.cache: LatentCache | None = None
        self._encode = None
        if latent_cache is not None:
            self.cache = latent_cache if isinstance(latent_cache, LatentCache) else open_latent_cache(
                latent_cache, config, vae_params)
            stride = self.cache.start_stride
            if start_stride is not None and start_stride != stride:
                raise ValueError(f"start_stride={start_stride} but the latent cache has {stride}")
            for ds in self.datasets:
                if self.cache.lengths(ds.path.stem) != ds.lengths.tolist():
                    raise ValueError(f"{ds.path}: demo lengths differ from the latent cache's entry "
                                     f"{ds.path.stem!r}: rebuild the cache")
        elif vae_params is not None:
            self._encode = make_clip_encoder(config, vae_params, batch_size=self.b)
            stride = 1 if start_stride is None else int(start_stride)
        else:
            raise ValueError("DemoLoader needs latent_cache=DIR (cache.build_latent_cache) or vae_params= "
                             "(encode on the fly)")
        self.start_stride = stride

        # text contexts: one fixed-shape [L_max, d] row per dataset
        langs = [ds.language for ds in self.datasets]
        if text_contexts is None:
            if text_cache is not None:
                text_contexts = load_text_cache(text_cache, config, langs)
            else:
                from forewam_jax.text import TextEncoder

                print("[forewam.data] no text_cache: instructions embedded with the labelled fallback encoder "
                      "(random, NOT umT5)", file=sys.stderr)
                u = list(dict.fromkeys(langs))
                text_contexts = dict(zip(u, TextEncoder.fallback(config.video.text_dim).encode(u)))
        self._ctx = pad_contexts([text_contexts[t] for t in langs], config.video.text_len)

        # normalisation
        if stats == "auto":
            if root is not None and Path(root).is_dir() and (Path(root) / STATS_FILE).exists():
                stats = load_stats(root)
            else:
                stats = compute_stats(self.datasets)
        elif isinstance(stats, (str, os.PathLike)):
            stats = load_stats(stats)
        self.stats = stats or None

        # low-dim arrays in memory; the example table
        self._acts, self._prop, table = [], [], []
        for fi, ds in enumerate(self.datasets):
            a_f, p_f = [], []
            for di, d in enumerate(ds):
                a, p = d.actions().astype(np.float32), d.proprio()
                if self.stats is not None and norm_mode != "none":
                    a = normalize(a, self.stats, "actions", norm_mode)
                    p = normalize(p, self.stats, "proprio", norm_mode)
                a_f.append(a)
                p_f.append(p)
                n = len(valid_starts(d.length, self.spec, start_stride=stride))
                table.append(np.stack([np.full(n, fi), np.full(n, di), np.arange(n)], 1))
            self._acts.append(a_f)
            self._prop.append(p_f)
        self.table = np.concatenate(table).astype(np.int64)
        self.num_examples = len(self.table)
        self.per_process = self.num_examples // self.pc
        self.steps_per_epoch = self.per_process // self.b
        if self.steps_per_epoch < 1:
            raise ValueError(f"{self.num_examples} examples are fewer than process_count * batch_size = "
                             f"{self.pc} * {self.b}")
        self.index = 0
        self._perm_cache: tuple[int, np.ndarray] | None = None
        self._thread = self._queue = self._stop = None

    # ---- position -----------------------------------------------------------------------------
    def state(self) -> dict:
        e, j = divmod(self.index, self.steps_per_epoch)
        return {"index": self.index, "seed": self.seed, "epoch": e, "step_in_epoch": j,
                "process_index": self.pi, "process_count": self.pc, "batch_size": self.b,
                "num_examples": self.num_examples}

    def restore(self, state: dict) -> None:
        for k, mine in (("seed", self.seed), ("batch_size", self.b), ("num_examples", self.num_examples),
                        ("process_count", self.pc)):
            if k in state and int(state[k]) != mine:
                raise ValueError(f"data state has {k}={state[k]}, this loader has {mine}")
        self._stop_thread()
        self.index = int(state["index"])

    # ---- batches ------------------------------------------------------------------------------
    def permutation(self, epoch: int) -> np.ndarray:
        if self._perm_cache is None or self._perm_cache[0] != epoch:
            self._perm_cache = (epoch, np.random.default_rng([self.seed, epoch]).permutation(self.num_examples))
        return self._perm_cache[1]

    def example_ids(self, k: int) -> np.ndarray:
        """Example ids (rows of ``self.table``) of this process's batch k."""
        e, j = divmod(int(k), self.steps_per_epoch)
        shard = self.permutation(e)[self.pi * self.per_process:(self.pi + 1) * self.per_process]
        return shard[j * self.b:(j + 1) * self.b]

    def batch(self, k: int) -> dict:
        """Batch k as numpy arrays (pure function of k)."""
        ids = self.example_ids(k)
        rows = self.table[ids]
        s = self.spec
        b, h = len(ids), s.horizon
        acts = np.zeros((b, h, self.cfg.action_dim), np.float32)
        pad = np.zeros((b, h), bool)
        prop = np.zeros((b, self.cfg.proprio_dim), np.float32)
        ctx = self._ctx[rows[:, 0]]
        clip_frames = []
        for i, (fi, di, r) in enumerate(rows):
            d = self.datasets[fi][di]
            start = int(r) * self.start_stride
            ai, pd, fidx, t32 = clip_indices(d.length, start, s)
            acts[i], pad[i], prop[i] = self._acts[fi][di][ai], pd, self._prop[fi][di][start]
            clip_frames.append((d, fidx, t32))
        if self.cache is not None:
            zs = [self.cache.read(self.datasets[fi].path.stem, self.datasets[fi][di].index, [r]) for fi, di, r in rows]
            z = np.concatenate([a for a, _ in zs])
            z32 = np.concatenate([c for _, c in zs])
        else:
            hw = tuple(self.cfg.image_size)
            frames = np.stack([resize_views(d.images(fidx), hw) for d, fidx, _ in clip_frames])
            t32 = np.stack([resize_views(d.images([t]), hw)[0] for d, _, t in clip_frames])
            z, z32 = self._encode(frames, t32)
        return {"z": z, "z_t32": z32, "text_context": ctx, "proprio": prop, "actions": acts, "action_pad": pad,
                "example_id": ids.copy()}

    def _place(self, batch: dict) -> dict:
        if self.sharding is None:
            return batch
        import jax

        out = dict(batch)
        for k in _MODEL_KEYS:
            if self.pc > 1:
                out[k] = jax.make_array_from_process_local_data(self.sharding, batch[k])
            else:
                out[k] = jax.device_put(batch[k], self.sharding)
        return out

    def _worker(self, k: int, q: queue.Queue, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                item = (k, self._place(self.batch(k)))
            except BaseException as e:  # handed to the consumer
                item = (k, e)
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if isinstance(item[1], BaseException):
                return
            k += 1

    def _stop_thread(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
        self._thread = self._queue = self._stop = None

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        if self._thread is None:
            self._queue, self._stop = queue.Queue(self.prefetch), threading.Event()
            self._thread = threading.Thread(target=self._worker, args=(self.index, self._queue, self._stop),
                                            daemon=True, name="forewam-data-prefetch")
            self._thread.start()
        k, b = self._queue.get()
        if isinstance(b, BaseException):
            self._stop_thread()
            raise b
        assert k == self.index, (k, self.index)
        self.index += 1
        return b

    def close(self) -> None:
        self._stop_thread()
        for ds in self.datasets:
            ds.close()

    def __del__(self):
        try:
            self._stop_thread()
        except Exception:
            pass

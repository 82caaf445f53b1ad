"""Demonstration data: LIBERO-layout HDF5 files, scripted-expert generation, training clips,
normalisation statistics, latent/text caches and a resumable sharded batch loader.

    from forewam_jax.data import read_dataset, write_demos, DemoLoader, build_latent_cache
    python -m forewam_jax.data generate --suite libero_object --episodes-per-task 50 --num-worlds 50 --out data/
    python -m forewam_jax.data stats data/libero_object
    python -m forewam_jax.data cache --data data/libero_object --preset small --out cache/ [--vae-params F]
    python -m forewam_jax.data convert-lerobot LEROBOT_DIR --out data/libero_lerobot    # v2.x or v3.0 folders

Modules: ``hdf5`` (file format), ``record`` (generation), ``clips`` (clip sampling, statistics),
``cache`` (latent and text caches), ``loader`` (DemoLoader), ``lerobot`` (LeRobot-format folders).
"""

from forewam_jax.data.cache import (LatentCache, build_latent_cache, build_text_cache, load_text_cache,
                                    open_latent_cache)
from forewam_jax.data.clips import (ClipSpec, clip_indices, compute_stats, extract_clip, load_stats, normalize,
                                    save_stats, stats_for_checkpoint, unnormalize, valid_starts)
from forewam_jax.data.hdf5 import Dataset, Demo, DemoWriter, list_dataset_files, read_dataset, write_demos
from forewam_jax.data.loader import DemoLoader

__all__ = [
    "Dataset", "Demo", "read_dataset", "write_demos", "DemoWriter", "list_dataset_files",
    "ClipSpec", "clip_indices", "valid_starts", "extract_clip", "compute_stats", "save_stats", "load_stats",
    "normalize", "unnormalize", "stats_for_checkpoint",
    "LatentCache", "build_latent_cache", "open_latent_cache", "build_text_cache", "load_text_cache",
    "DemoLoader",
]

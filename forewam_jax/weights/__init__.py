"""Real-weights path: torch-free checkpoint readers and converters to our JAX trees.

    from forewam_jax.weights import open_checkpoint, convert_dit, interpolate_action_dit
    params, info = convert_dit("Wan2.1-T2V-1.3B/diffusion_pytorch_model.safetensors")

CLI: `python -m forewam_jax.convert --dit PATH --out DIR` (one orbax checkpoint + manifest.json).
"""

from forewam_jax.weights.dit import (convert_dit, detect_layout, diffusers_to_wan, infer_video_config,
                                     interpolate_action_dit, resize_linear)
from forewam_jax.weights.t5 import convert_t5
from forewam_jax.weights.vae import convert_vae
from forewam_jax.weights.io import Checkpoint, CheckpointError, LazyTensor, open_checkpoint, sha256_file

__all__ = ["convert_t5", "convert_vae", "Checkpoint", "CheckpointError", "LazyTensor", "open_checkpoint", "sha256_file", "convert_dit",
           "detect_layout", "diffusers_to_wan", "infer_video_config", "interpolate_action_dit",
           "resize_linear"]

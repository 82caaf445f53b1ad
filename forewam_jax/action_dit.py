"""Action DiT (DESIGN.md §2, §4): a Wan-style block stack of its own width whose attention geometry
equals the video DiT's, so that at every layer the action queries can read that layer's video K/V.

Width d_a (1024 in the paper's preset); q/k/v map d_a -> H*Dh (= 1536), the output H*Dh -> d_a;
FFN d_a -> ffn -> d_a. Own time embedding, modulation, text MLP and head. The block computation
re-uses the video DiT's block pieces (`self_qkv`, `block_post`), parameterised by width.
"""

from __future__ import annotations

import numpy as np

from forewam_jax.config import ForeWAMConfig
from forewam_jax.layers import dense_spec, materialize
from forewam_jax.video_dit import block_spec


def action_dit_spec(cfg: ForeWAMConfig) -> dict:
    da, inner = cfg.action.dim, cfg.video.dim
    return {
        "action_in": dense_spec(cfg.action_dim, da),
        "text_embedding": {"0": dense_spec(cfg.video.text_dim, da), "2": dense_spec(da, da)},
        "time_embedding": {"0": dense_spec(cfg.action.freq_dim, da), "2": dense_spec(da, da)},
        "time_projection": {"1": dense_spec(da, 6 * da)},
        # Cross-attention keys come from the action branch's own embedded context (width d_a).
        "blocks": block_spec(da, inner, cfg.action.ffn_dim, cfg.action.num_layers),
        "head": {"modulation": ("normal", (2, da), 1.0 / np.sqrt(da)), "head": dense_spec(da, cfg.action_dim)},
    }


def init_action_dit(cfg: ForeWAMConfig, rng) -> dict:
    return materialize(action_dit_spec(cfg), rng)

"""forewam-jax: the ForeWAM world action model in JAX.

    from forewam_jax import ForeWAMConfig, get_config, init_params, make_policy_fn
"""

from forewam_jax.config import (PRESETS, ROUTINGS, ActionDiTConfig, ForeWAMConfig, VAEConfig,
                                VideoDiTConfig, get_config)
from forewam_jax.model import (KVCache, build_context, cast_params, context_bias, count_params, denoise_actions,
                               denoise_step, init_params, joint_forward, la_prediction, prefill,
                               token_layout, video_forward)
from forewam_jax.policy import make_policy_fn, validate_obs

__all__ = [
    "PRESETS", "ROUTINGS", "ActionDiTConfig", "ForeWAMConfig", "VAEConfig", "VideoDiTConfig", "get_config",
    "KVCache", "build_context", "cast_params", "context_bias", "count_params", "denoise_actions", "denoise_step",
    "init_params", "joint_forward", "la_prediction", "prefill", "token_layout", "video_forward",
    "make_policy_fn", "validate_obs",
]

"""Configurations: frozen dataclasses with named presets.

`get_config("wan2.1-1.3b")` is the paper's model (video DiT = Wan2.1-T2V-1.3B, action DiT 30 x 1024);
`tiny` runs on a CPU in seconds; `small` is for single-GPU experiments.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

# Attention routing presets (DESIGN.md §3): for each query group the key groups it may read.
# C = current-frame latents, D = dynamics registers, F = future slots, A = action tokens.
ROUTINGS: dict[str, dict[str, tuple[str, ...]]] = {
    # Default: the current frame stays clean, registers predict from the present alone.
    "seed": {"C": ("C",), "D": ("C", "D"), "F": ("C", "D", "F"), "A": ("C", "D", "F", "A")},
    # The authors' project-page variant: registers read the future slots, never feed visual tokens.
    "page": {"C": ("C",), "D": ("C", "D", "F"), "F": ("C", "F"), "A": ("C", "D", "F", "A")},
    # Ablation `base` (paper Table 4): no Future-KV, actions read only the current frame.
    "base": {"C": ("C",), "D": ("C", "D"), "F": ("C", "D", "F"), "A": ("C", "A")},
}


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Wan2.1 VAE (WAN_SPEC.md §3). Defaults are the released Wan2.1_VAE."""

    dim: int = 96
    z_dim: int = 16
    dim_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    temporal_downsample: tuple[bool, ...] = (False, True, True)
    # Apply Wan's 16-channel latent mean/std normalisation (only meaningful for z_dim == 16).
    normalize_latents: bool = True

    @property
    def spatial_ratio(self) -> int:
        return 2 ** (len(self.dim_mult) - 1)

    @property
    def temporal_ratio(self) -> int:
        return 2 ** sum(self.temporal_downsample)


@dataclasses.dataclass(frozen=True)
class VideoDiTConfig:
    """Wan2.1 video DiT (WAN_SPEC.md §1). Defaults are Wan2.1-T2V-1.3B."""

    dim: int = 1536
    ffn_dim: int = 8960
    num_heads: int = 12
    num_layers: int = 30
    in_dim: int = 16
    out_dim: int = 16
    patch_size: tuple[int, int, int] = (1, 2, 2)
    text_dim: int = 4096
    text_len: int = 512
    freq_dim: int = 256
    eps: float = 1e-6
    rope_theta: float = 10000.0

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads


@dataclasses.dataclass(frozen=True)
class ActionDiTConfig:
    """Action DiT (DESIGN.md §2): own width, attention geometry identical to the video DiT."""

    dim: int = 1024
    ffn_dim: int = 6144
    num_layers: int = 30
    freq_dim: int = 256
    eps: float = 1e-6


# Attention kernels (layers.attention) and the ForeWAMConfig fields that only choose how the model is
# executed, not what it computes (a checkpoint may be run or resumed with other values).
ATTENTION_IMPLS = ("auto", "xla", "cudnn")
ACTION_KV_LAYOUTS = ("concat", "slots")
EXECUTION_FIELDS = ("attention", "layer_unroll", "action_kv_layout")


@dataclasses.dataclass(frozen=True)
class ForeWAMConfig:
    name: str = "wan2.1-1.3b"
    video: VideoDiTConfig = VideoDiTConfig()
    action: ActionDiTConfig = ActionDiTConfig()
    vae: VAEConfig = VAEConfig()
    num_registers: int = 16
    horizon: int = 32  # actions per chunk
    action_dim: int = 7
    proprio_dim: int = 8
    la_dim: int = 32  # latent-action teacher code size
    image_size: tuple[int, int] = (224, 224)  # per view (H, W); two views side by side
    num_views: int = 2
    num_video_frames: int = 9  # observation clip for the video stream (33 frames, every 4th)
    routing: Literal["seed", "page", "base"] = "seed"
    # Flow matching (WAN_SPEC.md §5).
    num_train_timesteps: int = 1000
    shift: float = 5.0
    num_denoise_steps: int = 10
    # Compute dtype of matmuls and attention; norms, modulation and softmax statistics stay fp32.
    dtype: str = "float32"
    param_dtype: str = "float32"
    # Execution only (results equal up to rounding; a checkpoint may be run with other values):
    # attention kernel ("auto": cuDNN fused attention on a GPU in bf16, else the XLA einsum form) and
    # DiT layers per `lax.scan` iteration (unrolling removes loop overhead at batch 1, compiles longer).
    attention: str = "auto"
    layer_unroll: int = 1
    # How a denoising step joins its action keys/values to the cache's video ones: "concat" copies the
    # video part each layer and step; "slots" keeps per-layer buffers with room for the action rows,
    # carried through the step loop and written in place (`model.denoise_step_slots`; layers unrolled).
    action_kv_layout: str = "concat"

    def __post_init__(self):
        if self.attention not in ATTENTION_IMPLS:
            raise ValueError(f"attention={self.attention!r}: expected one of {', '.join(ATTENTION_IMPLS)}")
        if self.action_kv_layout not in ACTION_KV_LAYOUTS:
            raise ValueError(f"action_kv_layout={self.action_kv_layout!r}: expected one of {', '.join(ACTION_KV_LAYOUTS)}")
        if self.layer_unroll < 1:
            raise ValueError(f"layer_unroll must be >= 1, got {self.layer_unroll}")
        if self.routing not in ROUTINGS:
            raise ValueError(f"routing={self.routing!r}: expected one of {sorted(ROUTINGS)}")
        if self.video.dim % self.video.num_heads:
            raise ValueError("video.dim must be divisible by video.num_heads")
        if self.action.num_layers != self.video.num_layers:
            raise ValueError(f"action.num_layers={self.action.num_layers} must equal video.num_layers="
                             f"{self.video.num_layers}: action queries read the video K/V layer by layer")
        r = self.vae.spatial_ratio * self.video.patch_size[1]
        h, w = self.image_size
        if h % r or (w * self.num_views) % r:
            raise ValueError(f"image_size {self.image_size} must be a multiple of {r} (VAE x patch)")
        if (self.num_video_frames - 1) % self.vae.temporal_ratio:
            raise ValueError(
                f"num_video_frames={self.num_video_frames} must be 1 + k*{self.vae.temporal_ratio}")

    # ---- derived shapes -------------------------------------------------------------------------
    @property
    def latent_hw(self) -> tuple[int, int]:
        """Latent grid of the side-by-side frame, e.g. (28, 56)."""
        r = self.vae.spatial_ratio
        return self.image_size[0] // r, self.image_size[1] * self.num_views // r

    @property
    def patch_grid(self) -> tuple[int, int]:
        """Token grid per latent frame, e.g. (14, 28)."""
        lh, lw = self.latent_hw
        return lh // self.video.patch_size[1], lw // self.video.patch_size[2]

    @property
    def num_latent_frames(self) -> int:
        return 1 + (self.num_video_frames - 1) // self.vae.temporal_ratio

    @property
    def num_future_frames(self) -> int:
        return self.num_latent_frames - 1

    @property
    def tokens_per_frame(self) -> int:
        hp, wp = self.patch_grid
        return hp * wp

    @property
    def group_sizes(self) -> dict[str, int]:
        """Token counts of the video groups C, D, F and the action group A."""
        return {
            "C": self.tokens_per_frame,
            "D": self.num_registers,
            "F": self.tokens_per_frame * self.num_future_frames,
            "A": self.horizon,
        }

    @property
    def num_video_tokens(self) -> int:
        g = self.group_sizes
        return g["C"] + g["D"] + g["F"]

    @property
    def context_len(self) -> int:
        """Rows of the reference context: text zero-padded to text_len, then one proprio row
        (`model.build_context` keeps one padding row, and `model.context_bias` stands in for the rest)."""
        return self.video.text_len + 1

    def replace(self, **kw) -> "ForeWAMConfig":
        return dataclasses.replace(self, **kw)

    def for_training(self) -> "ForeWAMConfig":
        """The config a gradient step runs with: "auto" attention becomes the XLA form, because
        cuDNN's fused backward refuses our shapes (measured on an H100: with a mask it needs even
        lengths, and the context has 513 rows); an explicit "cudnn" is kept."""
        return self.replace(attention="xla") if self.attention == "auto" else self


def _tiny() -> ForeWAMConfig:
    return ForeWAMConfig(
        name="tiny",
        video=VideoDiTConfig(dim=64, ffn_dim=128, num_heads=2, num_layers=2, text_dim=32, text_len=8,
                             freq_dim=32),
        action=ActionDiTConfig(dim=48, ffn_dim=96, num_layers=2, freq_dim=32),
        vae=VAEConfig(dim=8, dim_mult=(1, 2, 2, 2), num_res_blocks=1),
        num_registers=4,
        horizon=8,
        image_size=(32, 32),
    )


def _small() -> ForeWAMConfig:
    # Same token geometry as the paper at 128x128 views; ~0.2B parameters for quick GPU runs.
    return ForeWAMConfig(
        name="small",
        video=VideoDiTConfig(dim=512, ffn_dim=2048, num_heads=4, num_layers=8),
        action=ActionDiTConfig(dim=384, ffn_dim=1536, num_layers=8),
        image_size=(128, 128),
    )


PRESETS = {
    "wan2.1-1.3b": lambda: ForeWAMConfig(),
    "small": _small,
    "tiny": _tiny,
}


def get_config(name: str, **overrides) -> ForeWAMConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: expected one of {sorted(PRESETS)}")
    cfg = PRESETS[name]()
    return cfg.replace(**overrides) if overrides else cfg

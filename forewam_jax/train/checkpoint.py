"""Orbax checkpoints of a training run.

Layout: `ckpt_dir/<step>/state` (TrainState: params, optimizer state, step, RNG key data, via
StandardSave) and `ckpt_dir/<step>/meta` (JSON: step, data-iterator position, model config, train
config, total steps). Orbax writes each step into a temporary directory and renames it when complete,
so a killed save never leaves a readable half checkpoint (`latest_step` only sees finished ones).
Saves are synchronous (the loop returns only after the bytes are on disk).
"""

from __future__ import annotations

import dataclasses
import os
import typing

import jax
import numpy as np
import orbax.checkpoint as ocp

from forewam_jax.config import EXECUTION_FIELDS, ActionDiTConfig, ForeWAMConfig, VAEConfig, VideoDiTConfig
from forewam_jax.train.losses import TrainConfig


# ---------------------------------------------------------------------------------------------
# Config <-> JSON


def config_to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _from_dict(cls, d: dict):
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v, t = d[f.name], hints.get(f.name)
        if dataclasses.is_dataclass(t):
            v = _from_dict(t, v)
        elif isinstance(v, list):
            v = tuple(v)
        kw[f.name] = v
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)} in checkpoint config")
    return cls(**kw)


def model_config_from_dict(d: dict) -> ForeWAMConfig:
    return _from_dict(ForeWAMConfig, d)


def train_config_from_dict(d: dict) -> TrainConfig:
    return _from_dict(TrainConfig, d)


# Keep these importable so the type hints resolve.
_ = (ActionDiTConfig, VAEConfig, VideoDiTConfig)


# ---------------------------------------------------------------------------------------------


def _manager(ckpt_dir: str, max_to_keep: int | None = None, read_only: bool = False) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=not read_only,
                                        enable_async_checkpointing=False, read_only=read_only)
    return ocp.CheckpointManager(os.path.abspath(ckpt_dir), options=opts)


class Checkpointer:
    """Save/restore TrainStates in one directory (one manager, reused across saves)."""

    def __init__(self, ckpt_dir: str, max_to_keep: int | None = 3):
        self.dir = os.path.abspath(ckpt_dir)
        self.mngr = _manager(self.dir, max_to_keep)

    def save(self, state, *, data_state: dict, config: ForeWAMConfig, train: TrainConfig, total_steps: int,
             extra_meta: dict | None = None) -> int:
        step = int(jax.device_get(state.step))
        if step in self.mngr.all_steps():
            return step
        meta = {"step": step, "data": data_state, "model_config": config_to_dict(config),
                "train_config": config_to_dict(train), "total_steps": int(total_steps), **(extra_meta or {})}
        self.mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                     meta=ocp.args.JsonSave(meta)))
        self.mngr.wait_until_finished()
        return step

    def latest_step(self) -> int | None:
        return self.mngr.latest_step()

    def close(self):
        self.mngr.close()


def read_meta(ckpt_dir: str, step: int | None = None) -> dict | None:
    mngr = _manager(ckpt_dir, read_only=True)
    step = mngr.latest_step() if step is None else step
    if step is None:
        return None
    meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    mngr.close()
    return meta


def restore(ckpt_dir: str, step: int, target, shardings=None) -> tuple:
    """Restore step `step` into the structure of `target` (a TrainState of arrays or ShapeDtypeStructs).
    shardings: optional matching pytree of shardings (sharding.state_shardings): each array is read
    directly into that layout (no single-device copy first). Returns (state, meta)."""
    if shardings is None:
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), target)
    else:
        abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=s), target, shardings)
    mngr = _manager(ckpt_dir, read_only=True)
    out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                     meta=ocp.args.JsonRestore()))
    mngr.close()
    return out["state"], out["meta"]


def restore_latest(ckpt_dir: str, target=None):
    """Latest finished checkpoint of `ckpt_dir` -> (TrainState, meta), or None if there is none.

    Without `target` the structure is rebuilt from the stored configs (model init and optimizer init
    traced abstractly, nothing materialised)."""
    if not os.path.isdir(ckpt_dir):
        return None
    meta = read_meta(ckpt_dir)
    if meta is None:
        return None
    if target is None:
        target = abstract_state(model_config_from_dict(meta["model_config"]),
                                train_config_from_dict(meta["train_config"]), meta["total_steps"])
    return restore(ckpt_dir, meta["step"], target)


def abstract_state(config: ForeWAMConfig, train: TrainConfig, total_steps: int):
    from forewam_jax.model import init_params
    from forewam_jax.train.optim import init_state, make_optimizer

    opt = make_optimizer(train, total_steps)
    return jax.eval_shape(lambda: init_state(init_params(config, jax.random.key(0)), opt, train.seed))


def check_compatible(meta: dict, config: ForeWAMConfig, train: TrainConfig, total_steps: int) -> None:
    """Clear errors for resuming a run with another model config / objective."""
    # Execution-only fields (config.EXECUTION_FIELDS) may differ between runs of one checkpoint.
    stored = model_config_from_dict(meta["model_config"]).replace(
        **{f: getattr(config, f) for f in EXECUTION_FIELDS})
    if stored != config:
        diff = {k: (v, getattr(config, k)) for k, v in dataclasses.asdict(stored).items()
                if dataclasses.asdict(config)[k] != v}
        raise ValueError(f"checkpoint was written with another model config (stored vs requested: {diff}); "
                         "use a fresh --ckpt-dir or the same preset")
    stored_t = train_config_from_dict(meta["train_config"])
    fields = ("routing", "action_kv", "action_kv_grad", "lambda_la", "time_dist", "grad_accum", "compute_dtype")
    diff = {k: (getattr(stored_t, k), getattr(train, k)) for k in fields if getattr(stored_t, k) != getattr(train, k)}
    if diff:
        raise ValueError(f"checkpoint was written with another training objective (stored vs requested: {diff})")
    if meta["total_steps"] != total_steps:
        raise ValueError(f"checkpoint's schedule has total_steps={meta['total_steps']}, requested {total_steps}: "
                         "resume with the same number of steps (the cosine schedule depends on it)")

"""ForeWAM-Flash: OneDP distillation of the action denoiser (DESIGN.md §7, docs/ONEDP.md, issue 8).

    python train.py --stage flash --teacher runs/small --ckpt-dir runs/small_flash [--data DIR]

    from forewam_jax.train.flash_stage import FlashConfig, distill
    state, history = distill("runs/small", data_iter, "runs/small_flash", flash_config=FlashConfig())

The three velocity fields, all the action DiT of one trained ForeWAM checkpoint (the *teacher*):

* real  ``v_real``: the teacher's ``params["action_dit"]``, frozen, run with ``model.denoise_step``.
* G     the generator: a copy of the teacher's action DiT run as
        ``denoise_actions(..., num_steps=2)`` on the policy's shifted 2-step grid
        ``flow.inference_sigmas(2, config.shift)``; trained with ``flash.dmd_generator_loss``.
* fake  ``v_fake``: another copy, trained with ``flash.fake_velocity_loss`` (flow matching) on
        stop-gradient samples of G, so that it tracks G's noised distribution.

All three read the same Future-KV: per batch, ``model.prefill`` of the teacher's (frozen) video DiT on
the batch's current latent with pure-noise future slots at sigma=1, exactly as ``policy.policy_apply``
does; its K/V get a stop-gradient. The cross-attention K/V of the text + proprio context belong to the
action DiT (``model.action_context_kv``), so each of the three computes its own from its own params:
G's text embedding and cross-attention are trained like the rest of its action DiT, and the distilled
params drop straight into ``make_policy_fn(config, num_steps=2)``.

Time convention: ``denoise_step(params, kv, a_t, sigma)`` takes sigma = the flow time t of flash.py
(x_t = (1 - t) x0 + t eps, v = eps - x0) and feeds the DiT 1000 * sigma (flow.dit_timestep); no
conversion is needed between flash.py's t and the model's sigma.

One step (`make_flash_step`): ``fake_updates`` flow-matching updates of the fake network on
sg(G(noise)) (fresh noise each), then one generator update with the KL gradient computed against the
updated fake network (TTUR-style alternation inside one jitted step, the prefill shared by both).

Checkpoints (one orbax step = one atomic directory, `FlashCheckpointer`):
  CKPT_DIR/<step>/state  an ordinary ForeWAM TrainState: params = the teacher's with ``action_dit``
                         replaced by G, opt_state = a fresh (zero) state of the teacher's ForeWAM
                         optimizer, so that `restore_latest`, `load_checkpoint_policy` and
                         ``evaluate.py --policy forewam:CKPT_DIR`` read it like any ForeWAM checkpoint;
  CKPT_DIR/<step>/flash  the rest of the distillation state: fake params, both optimizer states, rng;
  CKPT_DIR/<step>/meta   the teacher's meta (model_config, train_config, total_steps, norm_stats,
                         dataset) with step/data of this run and ``"flash": {"teacher", "teacher_step",
                         "num_steps": 2, "stochastic", "variant", "config", "total_steps"}``.
G is stored once (inside ``state``); the frozen teacher (video DiT, VAE, real action DiT) is re-read
from the teacher folder named in the meta on resume. One directory per step keeps the policy and the
distillation state consistent (a kill leaves either both or neither).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
from pathlib import Path
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from forewam_jax import flash
from forewam_jax.config import ForeWAMConfig
from forewam_jax.model import KVCache, action_context_kv, denoise_actions, denoise_step
from forewam_jax.policy import prefill_current
from forewam_jax.train.checkpoint import (_manager, abstract_state, model_config_from_dict, read_meta, restore_latest,
                                          train_config_from_dict)
from forewam_jax.train.losses import compute_params
from forewam_jax.train.metrics import RunLog

# Fields of FlashConfig that do not change the distillation (may differ between a run and its resume).
_RUN_ONLY = ("steps", "steps_fraction", "ckpt_every", "log_every", "max_to_keep")


@dataclasses.dataclass(frozen=True)
class FlashConfig:
    """Everything about the distillation. ``None`` entries are resolved from the teacher's checkpoint
    (`resolve`); the resolved config is what a run uses and stores in its meta.

    Defaults (docs/ONEDP.md, "Wiring into ForeWAM"):
      steps        None -> ``steps_fraction`` (25%) of the teacher's ForeWAM total_steps. A Flash step
                   runs one forward video pass (no backward) and a few action-DiT passes, about 1/6 of
                   the compute of a ForeWAM step (two video forward+backward passes), so 25% of the
                   steps is about 4% of the teacher's training compute: inside OneDP's 2-10%.
      gen_lr       None -> teacher lr * 0.01  (1e-6 for the default teacher lr 1e-4),
      fake_lr      None -> teacher lr * 0.2   (2e-5): OneDP's generator / generator-score-network
                   learning rates for a diffusion policy trained at 1e-4, as ratios to the teacher's.
      fake_updates 4 fake updates per generator update (two-timescale, as DMD2's 5; with 1 the CPU toy
                   of tests/test_flash_stage.py oscillated). They reuse the step's prefill: each costs
                   ~5 action-DiT passes over H tokens, small next to the video prefill.
      weight       "dmd" (flash.WEIGHTS), t ~ U[t_min, t_max] = U[0.02, 0.98] for both losses.
      stochastic   True: OneDP-S (G's input is N(0, I), like the policy's action noise); False: OneDP-D
                   (zero input noise; the checkpoint policy then feeds zeros, meta flash.stochastic).
    """

    steps: int | None = None  # total generator updates (a resumed run continues to it)
    steps_fraction: float = 0.25  # default steps = fraction of the teacher's total_steps
    num_steps: int = 2  # Euler steps of G (the Flash policy's num_steps)
    gen_lr: float | None = None
    fake_lr: float | None = None
    gen_lr_ratio: float = 0.01  # gen_lr = ratio * teacher lr when gen_lr is None
    fake_lr_ratio: float = 0.2
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 0.0  # AdamW; decaying toward 0 (not toward the teacher) is no distillation prior
    clip_norm: float = 1.0  # global-norm clipping of each network's gradient
    weight: str = "dmd"  # flash.WEIGHTS
    stochastic: bool = True  # OneDP-S (True) or OneDP-D (False)
    t_min: float = 0.02
    t_max: float = 0.98
    fake_updates: int = 4  # fake-network updates per generator update
    compute_dtype: str | None = None  # "bfloat16": bf16 matmuls (fp32 master weights), as TrainConfig
    seed: int = 0
    ckpt_every: int = 1000
    log_every: int = 10
    max_to_keep: int = 3

    def __post_init__(self):
        if self.weight not in flash.WEIGHTS:
            raise ValueError(f"weight={self.weight!r}: expected one of {flash.WEIGHTS}")
        if not 0.0 < self.t_min < self.t_max < 1.0:
            raise ValueError(f"need 0 < t_min < t_max < 1, got t_min={self.t_min}, t_max={self.t_max}")
        if self.num_steps < 1 or self.fake_updates < 1:
            raise ValueError(f"num_steps ({self.num_steps}) and fake_updates ({self.fake_updates}) must be >= 1")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not 0.0 < self.steps_fraction:
            raise ValueError(f"steps_fraction must be > 0, got {self.steps_fraction}")
        for k in ("gen_lr", "fake_lr"):
            v = getattr(self, k)
            if v is not None and not v > 0:
                raise ValueError(f"{k} must be > 0, got {v}")
        if self.compute_dtype not in (None, "float32", "bfloat16"):
            raise ValueError(f"compute_dtype={self.compute_dtype!r}: expected None, 'float32' or 'bfloat16'")

    def replace(self, **kw) -> "FlashConfig":
        return dataclasses.replace(self, **kw)

    def resolve(self, teacher_meta: dict) -> "FlashConfig":
        """Steps and learning rates from the teacher's meta where not given."""
        t_lr = float(teacher_meta.get("train_config", {}).get("lr", 1e-4))
        steps = self.steps
        if steps is None:
            steps = max(1, int(round(self.steps_fraction * int(teacher_meta["total_steps"]))))
        return self.replace(steps=int(steps),
                            gen_lr=self.gen_lr if self.gen_lr is not None else t_lr * self.gen_lr_ratio,
                            fake_lr=self.fake_lr if self.fake_lr is not None else t_lr * self.fake_lr_ratio)

    @property
    def variant(self) -> str:
        return "OneDP-S" if self.stochastic else "OneDP-D"


@flax.struct.dataclass
class FlashState:
    step: jax.Array  # int32: generator updates done
    gen: dict  # G: action-DiT params (becomes params["action_dit"] of the exported checkpoint)
    fake: dict  # the fake velocity network (action-DiT params)
    opt_gen: optax.OptState
    opt_fake: optax.OptState
    rng: jax.Array  # raw uint32 key data; the step's key is fold_in(rng, step)


class Teacher(NamedTuple):
    """A trained ForeWAM checkpoint, frozen."""

    path: str  # absolute folder
    params: dict  # full ForeWAM params (video DiT, VAE, registers, proprio_proj, action DiT, ...)
    config: ForeWAMConfig  # the config the checkpoint policy runs with (meta["model_config"])
    meta: dict
    step: int


# ---------------------------------------------------------------------------------------------
# Teacher


def load_teacher(path: str, print_fn=print) -> Teacher:
    """Restore the latest finished checkpoint of a ForeWAM run folder. Clear errors (naming the path)
    for a missing folder, a folder without a ForeWAM checkpoint, or an already distilled checkpoint."""
    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"--teacher {path}: no such checkpoint folder (for --stage flash, --teacher names the "
                         "--ckpt-dir of a trained ForeWAM run)")
    try:
        meta = read_meta(str(p))
    except Exception as e:  # noqa: BLE001 - anything orbax cannot read is "not a checkpoint"
        raise ValueError(f"--teacher {path} is not a ForeWAM checkpoint folder ({type(e).__name__}: {e})") from e
    if meta is None:
        hint = ""
        if (p / "params.msgpack").exists():
            hint = (" (it is a latent-action teacher folder, the --teacher of the forewam stage; --stage flash "
                    "needs the trained ForeWAM run's --ckpt-dir)")
        raise ValueError(f"--teacher {path} is not a ForeWAM checkpoint folder: it holds no finished orbax "
                         f"checkpoint{hint}")
    missing = [k for k in ("model_config", "train_config", "total_steps") if k not in meta]
    if missing:
        raise ValueError(f"--teacher {path} is not a ForeWAM checkpoint: its meta lacks {missing}")
    if "flash" in meta:
        raise ValueError(f"--teacher {path} is already a distilled (Flash) checkpoint; distil from the original "
                         f"ForeWAM checkpoint ({meta['flash'].get('teacher')})")
    state, meta = restore_latest(str(p))
    config = model_config_from_dict(meta["model_config"])
    trained = train_config_from_dict(meta["train_config"]).model_config(config)
    if trained.routing != config.routing:
        print_fn(f"[flash] warning: {path} was trained with routing {trained.routing!r} but its model_config (which "
                 f"the checkpoint policy runs) has {config.routing!r}; distilling under the policy's config")
    return Teacher(path=str(p.resolve()), params=state.params, config=config, meta=meta, step=int(meta["step"]))


def policy_params(teacher_params: dict, gen: dict) -> dict:
    """The Flash policy's params: the teacher's with the action DiT replaced by G."""
    return {**teacher_params, "action_dit": gen}


# ---------------------------------------------------------------------------------------------
# The step


def _optimizer(lr: float, fc: FlashConfig) -> optax.GradientTransformation:
    """Clip, then AdamW at a constant learning rate. The lr lives in the optimizer state
    (inject_hyperparams), so one compiled step serves every lr (and a resume keeps the stored one)."""
    def make(learning_rate):
        return optax.chain(optax.clip_by_global_norm(fc.clip_norm),
                           optax.adamw(learning_rate, b1=fc.b1, b2=fc.b2, weight_decay=fc.weight_decay,
                                       mask=lambda p: jax.tree.map(lambda x: x.ndim >= 2, p)))

    return optax.inject_hyperparams(make)(learning_rate=jnp.float32(lr))


def make_optimizers(fc: FlashConfig):
    """(generator optimizer, fake optimizer)."""
    if fc.gen_lr is None or fc.fake_lr is None:
        raise ValueError("FlashConfig learning rates are unresolved: call flash_config.resolve(teacher.meta)")
    return _optimizer(fc.gen_lr, fc), _optimizer(fc.fake_lr, fc)


def init_flash_state(teacher_params: dict, fc: FlashConfig) -> FlashState:
    """G and fake both start as copies of the teacher's action DiT (OneDP's warm start)."""
    opt_g, opt_f = make_optimizers(fc)
    gen = jax.tree.map(jnp.array, teacher_params["action_dit"])
    fake = jax.tree.map(jnp.array, teacher_params["action_dit"])
    return FlashState(step=jnp.zeros((), jnp.int32), gen=gen, fake=fake, opt_gen=opt_g.init(gen),
                      opt_fake=opt_f.init(fake), rng=jax.random.key_data(jax.random.key(fc.seed)))


def _run_config(config: ForeWAMConfig, fc: FlashConfig) -> ForeWAMConfig:
    config = config.for_training()
    return config.replace(dtype=fc.compute_dtype) if fc.compute_dtype and fc.compute_dtype != config.dtype else config


def _sample_t(rng, b: int, fc: FlashConfig) -> jax.Array:
    return flash.sample_distill_t(rng, (b,), fc.t_min, fc.t_max)


def flash_kv(params: dict, batch: dict, rng, config: ForeWAMConfig) -> tuple[KVCache, jax.Array]:
    """The policy's prefill (policy.prefill_current) for a training batch's current latent z[:, :1],
    under a stop-gradient. Returns (teacher KVCache, context)."""
    kv, ctx = prefill_current(params, batch["z"][:, :1], batch["text_context"], batch["proprio"], rng, config=config)
    return jax.lax.stop_gradient(kv), jax.lax.stop_gradient(ctx)


def _kv_for(action_params: dict, kv: KVCache, ctx: jax.Array, config: ForeWAMConfig) -> KVCache:
    """The video K/V of the prefill with the context K/V of another action DiT (its own cross-attention)."""
    ck, cv = action_context_kv({"action_dit": action_params}, ctx, config=config)
    return kv.replace(ctx_k=ck, ctx_v=cv)  # the same video K/V and context rows (ctx_bias)


def action_velocity(action_params: dict, kv: KVCache, ctx: jax.Array, x_t: jax.Array, t: jax.Array,
                    config: ForeWAMConfig) -> jax.Array:
    """v(x_t, t) of an action DiT reading the prefill K/V (its context K/V from its own params)."""
    return denoise_step({"action_dit": action_params}, _kv_for(action_params, kv, ctx, config), x_t, t,
                        config=config).astype(jnp.float32)


def generator_sample(gen: dict, kv: KVCache, ctx: jax.Array, noise: jax.Array, config: ForeWAMConfig,
                     num_steps: int = 2) -> jax.Array:
    """G(noise): `denoise_actions` with G's params on the policy's shifted `num_steps` grid, i.e. exactly
    what make_policy_fn(config, num_steps) computes with params["action_dit"] = gen."""
    return denoise_actions({"action_dit": gen}, _kv_for(gen, kv, ctx, config), noise, config=config,
                           num_steps=num_steps)


def _step_key(fc: FlashConfig) -> FlashConfig:
    """fc with the fields that do not enter the compiled step (run length, logging, seed, lrs) neutralised."""
    key = fc.replace(**{k: FlashConfig.__dataclass_fields__[k].default for k in _RUN_ONLY + ("seed",)})
    return key.replace(gen_lr=1.0, fake_lr=1.0)  # placeholders: the lrs are optimizer state (_optimizer)


def make_flash_step(config: ForeWAMConfig, fc: FlashConfig):
    """Jitted ``(state, teacher_params, batch) -> (state, metrics)``, cached per (config, the step-relevant
    part of fc): a resumed run in the same process reuses the compiled program."""
    return _make_flash_step(config, _step_key(fc))


@functools.lru_cache(maxsize=16)
def _make_flash_step(config: ForeWAMConfig, fc: FlashConfig):
    cfg = _run_config(config, fc)
    cdt = jnp.dtype(cfg.dtype)
    opt_g, opt_f = make_optimizers(fc)

    def step(state: FlashState, teacher: dict, batch: dict):
        teacher = compute_params(teacher, cdt)
        rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
        k_pre, k_fake, k_gen = jax.random.split(rng, 3)
        kv, ctx = flash_kv(teacher, batch, k_pre, cfg)  # teacher video K/V + the teacher's context K/V
        b = kv.k.shape[1]
        shape = (b, cfg.horizon, cfg.action_dim)

        def v_of(ap, kv_a):  # velocity of action-DiT params `ap` reading cache `kv_a`
            return lambda x, t: denoise_step({"action_dit": ap}, kv_a, x, t, config=cfg).astype(jnp.float32)

        def sample(gen_c, kv_g, key):  # G(noise) = denoise_actions(num_steps) with G's params
            return denoise_actions({"action_dit": gen_c}, kv_g, flash.generator_noise(key, shape, fc.stochastic),
                                   config=cfg, num_steps=fc.num_steps)

        # 1. fake updates: flow matching on sg(G samples) (G fixed here: its context K/V once).
        gen_c = compute_params(state.gen, cdt)
        kv_gen = jax.lax.stop_gradient(_kv_for(gen_c, kv, ctx, cfg))

        def fake_loss(fake, x0, t, eps):
            fake_c = compute_params(fake, cdt)
            return flash.fake_velocity_loss(fake_c, x0, t, eps,
                                            lambda p, x, tt: action_velocity(p, kv, ctx, x, tt, cfg))

        def fake_update(carry, key):
            fake, opt_state = carry
            k_noise, k_t, k_eps = jax.random.split(key, 3)
            x0 = jax.lax.stop_gradient(sample(gen_c, kv_gen, k_noise))
            loss, g = jax.value_and_grad(fake_loss)(fake, x0, _sample_t(k_t, b, fc),
                                                     jax.random.normal(k_eps, shape, jnp.float32))
            up, opt_state = opt_f.update(g, opt_state, fake)
            return (optax.apply_updates(fake, up), opt_state), (loss, optax.tree.norm(g))

        (fake, opt_fake), (l_fake, gn_fake) = jax.lax.scan(
            fake_update, (state.fake, state.opt_fake), jax.random.split(k_fake, fc.fake_updates))

        # 2. generator update: the KL gradient against the frozen teacher and the updated fake network.
        fake_c = compute_params(fake, cdt)
        v_real = v_of(teacher["action_dit"], kv)
        v_fake = v_of(fake_c, _kv_for(fake_c, kv, ctx, cfg))
        k_noise, k_t, k_eps = jax.random.split(k_gen, 3)
        t = _sample_t(k_t, b, fc)
        eps = jax.random.normal(k_eps, shape, jnp.float32)

        def gen_loss(gen):
            gc = compute_params(gen, cdt)
            x0 = sample(gc, _kv_for(gc, kv, ctx, cfg), k_noise)  # gradients reach G's context K/V too
            return flash.dmd_generator_loss(x0, t, eps, v_real, v_fake, fc.weight)

        l_gen, g = jax.value_and_grad(gen_loss)(state.gen)
        up, opt_gen = opt_g.update(g, state.opt_gen, state.gen)
        gen = optax.apply_updates(state.gen, up)
        metrics = {"loss_gen": l_gen, "loss_fake": jnp.mean(l_fake), "grad_norm_gen": optax.tree.norm(g),
                   "grad_norm_fake": jnp.mean(gn_fake)}
        return FlashState(step=state.step + 1, gen=gen, fake=fake, opt_gen=opt_gen, opt_fake=opt_fake,
                          rng=state.rng), metrics

    return jax.jit(step)


# ---------------------------------------------------------------------------------------------
# Checkpoints


def _zeros_like(abstract):
    return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), abstract)


class FlashCheckpointer:
    """One orbax step = {state (ordinary ForeWAM TrainState), flash (distillation state), meta}."""

    def __init__(self, ckpt_dir: str, teacher: Teacher, max_to_keep: int | None = 3):
        self.dir = os.path.abspath(ckpt_dir)
        self.teacher = teacher
        self.mngr = _manager(self.dir, max_to_keep)
        self._abstract = None

    def abstract_export(self):
        """Structure of the exported TrainState (as restore_latest rebuilds it from the meta)."""
        if self._abstract is None:
            m = self.teacher.meta
            self._abstract = abstract_state(self.teacher.config, train_config_from_dict(m["train_config"]),
                                            m["total_steps"])
        return self._abstract

    def save(self, state: FlashState, *, data_state: dict, fc: FlashConfig) -> int:
        from forewam_jax.train.optim import TrainState

        step = int(jax.device_get(state.step))
        if step in self.mngr.all_steps():
            return step
        t = self.teacher
        abstract = self.abstract_export()
        export = TrainState(step=state.step, params=policy_params(t.params, state.gen),
                            opt_state=_zeros_like(abstract.opt_state), rng=state.rng)
        rest = {"step": state.step, "fake": state.fake, "opt_gen": state.opt_gen, "opt_fake": state.opt_fake,
                "rng": state.rng}
        meta = {**{k: v for k, v in t.meta.items() if k not in ("step", "data")}, "step": step, "data": data_state,
                "flash": {"teacher": t.path, "teacher_step": t.step, "num_steps": fc.num_steps,
                          "stochastic": fc.stochastic, "variant": fc.variant, "config": dataclasses.asdict(fc),
                          "total_steps": fc.steps}}
        self.mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(export),
                                                     flash=ocp.args.StandardSave(rest),
                                                     meta=ocp.args.JsonSave(meta)))
        self.mngr.wait_until_finished()
        return step

    def latest_step(self) -> int | None:
        return self.mngr.latest_step()

    def restore(self, step: int, fc: FlashConfig) -> tuple[FlashState, dict]:
        abstract_rest = jax.eval_shape(lambda: (lambda s: {"step": s.step, "fake": s.fake, "opt_gen": s.opt_gen,
                                                           "opt_fake": s.opt_fake, "rng": s.rng})(
            init_flash_state(self.teacher.params, fc)))
        sds = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), tree)  # noqa: E731
        args = ocp.args.Composite(state=ocp.args.StandardRestore(sds(self.abstract_export())),
                                  flash=ocp.args.StandardRestore(sds(abstract_rest)), meta=ocp.args.JsonRestore())
        out = self.mngr.restore(step, args=args)
        r = out["flash"]
        st = FlashState(step=r["step"], gen=out["state"].params["action_dit"], fake=r["fake"], opt_gen=r["opt_gen"],
                        opt_fake=r["opt_fake"], rng=r["rng"])
        return st, out["meta"]

    def close(self):
        self.mngr.close()


def check_resume(meta: dict, teacher: Teacher, fc: FlashConfig) -> None:
    """Clear errors for resuming a Flash run with another teacher or another distillation config."""
    f = meta.get("flash")
    if f is None:
        raise ValueError("the folder holds ForeWAM checkpoints that are not a Flash run: use a fresh --ckpt-dir")
    if f["teacher"] != teacher.path or f["teacher_step"] != teacher.step:
        raise ValueError(f"the Flash run was distilled from {f['teacher']} (step {f['teacher_step']}), not "
                         f"{teacher.path} (step {teacher.step})")
    stored = dict(f["config"])
    want = dataclasses.asdict(fc)
    diff = {k: (stored.get(k), v) for k, v in want.items() if k not in _RUN_ONLY and stored.get(k) != v}
    if diff:
        raise ValueError(f"the Flash run was written with another distillation config (stored vs requested: {diff})")


# ---------------------------------------------------------------------------------------------
# The loop


def _fmt(m: dict) -> str:
    return (f"gen {m['loss_gen']:.4g} fake {m['loss_fake']:.4g} |g| {m['grad_norm_gen']:.3g} "
            f"|f| {m['grad_norm_fake']:.3g}")


def distill(teacher, data_iter, ckpt_dir: str | None = None, *, flash_config: FlashConfig | None = None,
            resume: bool = False, print_fn=print, callback=None, progress: bool | None = None):
    """OneDP distillation of ``teacher`` (a ForeWAM checkpoint folder or a `Teacher`) for
    ``flash_config.steps`` generator updates in total (a resumed run continues to the same total).

    data_iter yields batches with z [B, F_lat, h, w, c] (frame 0 = current; only it is used),
    text_context [B, L, text_dim], proprio [B, 8], and has state()/restore() (DemoLoader, SyntheticData).
    callback(step, metrics) is called after every step. Returns (FlashState, history of the steps run
    here). Checkpoints (see the module docstring) every ``ckpt_every`` steps and at the end; non-finite
    losses stop the run after saving the last good state (FloatingPointError)."""
    t = teacher if isinstance(teacher, Teacher) else load_teacher(teacher, print_fn)
    fc = (flash_config or FlashConfig()).resolve(t.meta)
    if ckpt_dir is not None and Path(ckpt_dir).resolve() == Path(t.path):
        raise ValueError(f"--ckpt-dir {ckpt_dir} is the teacher's folder: give the Flash run its own folder")
    ckpt = FlashCheckpointer(ckpt_dir, t, fc.max_to_keep) if ckpt_dir else None
    step_fn = make_flash_step(t.config, fc)
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    teacher_params = jax.device_put(t.params, dev)

    state = None
    try:
        if ckpt is not None and ckpt.latest_step() is not None:
            if not resume:
                raise ValueError(f"{ckpt_dir} already holds checkpoints (latest step {ckpt.latest_step()}): pass "
                                 "resume=True to continue that run, or use a fresh directory")
            meta = read_meta(ckpt.dir)
            check_resume(meta, t, fc)
            state, meta = ckpt.restore(meta["step"], fc)
            data_iter.restore(meta["data"])
            print_fn(f"resumed from {ckpt_dir} at step {meta['step']}")
        if state is None:
            state = init_flash_state(t.params, fc)
        state = jax.device_put(state, dev)
        print_fn(f"[flash] {fc.variant} distillation of {t.path} (step {t.step}) into a {fc.num_steps}-step "
                 f"generator: {fc.steps} steps, gen lr {fc.gen_lr:.3g}, fake lr {fc.fake_lr:.3g}, "
                 f"{fc.fake_updates} fake update(s) per step, weight {fc.weight}")

        def save(s):
            if ckpt is not None:
                ckpt.save(s, data_state=data_iter.state(), fc=fc)

        start = int(state.step)
        log = RunLog(ckpt_dir, fc.steps, start, log_every=fc.log_every, fmt=_fmt, print_fn=print_fn,
                     progress=progress, name="flash step", jsonl="flash_metrics.jsonl", tb="tb_flash")
        print_fn = log.print
        history = []
        try:
            for step in range(start, fc.steps):
                raw = next(data_iter)
                batch = {"z": np.asarray(raw["z"])[:, :1], "text_context": raw["text_context"],
                         "proprio": raw["proprio"]}
                new_state, m = step_fn(state, teacher_params, batch)
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                if not all(math.isfinite(v) for v in m.values()):
                    save(state)
                    raise FloatingPointError(f"non-finite Flash loss or gradient at step {step + 1} ({_fmt(m)}); "
                                             f"last good state (step {int(state.step)}) saved to {ckpt_dir}")
                state = new_state
                m["step"] = step + 1
                history.append(m)
                log.record(step + 1, m, batch["z"].shape[0])
                if fc.ckpt_every and (step + 1) % fc.ckpt_every == 0:
                    save(state)
                if callback is not None:
                    callback(step + 1, m)
            save(state)
        finally:
            log.close()
    finally:
        if ckpt is not None:
            ckpt.close()
    return state, history


# ---------------------------------------------------------------------------------------------
# `python train.py --stage flash`


def main_flash(args, argv=None) -> int:
    """The flash branch of train.py (cli.main calls it with the parsed args). --teacher names the ForeWAM
    checkpoint; data as in the forewam stage (default: the dataset recorded in the teacher's meta)."""
    import argparse

    if not args.teacher:
        print("train.py: --stage flash needs --teacher CKPT (the --ckpt-dir of a trained ForeWAM run)",
              file=sys.stderr)
        return 2
    if args.grad_accum != 1 or args.remat != "none" or getattr(args, "fsdp", 1) != 1 or getattr(args, "distributed", False):
        print("train.py: --stage flash runs on one device and does not support --grad-accum / --remat / --fsdp / "
              "--distributed", file=sys.stderr)
        return 2
    # --steps given explicitly? (cli's default 200 is the forewam stage's; flash defaults to a fraction of
    # the teacher's total steps.)
    probe = argparse.ArgumentParser(add_help=False)
    probe.add_argument("--steps", type=int, default=None)
    explicit_steps = probe.parse_known_args(sys.argv[1:] if argv is None else argv)[0].steps
    try:
        teacher = load_teacher(args.teacher)
        cfg = teacher.config
        if args.ckpt_dir is None:
            args.ckpt_dir = str(Path(args.teacher.rstrip("/\\")).with_name(Path(args.teacher.rstrip("/\\")).name
                                                                              + "_flash"))
            print(f"[flash] no --ckpt-dir: checkpoints go to {args.ckpt_dir}")
        fc = FlashConfig(steps=explicit_steps, gen_lr=args.gen_lr, fake_lr=args.fake_lr,
                         fake_updates=args.fake_updates or FlashConfig.fake_updates, stochastic=not args.deterministic,
                         compute_dtype="bfloat16" if args.bf16 else None, seed=args.seed,
                         ckpt_every=args.ckpt_every, log_every=args.log_every)
        if args.data == "synthetic":
            from forewam_jax.train.loop import SyntheticData

            data = SyntheticData(cfg, args.batch_size, seed=args.seed)
        else:
            from forewam_jax.data.loader import DemoLoader

            if args.data is not None:
                root = Path(args.data)
                if not root.exists():
                    raise ValueError(f"--data {args.data}: no such file or folder")
            elif teacher.meta.get("dataset", {}).get("root"):
                root = Path(teacher.meta["dataset"]["root"])
                if not root.exists():
                    raise ValueError(f"the teacher's dataset {root} (meta dataset.root) is gone: pass --data")
                print(f"[flash] data: the teacher's dataset {root}")
            else:
                from forewam_jax.train.cli import default_data

                root = default_data(cfg, args.demos, args.demo_worlds, args.seed)
            cached = teacher.meta.get("dataset", {}).get("latent_cache")
            if args.latent_cache is None and args.data is None and cached and Path(cached).exists():
                args.latent_cache = cached  # the teacher's own cache (its fingerprint is checked on open)
                print(f"[flash] latents: the teacher's cache {cached}")
            ns = teacher.meta.get("norm_stats")  # normalise proprio as the teacher saw it (and the policy does)
            norm = ({"stats": {k: v for k, v in ns.items() if k != "mode"}, "norm_mode": ns.get("mode", "mean_std")}
                    if ns and "actions" in ns and "proprio" in ns else {})
            data = DemoLoader(cfg, str(root), args.batch_size, latent_cache=args.latent_cache,
                              vae_params=teacher.params["vae"],
                              text_cache=args.text_cache, seed=args.seed, **norm)
        state, history = distill(teacher, data, args.ckpt_dir, flash_config=fc, resume=args.resume)
    except ValueError as e:
        print(f"train.py: {str(e).replace('resume=True', '--resume')}", file=sys.stderr)
        return 2
    if history:
        print(f"done: flash step {int(state.step)}, last gen loss {history[-1]['loss_gen']:.4g}, fake loss "
              f"{history[-1]['loss_fake']:.4g}, checkpoints in {args.ckpt_dir}")
    print(f"evaluate it: python evaluate.py --suite SUITE --tasks T --policy forewam:{args.ckpt_dir} --out runs/eval "
          "(the checkpoint's meta sets 2 denoising steps)")
    return 0

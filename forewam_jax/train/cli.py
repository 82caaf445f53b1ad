"""Command line of `python train.py` (train.py only calls `main`).

    python train.py                                   # the embedded default (below), on a CPU
    python train.py --data DEMOS/ --preset small --steps 20000 --ckpt-dir runs/small
    python train.py --data DEMOS/ --stage teacher --ckpt-dir runs/small      # the teacher alone
    python train.py --data synthetic --preset tiny --steps 200 --ckpt-dir runs/tiny --resume

Data (`--data`):
  (none)     the embedded default: scripted demonstrations of LIBERO-Object task 0 recorded in the
             MJX port by the privileged-state expert (`python -m forewam_jax.data generate`, first
             use only; cached under ~/.cache/forewam/default_data, with their VAE latents), then the
             `tiny` preset trained on them (4000 steps of 16 clips, lr 3e-4) into runs/default;
             evaluate it with the printed evaluate.py command (RESULTS.md: what it reaches).
  DIR        a folder of LIBERO-layout HDF5 demonstrations (the real LIBERO datasets or ours);
             latents are encoded with the model's VAE on the fly, or read from `--latent-cache`
             (`python -m forewam_jax.data cache`); instructions from `--text-cache`, else the labelled
             fallback encoder.
  synthetic  deterministic batches with learnable structure (loop.SyntheticData): a smoke test of
             the objective, optimiser and checkpointing, not a robot policy.

Stages: the latent-action teacher (FSQ inverse dynamics on VAE latents of frames t and t+32) is
trained first (`--teacher-steps`, saved to CKPT_DIR/teacher/ and reused by a resume) unless
`--teacher DIR` gives one; `--stage teacher` stops after it. The ForeWAM stage then trains with
the teacher frozen (its code is the stop-gradient LA target). `--stage flash --teacher CKPT`
distils a trained ForeWAM checkpoint into ForeWAM-Flash (OneDP, 2 denoising steps; docs/ONEDP.md),
on --data (default: the dataset recorded in CKPT's meta), into --ckpt-dir (default: CKPT_flash).

Several devices (forewam_jax/train/sharding.py): whenever more than one device is visible (or
`--fsdp` > 1) the ForeWAM stage runs on a mesh (data, fsdp) = (devices / fsdp, fsdp) over all of them:
every device gets a distinct slice of the batch (`--batch-size` is the global batch of one
micro-step, a multiple of the device count) and with `--fsdp N` the large parameters and their
Adam moments are split N ways (FSDP). One host, 8 GPUs:

    python train.py --data DEMOS/ --preset small --batch-size 16 --ckpt-dir runs/dp8             # data 8
    python train.py --data DEMOS/ --preset small --batch-size 16 --fsdp 8 --ckpt-dir runs/fsdp8  # fsdp 8

Several hosts: start one process per host with the same flags plus `--distributed` (calls
jax.distributed.initialize() first; SLURM / Open MPI / Cloud TPU are detected, elsewhere set
JAX_COORDINATOR_ADDRESS=host0:port, FOREWAM_NUM_PROCESSES and FOREWAM_PROCESS_ID), e.g.

    srun --nodes=2 --ntasks-per-node=1 --gpus-per-node=8 python train.py --distributed \
        --data DEMOS/ --preset small --batch-size 64 --fsdp 8 --ckpt-dir /shared/runs/2x8

Each process loads its share of the global batch; --ckpt-dir must be on storage all hosts see.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from forewam_jax.config import PRESETS, get_config
from forewam_jax.train.losses import TRAIN_PRESETS, train_preset
from forewam_jax.train.loop import SyntheticData, train

DEFAULT_SUITE, DEFAULT_TASK = "libero_object", 0
DEFAULT_RUN_LR = 3e-4  # the embedded default (tiny preset, 16 demos): see RESULTS.md


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python train.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="'synthetic' or a folder of LIBERO-layout HDF5 demos (default: the embedded "
                                   "scripted LIBERO-Object demos)")
    ap.add_argument("--stage", default="forewam", choices=["forewam", "teacher", "flash"],
                    help="flash: OneDP distillation of a trained ForeWAM checkpoint (--teacher CKPT) into a "
                         "2-step action generator (forewam_jax/train/flash_stage.py)")
    ap.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="model size")
    ap.add_argument("--ablation", default="forewam", choices=sorted(TRAIN_PRESETS),
                    help="paper Table 4 variant (routing and LA weight)")
    ap.add_argument("--steps", type=int, default=4000, help="total optimizer steps (a resumed run continues to it)")
    ap.add_argument("--batch-size", type=int, default=16,
                    help="global batch of one micro-step (all devices and hosts; a multiple of the device count)")
    ap.add_argument("--lr", type=float, default=None,
                    help="peak learning rate (default: the paper's 1e-4; 3e-4 for the embedded default run, "
                         "the rate its measured result in RESULTS.md used)")
    ap.add_argument("--warmup-steps", type=int, default=100)
    ap.add_argument("--grad-accum", type=int, default=1)
    ap.add_argument("--bf16", action="store_true", help="bf16 matmuls with fp32 master weights")
    ap.add_argument("--remat", nargs="?", const="passes", default="none", choices=["none", "passes", "blocks"],
                    help="recompute activations in the backward: 'passes' (each of the three passes; the default "
                         "of a bare --remat) or 'blocks' (each DiT block: least memory)")
    ap.add_argument("--fsdp", type=int, default=1,
                    help="FSDP size: mesh (data, fsdp) = (devices / N, N) over all visible devices (sharding.py)")
    ap.add_argument("--distributed", action="store_true",
                    help="multi-host: call jax.distributed.initialize() first (one process per host)")
    ap.add_argument("--ckpt-dir", help="checkpoint folder (orbax); none: no checkpoints (default run: runs/default)")
    ap.add_argument("--ckpt-every", type=int, default=50)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--resume", action="store_true", help="continue the run in --ckpt-dir")
    ap.add_argument("--init-from", help="converted Wan2.1 weights (python -m forewam_jax.convert --out DIR): the "
                                        "video DiT, the VAE if converted, the action DiT (converted or interpolated)")
    ap.add_argument("--max-seconds", type=float, default=None,
                    help="stop (with a checkpoint) after this much training wall time; --resume continues")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--teacher", help="forewam/teacher stages: folder of a trained latent-action teacher "
                                      "(CKPT_DIR/teacher of an earlier run); --stage flash: the trained ForeWAM "
                                      "checkpoint folder (that run's --ckpt-dir) to distil")
    ap.add_argument("--teacher-steps", type=int, default=300)
    flash = ap.add_argument_group("--stage flash (defaults: docs/ONEDP.md; --steps: 25% of the teacher's total)")
    flash.add_argument("--gen-lr", type=float, help="generator lr (default: teacher lr * 0.01)")
    flash.add_argument("--fake-lr", type=float, help="fake velocity network lr (default: teacher lr * 0.2)")
    flash.add_argument("--fake-updates", type=int, help="fake updates per generator update (default 4)")
    flash.add_argument("--deterministic", action="store_true", help="OneDP-D (zero generator noise) instead of -S")
    ap.add_argument("--latent-cache", help="VAE latent cache of --data (python -m forewam_jax.data cache)")
    ap.add_argument("--text-cache", help="instruction embeddings (python -m forewam_jax.text embed)")
    ap.add_argument("--demos", type=int, default=16, help="default data: successful demonstrations to record")
    ap.add_argument("--demo-worlds", type=int, default=8, help="default data: worlds simulated at once")
    ap.add_argument("--demo-seed", type=int, default=None,
                    help="default data: the expert's seed (default: --seed); fix it to train several seeds on one "
                         "recording (bench/ablation.py)")
    return ap.parse_args(argv)


def default_data(cfg, episodes: int, worlds: int, seed: int) -> Path:
    """Record (once) the embedded default: scripted LIBERO-Object task 0 demos at the preset's size."""
    from forewam_jax.data.record import generate
    from mjx_envs import sources

    size = cfg.image_size[0]
    out = sources.cache_dir() / "default_data" / f"{DEFAULT_SUITE}_t{DEFAULT_TASK}_{size}px_n{episodes}_s{seed}"
    print(f"[train] default data: {episodes} scripted demos of {DEFAULT_SUITE} task {DEFAULT_TASK} at {size}px "
          f"-> {out} (recorded once; a CPU takes minutes)")
    generate(DEFAULT_SUITE, [DEFAULT_TASK], episodes=episodes, num_worlds=worlds, image_size=size, out=out,
             seed=seed)
    return out


def default_latents(cfg, root: Path, vae_params) -> Path:
    """The default data's VAE latents, encoded once with the model's (frozen) VAE: the teacher and the
    ForeWAM stage then read arrays instead of running the VAE on every sampled clip."""
    from forewam_jax.data.cache import build_latent_cache, vae_fingerprint

    out = root / f"latents_{cfg.name}_vae{vae_fingerprint(vae_params)[:10]}"
    print(f"[train] VAE latents of the default data -> {out} (encoded once)")
    build_latent_cache(root, out, cfg, vae_params)
    return out


def _teacher_io(path: Path):
    from flax import serialization

    from forewam_jax.train.teacher import TeacherConfig

    def save(params, tcfg):
        path.mkdir(parents=True, exist_ok=True)
        tmp = path / "params.msgpack.tmp"
        tmp.write_bytes(serialization.msgpack_serialize(params))
        os.replace(tmp, path / "params.msgpack")
        (path / "config.json").write_text(json.dumps(tcfg.__dict__))

    def load():
        if not (path / "params.msgpack").exists():
            raise ValueError(f"{path} holds no teacher (params.msgpack); train one with --stage teacher")
        tcfg = TeacherConfig(**json.loads((path / "config.json").read_text()))
        return serialization.msgpack_restore((path / "params.msgpack").read_bytes()), tcfg

    return save, load


def _pairs(loader):
    while True:
        b = next(loader)
        yield b["z"][:, 0], b["z_t32"]


def main(argv=None) -> int:
    args = parse(argv)
    if args.resume and not args.ckpt_dir:
        print("train.py: --resume needs --ckpt-dir", file=sys.stderr)
        return 2
    if args.demo_seed is not None and args.data is not None:
        print(f"train.py: --demo-seed is the default data's recording seed; --data {args.data} is given",
              file=sys.stderr)
        return 2
    from forewam_jax.train import sharding as shd

    shd.maybe_initialize_distributed(args.distributed)  # before anything touches a device
    if args.stage == "flash":  # the preset and data come from the teacher checkpoint
        from forewam_jax.train.flash_stage import main_flash

        return main_flash(args, argv)
    cfg = get_config(args.preset)
    if args.lr is None:
        args.lr = DEFAULT_RUN_LR if args.data is None else 1e-4
    tc = train_preset(args.ablation, lr=args.lr, warmup_steps=args.warmup_steps, grad_accum=args.grad_accum,
                      compute_dtype="bfloat16" if args.bf16 else None, remat=args.remat, seed=args.seed,
                      log_every=args.log_every, ckpt_every=args.ckpt_every)
    teacher, extra_meta, params = None, {}, None
    try:
        import jax

        mesh = shd.mesh_for(args.fsdp)
        n_proc = jax.process_count()
        if (args.batch_size * args.grad_accum) % n_proc:
            raise ValueError(f"--batch-size {args.batch_size} x --grad-accum {args.grad_accum} is not divisible by "
                             f"the {n_proc} processes")
        print(f"[train] {shd.describe(mesh)}")
        from forewam_jax.model import init_params

        params = init_params(cfg, jax.random.key(tc.seed))
        if args.init_from:
            from forewam_jax.train.init import init_from_converted

            params = init_from_converted(params, args.init_from, cfg, seed=tc.seed)
        if args.data == "synthetic":
            if args.stage == "teacher":
                raise ValueError("--stage teacher needs demonstrations (--data DIR or the default), not synthetic "
                                 "batches (their la_code is given)")
            data = SyntheticData(cfg, args.batch_size * args.grad_accum, seed=args.seed)
            if n_proc > 1:  # every process draws the global batch and keeps its rows
                data = shd.ProcessSlice(data)
        else:
            from forewam_jax.data.clips import stats_for_checkpoint
            from forewam_jax.data.loader import DemoLoader

            if args.data is None:
                if args.ckpt_dir is None:
                    args.ckpt_dir = "runs/default"
                root = default_data(cfg, args.demos, args.demo_worlds,
                                    args.seed if args.demo_seed is None else args.demo_seed)
            else:
                root = Path(args.data)
                if not root.exists():
                    raise ValueError(f"--data {args.data}: no such file or folder")
            if args.data is None and args.latent_cache is None:
                args.latent_cache = str(default_latents(cfg, root, params["vae"]))
            data = DemoLoader(cfg, str(root), args.batch_size * args.grad_accum // n_proc,
                              latent_cache=args.latent_cache,
                              vae_params=params["vae"], text_cache=args.text_cache,
                              seed=args.seed, process_index=jax.process_index(), process_count=n_proc,
                              # placed on the mesh in the prefetch thread; the loop's shard_batch passes them on
                              sharding=None if mesh is None else shd.batch_sharding(mesh))
            if data.stats is not None:
                extra_meta["norm_stats"] = stats_for_checkpoint(data.stats, data.norm_mode)
            extra_meta["dataset"] = {"root": str(root), "latent_cache": args.latent_cache}
            tdir = Path(args.teacher) if args.teacher else (Path(args.ckpt_dir) / "teacher" if args.ckpt_dir else None)
            save_t, load_t = _teacher_io(tdir) if tdir else (None, None)
            if tdir is not None and (tdir / "params.msgpack").exists() and args.stage == "forewam":
                teacher = load_t()
                print(f"[train] latent-action teacher from {tdir}")
            elif args.teacher:
                teacher = load_t()  # raises: names the folder
            else:
                from forewam_jax.train.teacher import TeacherConfig, fit_teacher

                if n_proc > 1:  # each process would fit its own teacher on its own share of the data
                    raise ValueError("a multi-host run needs a trained latent-action teacher: fit it in one "
                                     "process first (--stage teacher --ckpt-dir DIR), then pass --teacher DIR/teacher")
                tcfg = TeacherConfig(latent_channels=cfg.video.in_dim, code_dim=cfg.la_dim)
                print(f"[train] teacher: {args.teacher_steps} steps on (z_t, z_t+32) of {root}")
                t_params, hist = fit_teacher(tcfg, _pairs(data), args.teacher_steps, seed=args.seed,
                                             log_every=args.log_every * 5)
                if hist:
                    print(f"[train] teacher mse {hist[0]['teacher_mse']:.4f} -> {hist[-1]['teacher_mse']:.4f}")
                if save_t is not None:
                    save_t(t_params, tcfg)
                teacher = (t_params, tcfg)
            if args.stage == "teacher":
                print(f"done: teacher saved to {tdir}" if tdir else "done: teacher trained (no --ckpt-dir: not saved)")
                return 0
            data.restore({**data.state(), "index": 0})  # the ForeWAM stage starts at the first batch
        state, history = train(cfg, data, args.steps, args.ckpt_dir, train_config=tc, resume=args.resume,
                               params=params, teacher=teacher, extra_meta=extra_meta or None, max_seconds=args.max_seconds,
                               mesh=mesh)
    except ValueError as e:  # e.g. a folder that already holds another run, a bad dataset
        print(f"train.py: {str(e).replace('resume=True', '--resume')}", file=sys.stderr)
        return 2
    if history:
        print(f"done: step {int(state.step)}, last loss {history[-1]['loss']:.4f}"
              + (f", checkpoints in {args.ckpt_dir}" if args.ckpt_dir else ""))
    if args.ckpt_dir and args.data != "synthetic":
        # Replanning every half chunk (the tiny preset's chunk is 8 actions), as RESULTS.md's run.
        replan = f" --replan-steps {max(1, get_config(args.preset).horizon // 2)}"
        print(f"evaluate it: python evaluate.py --suite {DEFAULT_SUITE if args.data is None else 'SUITE'} "
              f"--tasks {DEFAULT_TASK if args.data is None else 'T'} --policy forewam:{args.ckpt_dir}{replan} "
              "--out runs/eval")
    return 0

"""Convert released Wan2.1 weights into one orbax checkpoint of our JAX trees.

    python -m forewam_jax.convert --dit Wan2.1-T2V-1.3B/diffusion_pytorch_model.safetensors \
        [--vae Wan2.1_VAE.pth] [--t5 models_t5_umt5-xxl-enc-bf16.pth] [--tokenizer google/umt5-xxl] \
        [--init-action-dit [--preset wan2.1-1.3b]] --out weights/wan2.1-1.3b [--dtype bfloat16|float32]

DIR layout (written to a temporary sibling directory, renamed into place when complete):
    DIR/params/         orbax (StandardCheckpointer) tree {"video_dit": ..., ["action_dit", "vae", "t5"]}
    DIR/manifest.json   sources with sha256, detected layout, dtype, parameter counts, configs
    DIR/tokenizer/      a copy of --tokenizer, if given

Restore with `load_converted(DIR) -> (params, manifest)`.

Converters plug in by name (COMPONENTS): `module.fn(path) -> params | (params, info)`; the VAE and
T5 modules are imported only when their flag is used.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib
import json
import os
import shutil
import sys

import numpy as np

# tree key -> (module, function). fn(path, *, dtype=None, cfg=None, return_info=False) -> params or
# (params, info dict with "files", "layout", "config", ...); keyword arguments are passed only if accepted.
COMPONENTS = {
    "video_dit": ("forewam_jax.weights.dit", "convert_dit"),
    "vae": ("forewam_jax.weights.vae", "convert_vae"),
    "t5": ("forewam_jax.weights.t5", "convert_t5"),
}
_LABEL = {"video_dit": "DiT", "vae": "VAE", "t5": "T5"}


def get_converter(component: str):
    mod_name, fn_name = COMPONENTS[component]
    try:
        mod = importlib.import_module(mod_name)
        return getattr(mod, fn_name)
    except ModuleNotFoundError as e:
        if e.name != mod_name:
            raise
    except AttributeError:
        pass
    raise NotImplementedError(f"{_LABEL[component]} conversion not available yet "
                              f"({mod_name}.{fn_name} does not exist)")


def _call(fn, path, dtype, cfg):
    """fn(path, [cfg], [dtype=], [return_info=True]) as far as its signature allows."""
    import inspect

    ps = inspect.signature(fn).parameters
    kw = {}
    if "dtype" in ps:
        kw["dtype"] = dtype
    if "return_info" in ps:
        kw["return_info"] = True
    if cfg is not None and "cfg" in ps:
        kw["cfg"] = cfg
    return fn(path, **kw)


def _file_entries(files) -> list[dict]:
    from forewam_jax.weights.io import sha256_file

    return [{"path": os.path.abspath(f), "bytes": os.path.getsize(f), "sha256": sha256_file(f)} for f in files]


def _jsonable(x):
    if dataclasses.is_dataclass(x):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)


def _count(tree) -> int:
    import jax

    return int(sum(np.prod(np.shape(a)) for a in jax.tree.leaves(tree)))


def _cast(tree, dtype):
    import jax
    import jax.numpy as jnp

    if dtype is None:
        return tree
    return jax.tree.map(lambda a: np.asarray(a).astype(dtype, copy=False)
                        if jnp.issubdtype(np.asarray(a).dtype, jnp.floating) else np.asarray(a), tree)


def _dtypes(tree) -> list[str]:
    import jax

    return sorted({str(np.asarray(a).dtype) for a in jax.tree.leaves(tree)})


def convert(out: str, dit: str | None = None, vae: str | None = None, t5: str | None = None,
            tokenizer: str | None = None, dtype: str | None = None, init_action_dit: bool = False,
            preset: str | None = None, overwrite: bool = False, log=print) -> dict:
    """Convert the given sources and write DIR (see module docstring). Returns the manifest.

    preset: config preset the DiT must match (default: infer the size from the checkpoint); also the
    action-DiT config for `init_action_dit` (default then "wan2.1-1.3b")."""
    import ml_dtypes

    from forewam_jax.config import get_config

    out = os.path.abspath(out)
    if os.path.exists(out) and not overwrite:
        raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
    if not (dit or vae or t5):
        raise ValueError("nothing to convert: give at least one of --dit, --vae, --t5")
    if init_action_dit and not dit:
        raise ValueError("--init-action-dit needs --dit")
    np_dtype = None if dtype is None else np.dtype(ml_dtypes.bfloat16 if dtype == "bfloat16" else dtype)
    sources = {"video_dit": dit, "vae": vae, "t5": t5}
    # Fail early (before hours of hashing/conversion) if a requested converter is missing.
    fns = {k: get_converter(k) for k, p in sources.items() if p}

    fcfg = get_config(preset) if preset else None
    tree, comps, raw_info = {}, {}, {}
    for key, path in sources.items():
        if not path:
            continue
        log(f"[convert] {key}: {path}")
        res = _call(fns[key], path, np_dtype, fcfg.video if (fcfg and key == "video_dit") else
                    (fcfg.vae if (fcfg and key == "vae") else None))
        params, info = res if isinstance(res, tuple) else (res, {})
        raw_info[key] = info
        params = _cast(params, np_dtype)
        info = dict(info)
        files = info.pop("files", None) or _source_files(path)
        comps[key] = {**_jsonable(info), "source": os.path.abspath(path), "files": _file_entries(files),
                      "dtype": _dtypes(params), "num_params": _count(params)}
        tree[key] = params
        log(f"[convert] {key}: {comps[key]['num_params']:,} params, {comps[key]['dtype']}, "
            f"layout {info.get('layout', '?')}")
    if init_action_dit:
        from forewam_jax.weights.dit import interpolate_action_dit

        cfg = fcfg or get_config("wan2.1-1.3b")
        if cfg.video != raw_info["video_dit"].get("config"):
            raise ValueError(f"preset {cfg.name}: its video DiT config {cfg.video} differs from the "
                             f"checkpoint's {raw_info['video_dit'].get('config')}; pass --preset")
        tree["action_dit"] = interpolate_action_dit(tree["video_dit"], cfg)
        comps["action_dit"] = {"init": "linear interpolation of video_dit (weights/dit.py)", "preset": cfg.name,
                               "config": _jsonable(cfg.action), "dtype": _dtypes(tree["action_dit"]),
                               "num_params": _count(tree["action_dit"])}

    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    tmp = os.path.join(parent, f".{os.path.basename(out)}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        import orbax.checkpoint as ocp

        log(f"[convert] writing {tmp}/params")
        with ocp.StandardCheckpointer() as ck:
            ck.save(os.path.join(tmp, "params"), tree)
        manifest = {
            "format": "forewam-jax-weights/1",
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "params": "params", "dtype": dtype or "checkpoint", "components": comps,
            "total_params": int(sum(c["num_params"] for c in comps.values())),
            "command": " ".join(sys.argv),
        }
        if tokenizer:
            dst = os.path.join(tmp, "tokenizer")
            if os.path.isdir(tokenizer):
                shutil.copytree(tokenizer, dst)
                files = sorted(os.path.join(r, f) for r, _, fs in os.walk(tokenizer) for f in fs)
            else:
                os.makedirs(dst)
                shutil.copy2(tokenizer, dst)
                files = [tokenizer]
            manifest["tokenizer"] = {"source": os.path.abspath(tokenizer), "dir": "tokenizer",
                                     "files": _file_entries(files)}
        with open(os.path.join(tmp, "manifest.json"), "w") as f:
            json.dump(manifest, f, indent=2)
        if os.path.exists(out):  # --overwrite: swap in, then drop the old one
            old = os.path.join(parent, f".{os.path.basename(out)}.old-{os.getpid()}")
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log(f"[convert] wrote {out} ({manifest['total_params']:,} params)")
    return manifest


def _source_files(path: str) -> list[str]:
    if os.path.isdir(path):
        return sorted(os.path.join(path, f) for f in os.listdir(path)
                      if f.endswith((".safetensors", ".json", ".pth", ".pt", ".bin")))
    return [path]


def load_converted(out: str, components=None) -> tuple[dict, dict]:
    """DIR written by `convert` -> (params tree of numpy arrays, manifest dict)."""
    import orbax.checkpoint as ocp

    out = os.path.abspath(out)
    with open(os.path.join(out, "manifest.json")) as f:
        manifest = json.load(f)
    with ocp.StandardCheckpointer() as ck:
        params = ck.restore(os.path.join(out, manifest.get("params", "params")))
    if components is not None:
        params = {k: params[k] for k in components}
    return params, manifest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forewam_jax.convert", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dit", help="Wan2.1 DiT: .safetensors, *.safetensors.index.json, .pth or a directory")
    ap.add_argument("--vae", help="Wan2.1 VAE (Wan2.1_VAE.pth or diffusers vae/)")
    ap.add_argument("--t5", help="umT5-XXL encoder (models_t5_umt5-xxl-enc-bf16.pth or text_encoder/)")
    ap.add_argument("--tokenizer", help="tokenizer file or directory, copied into DIR/tokenizer")
    ap.add_argument("--out", required=True, help="output directory DIR")
    ap.add_argument("--dtype", choices=["bfloat16", "float32"], default=None,
                    help="cast all weights (default: keep the checkpoint dtype)")
    ap.add_argument("--init-action-dit", action="store_true",
                    help="also store action_dit initialised by linear interpolation of the DiT")
    ap.add_argument("--preset", default=None,
                    help="config preset the DiT must match (default: inferred from the checkpoint); also the "
                         "action-DiT config for --init-action-dit (default then wan2.1-1.3b)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing DIR")
    a = ap.parse_args(argv)
    from forewam_jax.weights.io import CheckpointError

    try:
        convert(a.out, dit=a.dit, vae=a.vae, t5=a.t5, tokenizer=a.tokenizer, dtype=a.dtype,
                init_action_dit=a.init_action_dit, preset=a.preset, overwrite=a.overwrite)
    except (CheckpointError, NotImplementedError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Time and peak RAM of converting a full-size (fake) Wan2.1-T2V-1.3B DiT checkpoint.

    python bench/convert_fullsize.py [--keys ../shared/docs/wan_keys/dit_1p3b_keys.tsv] [--workdir /tmp]

Writes a bf16 safetensors file with the exact 825 keys and shapes of the release (constant values;
about 2.8 GB), then runs, each in a fresh process so peak RSS is its own:
  1. `convert_dit` (size inferred)                       - the converter alone
  2. `python -m forewam_jax.convert --dit F --out D`      - CLI incl. the orbax write
  3. the CLI with `--init-action-dit`                     - plus the interpolated action DiT
Prints a table and writes JSON (default bench/results/convert_fullsize.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def write_fake(tsv: Path, out: Path) -> int:
    import ml_dtypes
    import numpy as np

    from forewam_jax.weights.io import write_safetensors

    rows = []
    for line in tsv.read_text().splitlines():
        wan, wshape, *_ = line.split("\t")
        rows.append((wan, tuple(int(s) for s in wshape.strip("[]").split(","))))
    bf16 = np.dtype(ml_dtypes.bfloat16)
    write_safetensors(str(out), [(k, s, bf16, (lambda s=s, i=i: np.full(s, i / 1024.0, bf16)))
                                 for i, (k, s) in enumerate(rows)])
    return len(rows)


def run(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS GB) of a child process."""
    code = ("import resource, subprocess, sys, time; t = time.time(); r = subprocess.run(sys.argv[1:]); "
            "print(time.time() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode)")
    out = subprocess.run([sys.executable, "-c", code, *cmd], capture_output=True, text=True, cwd=ROOT)
    wall, rss_kb, rc = out.stdout.strip().splitlines()[-1].split()
    if int(rc) != 0:
        raise RuntimeError(f"{cmd} failed:\n{out.stderr[-3000:]}")
    return float(wall), int(rss_kb) / 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--keys", default=str(ROOT.parent / "shared/docs/wan_keys/dit_1p3b_keys.tsv"))
    ap.add_argument("--workdir", default=tempfile.gettempdir())
    ap.add_argument("--out", default=str(ROOT / "bench/results/convert_fullsize.json"))
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(dir=args.workdir, prefix="convert_bench_"))
    try:
        ckpt = work / "diffusion_pytorch_model.safetensors"
        t0 = time.time()
        n = write_fake(Path(args.keys), ckpt)
        gb = ckpt.stat().st_size / 1e9
        print(f"fake checkpoint: {n} tensors, {gb:.2f} GB bf16, written in {time.time() - t0:.1f} s", flush=True)
        py = sys.executable
        cases = {
            "convert_dit": [py, "-c", f"from forewam_jax.weights import convert_dit; convert_dit({str(ckpt)!r})"],
            "cli --dit": [py, "-m", "forewam_jax.convert", "--dit", str(ckpt), "--out", str(work / "o1")],
            "cli --dit --init-action-dit": [py, "-m", "forewam_jax.convert", "--dit", str(ckpt), "--out",
                                            str(work / "o2"), "--init-action-dit"],
        }
        rows = []
        print(f"{'case':<30} {'wall s':>8} {'peak RSS GB':>12} {'x model size':>13}")
        for name, cmd in cases.items():
            wall, peak = run(cmd)
            rows.append({"case": name, "wall_s": wall, "peak_rss_gb": peak, "ratio_to_model": peak / gb})
            print(f"{name:<30} {wall:>8.1f} {peak:>12.2f} {peak / gb:>13.2f}", flush=True)
            shutil.rmtree(work / "o1", ignore_errors=True)
            shutil.rmtree(work / "o2", ignore_errors=True)
        res = {"device": f"cpu: {platform.processor() or platform.machine()}, {os.cpu_count()} cores",
               "host": platform.node(), "checkpoint_gb": gb, "rows": rows}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2))
        print(f"wrote {args.out}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

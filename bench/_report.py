"""Shared bits of the bench scripts: the device's name and the JSON result file."""

from __future__ import annotations

import json
from pathlib import Path


def save_json(path, obj, indent: int = 2) -> None:
    """``obj`` as JSON to ``path``, atomically (a temporary file, then a rename): a run killed while
    writing keeps the previous file whole. Creates the parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=indent))
    tmp.replace(path)


def device_name() -> str:
    import jax

    dev = jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', '?')}"


def write_json(path: str | None, args, rows: list[dict]) -> None:
    """{device, jax, args, rows} to ``path`` (nothing when path is None)."""
    if not path:
        return
    import jax

    save_json(path, {"device": device_name(), "jax": jax.__version__, "args": vars(args), "rows": rows}, indent=1)

"""Shared bits of the bench scripts: the device's name and the JSON result file."""

from __future__ import annotations

import json


def device_name() -> str:
    import jax

    dev = jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', '?')}"


def write_json(path: str | None, args, rows: list[dict]) -> None:
    """{device, jax, args, rows} to ``path`` (nothing when path is None)."""
    if not path:
        return
    import jax

    with open(path, "w") as f:
        json.dump({"device": device_name(), "jax": jax.__version__, "args": vars(args), "rows": rows}, f, indent=1)

"""Shared bits of the bench scripts: the device's name and the JSON result file."""

from __future__ import annotations


def save_json(path, obj, indent: int = 2) -> None:
    """``obj`` as JSON to ``path``, atomically; creates the parent folders (mjx_envs.workers)."""
    from mjx_envs.workers import write_json_atomic

    write_json_atomic(path, obj, indent=indent)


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

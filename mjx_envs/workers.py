"""Child-process plumbing shared by ``evaluate.py --jobs`` and ``bench/expert_success.py --jobs``:
an atomic JSON writer and a scheduler that runs one process per unit of work, the first alone."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path
from typing import Callable, Hashable, Iterable


def write_json_atomic(path, obj, indent: int = 1) -> None:
    """``obj`` as JSON to ``path`` through a temporary file and a rename, so a process killed while
    writing leaves the previous file whole. Creates the parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=indent))
    os.replace(tmp, path)


def run_first_alone(units: Iterable[Hashable], jobs: int, start: Callable[[Hashable], subprocess.Popen],
                    on_exit: Callable[[Hashable, int], None],
                    on_poll: Callable[[Hashable], None] | None = None, poll_s: float = 0.5) -> None:
    """Run one child process per unit, at most ``jobs`` at once, in the given order.

    The first unit runs alone: it fills the on-disk Warp and XLA kernel caches, which the others
    then read instead of compiling the same kernels K times at once. ``start(unit)`` launches a
    process; ``on_poll(unit)`` is called for every running unit at each poll (progress);
    ``on_exit(unit, returncode)`` once per unit when its process has ended, in the order they end.
    Exceptions from the callbacks propagate after the running processes are killed."""
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    pending, running, first_done = list(units), {}, False
    try:
        while pending or running:
            while pending and len(running) < (jobs if first_done else 1):
                u = pending.pop(0)
                running[u] = start(u)
            time.sleep(poll_s)
            for u, proc in list(running.items()):
                ended = proc.poll() is not None
                if on_poll is not None:
                    on_poll(u)
                if ended:
                    del running[u]
                    first_done = True
                    on_exit(u, proc.returncode)
    finally:
        for proc in running.values():  # only on an exception: nothing is left running behind us
            if proc.poll() is None:
                proc.kill()
                proc.wait()

"""Test-wide settings. CPU compile time dominates the suite: ask XLA for cheap compiles (the numerics
do not depend on these flags) before jax is imported anywhere."""

import os

_flags = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flags).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

"""Matmul/conv FLOPs of a traced function, counted on its jaxpr.

XLA's `cost_analysis()` counts a `while` body once, so a `lax.scan` over 30 layers reports about a
thirtieth of the work. Here each `scan` body is multiplied by its length, `cond` takes its dearest
branch, and every other primitive holding a sub-jaxpr (pjit, remat, custom_jvp/vjp) is entered once.
Only dot_general and conv_general_dilated are counted (2 FLOPs per multiply-add): elementwise work is
a rounding error next to them in a DiT and is not what MFU measures.
"""

from __future__ import annotations

import math

import jax
from jax.extend import core as jcore


def _sub_jaxprs(params):
    for v in params.values():
        vals = v if isinstance(v, (tuple, list)) else (v,)
        for x in vals:
            if isinstance(x, jcore.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jcore.Jaxpr):
                yield x


def jaxpr_flops(jaxpr) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            k = math.prod(lhs[d] for d in lc)
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * k
        elif name == "conv_general_dilated":
            rhs = eqn.invars[1].aval.shape  # kernel; its spec puts out-features first after permutation
            spec = eqn.params["dimension_numbers"].rhs_spec  # (out, in, spatial...)
            k = math.prod(rhs[d] for d in spec[1:])
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * k
        elif name == "scan":
            total += eqn.params["length"] * jaxpr_flops(eqn.params["jaxpr"].jaxpr)
        elif name == "cond":
            total += max(jaxpr_flops(b.jaxpr) for b in eqn.params["branches"])
        else:
            total += sum(jaxpr_flops(j) for j in _sub_jaxprs(eqn.params))
    return total


def count_flops(fn, *args) -> float:
    """FLOPs of one call of fn(*args) (traced, not run)."""
    return jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)

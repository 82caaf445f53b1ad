"""LIBERO's success predicates (``_check_success``) in JAX, one world at a time.

Semantics follow docs/LIBERO.md §8 exactly. All positions are root-body origins
(``data.xpos``) of objects, or site frames (``site_xpos`` / ``site_xmat``) of regions:

* ``(on A B)``, B an object: ``z(B) <= z(A)``, A and B in contact, ``|xy(A) - xy(B)| < 0.03``.
* ``(on A R)``, R a region site: ``δ = R_xmat @ (p_A - p_R)`` (the matrix, not its transpose, as
  LIBERO does); ``size_z - 0.005 < δ_z < size_z + 0.10``, ``|δ_x| < size_x``, ``|δ_y| < size_y``;
  plus contact of A with R's parent object if R belongs to an object (table zones have none).
* ``(in A R)``: ``h = |R_xmat @ size|`` element-wise; ``p_R - h - (0, 0, 0.01) < p_A < p_R + h``
  (strict). No contact requirement.
* ``(open X)`` / ``(close X)``: X an articulated object (all its joints) or a region site (the
  joints of the body that holds the site). Thresholds per fixture category (:data:`ARTICULATION`).
  ``open`` holds if any joint satisfies it, ``close`` needs all joints.
* ``(turnon S)`` / ``(turnoff S)``: stove knob, on iff ``q >= 0.5`` (any joint), off iff ``q < 0``
  (all joints).
* The goal is the AND of all atoms.

"Contact" is robosuite's ``check_contact``: any of the world's active contacts (``index < nacon``
and ``contact__worldid == world``) with one geom in A's collision geoms (group 0) and the other in
B's. MJX-warp keeps one contact buffer for all worlds (``d._impl.contact__geom`` [naconmax, 2]);
inside ``jax.vmap`` over worlds that buffer is not batched, so the world index must be passed in.

Everything is compiled once from :class:`mjx_envs.scene.SceneInfo` + the ``MjModel`` into static
numpy index arrays; :meth:`GoalPredicates.evaluate` is pure and jittable/vmappable.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

__all__ = ["ARTICULATION", "Atom", "GoalPredicates", "compile_goal", "contact_between", "joint_atom", "joint_holds"]

# category -> (open test, close test) as (comparator, threshold); LIBERO articulated_objects.py
# (LIBERO.md §8). Comparators: 'lt' q < t, 'gt' q > t, 'ge' q >= t.
ARTICULATION: dict[str, dict[str, tuple[str, float]]] = {
    "wooden_cabinet": {"open": ("lt", -0.14), "close": ("gt", 0.0)},
    "white_cabinet": {"open": ("lt", -0.14), "close": ("gt", 0.0)},
    "yellow_cabinet": {"open": ("lt", -0.14), "close": ("gt", 0.0)},
    "microwave": {"open": ("lt", -1.3), "close": ("gt", -0.005)},
    "short_cabinet": {"open": ("gt", 0.10), "close": ("lt", 0.0)},
    "short_fridge": {"open": ("gt", 2.0), "close": ("lt", 0.0)},
    "flat_stove": {"turnon": ("ge", 0.5), "turnoff": ("lt", 0.0)},
    "yellow_stove": {"turnon": ("ge", 0.5), "turnoff": ("lt", 0.0)},
}
_ANY = {"open": True, "turnon": True, "close": False, "turnoff": False}  # any joint vs all joints
ON_XY_TOL = 0.03
ON_REGION_Z = (-0.005, 0.10)  # size_z + these
IN_Z_MARGIN = 0.01


@dataclass(frozen=True)
class Atom:
    """One compiled goal atom (static ids only).

    kind: 'on_object' | 'on_region' | 'in_region' | 'joint'.
    a_body / b_body: body ids (root bodies) of A / B (-1 if unused).
    site: region site id (-1 if unused).  size: [3] site half sizes (model ``site_size``).
    contact: index into GoalPredicates.pair_a/pair_b, -1 for no contact requirement.
    qpos: joint qpos addresses (joint atoms); cmp/threshold/any_joint: the test.
    """

    atom: tuple[str, ...]
    kind: str
    a_body: int = -1
    b_body: int = -1
    site: int = -1
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    contact: int = -1
    qpos: tuple[int, ...] = ()
    cmp: str = ""
    threshold: float = 0.0
    any_joint: bool = True


def contact_between(data, world, mask_a: jax.Array, mask_b: jax.Array) -> jax.Array:
    """True if world ``world`` has an active contact between geom sets A and B.

    data: MJX-warp Data (one world's view inside vmap, or a single-world Data).
    world: [] int32 world index.  mask_a, mask_b: [ngeom] bool. Returns [] bool.
    """
    impl = data._impl
    geom = impl.contact__geom  # [naconmax, 2]
    nacon = jnp.reshape(impl.nacon, (-1,))[0]
    live = (jnp.arange(geom.shape[0]) < nacon) & (impl.contact__worldid == world)
    g1, g2 = geom[:, 0], geom[:, 1]
    valid = (g1 >= 0) & (g2 >= 0)
    g1c, g2c = jnp.clip(g1, 0), jnp.clip(g2, 0)
    hit = (mask_a[g1c] & mask_b[g2c]) | (mask_a[g2c] & mask_b[g1c])
    return jnp.any(live & valid & hit)


class GoalPredicates:
    """The goal of one task, compiled. ``evaluate(data, world) -> (success [], atoms [n_atoms])``."""

    def __init__(self, atoms: list[Atom], pair_a: np.ndarray, pair_b: np.ndarray):
        self.atoms = tuple(atoms)
        self.pair_a = pair_a  # [P, ngeom] bool
        self.pair_b = pair_b

    @property
    def n_atoms(self) -> int:
        return len(self.atoms)

    def evaluate(self, data, world=0) -> tuple[jax.Array, jax.Array]:
        """Goal atoms of one world. data: MJX Data (per-world view; xpos/site_xpos/site_xmat must be
        the kinematics the contacts were computed at, i.e. ``mjx.step``/``forward`` output).
        Returns (success [] bool, atoms [n_atoms] bool)."""
        world = jnp.asarray(world, jnp.int32)
        contacts = [contact_between(data, world, jnp.asarray(a), jnp.asarray(b))
                    for a, b in zip(self.pair_a, self.pair_b)]
        out = []
        for at in self.atoms:
            if at.kind == "on_object":
                pa, pb = data.xpos[at.a_body], data.xpos[at.b_body]
                ok = (pb[2] <= pa[2]) & (jnp.linalg.norm(pa[:2] - pb[:2]) < ON_XY_TOL) & contacts[at.contact]
            elif at.kind in ("on_region", "in_region"):
                pa = data.xpos[at.a_body]
                pr = data.site_xpos[at.site]
                r = data.site_xmat[at.site].reshape(3, 3)
                size = jnp.asarray(at.size, pa.dtype)
                if at.kind == "on_region":
                    dl = r @ (pa - pr)
                    ok = ((dl[2] > size[2] + ON_REGION_Z[0]) & (dl[2] < size[2] + ON_REGION_Z[1])
                          & (jnp.abs(dl[0]) < size[0]) & (jnp.abs(dl[1]) < size[1]))
                    if at.contact >= 0:
                        ok = ok & contacts[at.contact]
                else:
                    h = jnp.abs(r @ size)
                    lo = pr - h - jnp.asarray([0.0, 0.0, IN_Z_MARGIN], pa.dtype)
                    ok = jnp.all(pa > lo) & jnp.all(pa < pr + h)
            elif at.kind == "joint":
                ok = joint_holds(at, data.qpos)
            else:  # pragma: no cover
                raise ValueError(at.kind)
            out.append(jnp.asarray(ok, bool))
        atoms = jnp.stack(out) if out else jnp.zeros((0,), bool)
        return jnp.all(atoms), atoms


def _ids(model, obj, names) -> list[int]:
    out = []
    for n in names:
        i = mujoco.mj_name2id(model, obj, n)
        if i < 0:
            raise KeyError(f"{n!r} not in model")
        out.append(i)
    return out


def joint_atom(model: mujoco.MjModel, atom: tuple[str, ...], category: str, joints) -> Atom:
    """The compiled joint atom ``atom`` (op, target) on ``joints`` (names) of an articulated object of
    ``category``, by LIBERO's test for that op (ARTICULATION)."""
    op = atom[0].lower()
    tests = ARTICULATION.get(category, {})
    if op not in tests:
        raise ValueError(f"goal atom {atom}: category {category!r} has no {op!r} test")
    cmp, thr = tests[op]
    jid = _ids(model, mujoco.mjtObj.mjOBJ_JOINT, joints)
    return Atom(atom, "joint", qpos=tuple(int(model.jnt_qposadr[j]) for j in jid), cmp=cmp, threshold=thr,
                any_joint=_ANY[op])


def joint_holds(at: Atom, qpos: jax.Array) -> jax.Array:
    """[] bool: joint atom ``at`` on one world's ``qpos`` [nq]."""
    if not at.qpos:  # LIBERO: any() of nothing is False, all() of nothing is True
        return jnp.asarray(not at.any_joint)
    q = qpos[np.asarray(at.qpos, np.int32)]
    t = jnp.asarray(at.threshold, q.dtype)
    v = {"lt": q < t, "gt": q > t, "ge": q >= t}[at.cmp]
    return jnp.any(v) if at.any_joint else jnp.all(v)


def compile_goal(model: mujoco.MjModel, info) -> GoalPredicates:
    """Compile ``info.goal`` (SceneInfo) against ``model`` into a :class:`GoalPredicates`."""
    O = mujoco.mjtObj
    objects = {o.name: o for o in info.objects + info.fixtures}
    regions = {r.name: r for r in info.regions}
    pairs: dict[tuple[str, str], int] = {}
    masks_a, masks_b = [], []

    def geom_mask(obj_name: str) -> np.ndarray:
        m = np.zeros(model.ngeom, bool)
        m[_ids(model, O.mjOBJ_GEOM, objects[obj_name].contact_geoms)] = True
        return m

    def pair(a: str, b: str) -> int:
        if (a, b) not in pairs:
            pairs[(a, b)] = len(masks_a)
            masks_a.append(geom_mask(a))
            masks_b.append(geom_mask(b))
        return pairs[(a, b)]

    def body(obj_name: str) -> int:
        return _ids(model, O.mjOBJ_BODY, [objects[obj_name].body])[0]

    atoms = []
    for atom in info.goal:
        op = atom[0].lower()
        if op in ("on", "in"):
            a, b = atom[1], atom[2]
            if a not in objects:
                raise ValueError(f"goal atom {atom}: unknown object {a!r}")
            if b in objects and op == "on":
                atoms.append(Atom(atom, "on_object", a_body=body(a), b_body=body(b), contact=pair(a, b)))
                continue
            if b not in regions or not regions[b].site:
                raise ValueError(f"goal atom {atom}: {b!r} is neither an object nor a region site")
            reg = regions[b]
            s = _ids(model, O.mjOBJ_SITE, [reg.site])[0]
            size = tuple(float(x) for x in model.site_size[s])
            if op == "on":
                parent = reg.target if (reg.kind == "site" and reg.target in objects) else None
                atoms.append(Atom(atom, "on_region", a_body=body(a), site=s, size=size,
                                  contact=pair(a, parent) if parent else -1))
            else:
                atoms.append(Atom(atom, "in_region", a_body=body(a), site=s, size=size))
        elif op in ("open", "close", "turnon", "turnoff"):
            x = atom[1]
            if x in objects:
                obj = objects[x]
                joints = obj.joints
            elif x in regions and regions[x].site and regions[x].target in objects:
                obj = objects[regions[x].target]
                sb = int(model.site_bodyid[_ids(model, O.mjOBJ_SITE, [regions[x].site])[0]])
                joints = tuple(mujoco.mj_id2name(model, O.mjOBJ_JOINT, j)
                               for j in range(model.njnt) if int(model.jnt_bodyid[j]) == sb)
            else:
                raise ValueError(f"goal atom {atom}: unknown articulated target {x!r}")
            atoms.append(joint_atom(model, atom, obj.category, joints))
        else:
            raise ValueError(f"unsupported goal predicate {atom}")
    ng = model.ngeom
    pa = np.stack(masks_a) if masks_a else np.zeros((0, ng), bool)
    pb = np.stack(masks_b) if masks_b else np.zeros((0, ng), bool)
    return GoalPredicates(atoms, pa, pb)

"""Parser for LIBERO's BDDL task files (a Lisp-like PDDL dialect).

Semantics follow LIBERO's reading of the files: everything is lower-cased, region names are
prefixed with their target (``main_table`` + ``_`` + ``plate_region``), missing yaw ranges are
``(0, 0)``, missing rgba is ``(0, 0, 1, 0)``, objects/fixtures are grouped by category in order of
first appearance, and the goal is a conjunction of atoms.

    problem = parse_bddl(text)            # or load_bddl(path)
    problem.goal   -> (('on', 'akita_black_bowl_1', 'plate_1'),)
"""

from __future__ import annotations

import ast
import math
import operator
import re
from dataclasses import dataclass
from pathlib import Path

__all__ = ["BDDLError", "Region", "Problem", "tokenize", "parse_bddl", "load_bddl"]

Predicate = tuple[str, ...]  # e.g. ('on', 'a_1', 'b_1') or ('turnon', 'flat_stove_1')


class BDDLError(ValueError):
    """Malformed BDDL text."""


@dataclass(frozen=True)
class Region:
    """One ``(:regions ...)`` entry.

    name: full name ``<target>_<region>`` as used by predicates.
    ranges: rectangles ``(x_min, y_min, x_max, y_max)`` relative to the target (empty for regions
        that are sites of an object).
    yaw_rotation: ``(lo, hi)`` in radians.
    """

    name: str
    local_name: str
    target: str | None
    ranges: tuple[tuple[float, float, float, float], ...] = ()
    yaw_rotation: tuple[float, float] = (0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0)


@dataclass(frozen=True)
class Problem:
    """A parsed BDDL problem. ``objects``/``fixtures`` are ``(instance, category)`` pairs in
    LIBERO's order (categories by first appearance, instances in file order)."""

    problem_name: str  # lower-case, e.g. 'libero_tabletop_manipulation'
    domain: str
    language: str
    regions: tuple[Region, ...]
    fixtures: tuple[tuple[str, str], ...]
    objects: tuple[tuple[str, str], ...]
    obj_of_interest: tuple[str, ...]
    init: tuple[Predicate, ...]
    goal: tuple[Predicate, ...]

    def region(self, name: str) -> Region:
        for r in self.regions:
            if r.name == name:
                return r
        raise KeyError(f"no region {name!r}; regions: {[r.name for r in self.regions]}")

    @property
    def region_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.regions)

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.objects)

    @property
    def fixture_names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.fixtures)

    def category(self, instance: str) -> str:
        for n, c in self.objects + self.fixtures:
            if n == instance:
                return c
        raise KeyError(instance)


# ----------------------------------------------------------------------------------------------
# s-expressions
# ----------------------------------------------------------------------------------------------
_TOKEN = re.compile(r"\(|\)|[^\s()]+")


def tokenize(text: str) -> list:
    """Text -> nested lists of lower-case atoms. Comments start with ';'. One top-level form."""
    text = re.sub(r";.*$", "", text, flags=re.MULTILINE).lower()
    stack: list[list] = [[]]
    for tok in _TOKEN.findall(text):
        if tok == "(":
            stack.append([])
        elif tok == ")":
            if len(stack) == 1:
                raise BDDLError("unbalanced ')'")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok)
    if len(stack) != 1:
        raise BDDLError("unbalanced '('")
    if len(stack[0]) != 1 or not isinstance(stack[0][0], list):
        raise BDDLError("expected exactly one top-level (define ...) form")
    return stack[0][0]


_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv}


def _number(s: str) -> float:
    """A float literal or a small arithmetic expression in ``pi`` (LIBERO evaluates yaw values)."""
    try:
        return float(s)
    except ValueError:
        pass

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id == "pi":
            return math.pi
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = ev(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            return _BINOPS[type(node.op)](ev(node.left), ev(node.right))
        raise BDDLError(f"not a number: {s!r}")

    try:
        return ev(ast.parse(s, mode="eval"))
    except SyntaxError as e:
        raise BDDLError(f"not a number: {s!r}") from e


def _typed_list(items: list) -> list[tuple[str, str]]:
    """``a b - cat c - cat2`` -> [(a, cat), (b, cat), (c, cat2)], with LIBERO's dict semantics
    (a category seen twice keeps its first position and only its last instance list)."""
    groups: dict[str, list[str]] = {}
    pending: list[str] = []
    it = iter(items)
    for tok in it:
        if not isinstance(tok, str):
            raise BDDLError(f"unexpected list in typed list: {tok}")
        if tok == "-":
            try:
                cat = next(it)
            except StopIteration as e:
                raise BDDLError("'-' without a category") from e
            groups[cat] = pending
            pending = []
        else:
            pending.append(tok)
    if pending:  # untyped names
        groups.setdefault("object", []).extend(pending)
    return [(n, c) for c, names in groups.items() for n in names]


def _predicate(form) -> Predicate:
    if not isinstance(form, list) or not form or not all(isinstance(t, str) for t in form):
        raise BDDLError(f"bad predicate {form}")
    return tuple(form)


def _goal_atoms(form) -> list[Predicate]:
    if isinstance(form, list) and form and form[0] == "and":
        out: list[Predicate] = []
        for sub in form[1:]:
            out.extend(_goal_atoms(sub))
        return out
    if isinstance(form, list) and form and form[0] in ("or", "not", "forall", "exists"):
        raise BDDLError(f"unsupported goal connective {form[0]!r} (LIBERO goals are conjunctions)")
    return [_predicate(form)]


def _regions(body: list) -> list[Region]:
    out = []
    for entry in body:
        if not isinstance(entry, list) or not entry or not isinstance(entry[0], str):
            raise BDDLError(f"bad region entry {entry}")
        local = entry[0]
        target, ranges, yaw, rgba = None, [], (0.0, 0.0), (0.0, 0.0, 1.0, 0.0)
        for attr in entry[1:]:
            key = attr[0]
            if key == ":target":
                target = attr[1]
            elif key == ":ranges":
                for rect in attr[1]:
                    if len(rect) != 4:
                        raise BDDLError(f"region {local}: range needs 4 numbers, got {rect}")
                    ranges.append(tuple(_number(x) for x in rect))
            elif key == ":yaw_rotation":
                for value in attr[1]:  # LIBERO keeps the last pair
                    yaw = tuple(_number(x) for x in value)
                if len(yaw) != 2:
                    raise BDDLError(f"region {local}: yaw_rotation needs 2 numbers")
            elif key == ":rgba":
                if len(attr[1]) != 4:
                    raise BDDLError(f"region {local}: rgba needs 4 numbers")
                rgba = tuple(_number(x) for x in attr[1])
            else:
                raise BDDLError(f"region {local}: unknown attribute {key}")
        if target is None:
            raise BDDLError(f"region {local} has no :target")
        out.append(Region(f"{target}_{local}", local, target, tuple(ranges), yaw, rgba))
    return out


def parse_bddl(text: str) -> Problem:
    """Parse BDDL source text into a :class:`Problem`."""
    tree = tokenize(text)
    if not tree or tree[0] != "define":
        raise BDDLError("file must start with (define ...)")
    problem_name, domain, language = "unknown", "", ""
    regions: list[Region] = []
    fixtures: list = []
    objects: list = []
    interest: list[str] = []
    init: list[Predicate] = []
    goal: list[Predicate] = []
    for group in tree[1:]:
        if not isinstance(group, list) or not group:
            raise BDDLError(f"unexpected top-level item {group!r}")
        key = group[0]
        if key == "problem":
            problem_name = group[-1]
        elif key == ":domain":
            domain = group[-1]
        elif key == ":language":
            language = " ".join(t for t in group[1:] if isinstance(t, str))
        elif key == ":regions":
            regions = _regions(group[1:])
        elif key == ":fixtures":
            fixtures = _typed_list(group[1:])
        elif key == ":objects":
            objects = _typed_list(group[1:])
        elif key == ":obj_of_interest":
            interest = [t for t in group[1:]]
        elif key == ":init":
            init = [_predicate(p) for p in group[1:]]
        elif key == ":goal":
            if len(group) != 2:
                raise BDDLError(":goal must hold one formula")
            goal = _goal_atoms(group[1])
        elif key in (":requirements", ":scene_properties"):
            pass
        else:
            raise BDDLError(f"unknown section {key!r}")
    return Problem(
        problem_name=problem_name,
        domain=domain,
        language=language,
        regions=tuple(regions),
        fixtures=tuple(fixtures),
        objects=tuple(objects),
        obj_of_interest=tuple(interest),
        init=tuple(init),
        goal=tuple(goal),
    )


def load_bddl(path: str | Path) -> Problem:
    """Parse a BDDL file."""
    return parse_bddl(Path(path).read_text())

"""Typed reading: a table's values checked against the Struct (or dataclass) that declares them.

A setting is declared once, where its service uses it, as an annotated field: its type, its bounds
(``msgspec.Meta(gt=…, ge=…, le=…)``), its one-line documentation (``description``). This module reads those
declarations (``msgspec.inspect``) to check a value and to say, in one sentence, which key is wrong, what it
must be and what the key means. A field whose value is a matrix carries ``extra={"kind": …}`` and is read by
the scenario, which knows the shapes (:mod:`deploy.scenario.load`).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import msgspec
import numpy as np
from msgspec import inspect as mi

from numerics.kron import Array


class ScenarioError(ValueError):
    """A scenario that cannot be run as written; the message names the key and the fix."""


@functools.cache  # declarations do not change; every section, entry and matrix asks again
def fields(cls: type) -> dict[str, mi.Field]:
    """The declared fields of a Struct or dataclass, by name (read-only: shared between callers)."""
    return {f.name: f for f in mi.type_info(cls).fields}


def _metadata(t: mi.Type) -> mi.Metadata | None:
    """A field's annotations, on it or on the one non-None member of an optional."""
    if isinstance(t, mi.UnionType):
        t = next((m for m in t.types if isinstance(m, mi.Metadata)), t)
    return t if isinstance(t, mi.Metadata) else None


def doc(field: mi.Field) -> str:
    meta = _metadata(field.type)
    return (meta.extra_json_schema or {}).get("description", "") if meta else ""


def extra(field: mi.Field) -> dict[str, Any]:
    """What a matrix-valued field says of its reader (``extra={"kind": …, …}``); empty for a plain value."""
    meta = _metadata(field.type)
    return (meta.extra or {}) if meta else {}


def fail(key: str, x: Any, expected: str, docs: str) -> ScenarioError:
    return ScenarioError(f"{key} must be {expected}; got {x!r} ({docs})")


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _plain(t: mi.Type) -> mi.Type:
    """The type a TOML value must have: Metadata unwrapped, an optional's None dropped (TOML has no null)."""
    if isinstance(t, mi.UnionType):
        others = [m for m in t.types if not isinstance(m, mi.NoneType)]
        if len(others) == 1:
            t = others[0]
    return t.type if isinstance(t, mi.Metadata) else t


def check(key: str, x: Any, field: mi.Field, docs: str | None = None) -> None:
    """Raise a ScenarioError naming ``key`` unless ``x`` is a value of ``field``'s declared type and bounds."""
    docs = docs if docs is not None else doc(field)
    t = _plain(field.type)
    if isinstance(t, mi.FloatType):
        if not _is_number(x) or not math.isfinite(x):
            raise fail(key, x, "a finite number", docs)
        if t.gt is not None and x <= t.gt:
            raise fail(key, x, f"greater than {t.gt:g}", docs)
        if t.ge is not None and x < t.ge:
            raise fail(key, x, f"at least {t.ge:g}", docs)
        if t.le is not None and x > t.le:
            raise fail(key, x, f"at most {t.le:g}", docs)
    elif isinstance(t, mi.IntType):
        lo = t.ge if t.ge is not None else None
        what = (f"a whole number from {lo} to {t.le}" if t.le is not None else
                f"a whole number of at least {lo}" if lo is not None else "a whole number")
        if not isinstance(x, int) or isinstance(x, bool) or (lo is not None and x < lo) or (
                t.le is not None and x > t.le):
            raise fail(key, x, what, docs)
    elif isinstance(t, mi.BoolType):
        if not isinstance(x, bool):
            raise fail(key, x, "true or false", docs)
    elif isinstance(t, mi.StrType):
        if not isinstance(x, str) or not x:
            raise fail(key, x, "a text (in quotes), not empty", docs)
    elif isinstance(t, mi.LiteralType):
        if x not in t.values:
            raise fail(key, x, "one of " + ", ".join(f'"{o}"' for o in t.values), docs)
    elif isinstance(t, mi.ListType | mi.TupleType | mi.VarTupleType):
        vector(key, x, docs, length=_length(t), minimum=_item(t).ge)
    else:  # a declaration this reader does not know is a programming error, not a user's
        raise TypeError(f"{key}: no reader for {t!r}")


def _length(t: mi.Type) -> int | None:
    if isinstance(t, mi.TupleType):
        return len(t.item_types)
    return t.min_length if t.min_length is not None and t.min_length == t.max_length else None


def _item(t: mi.Type) -> mi.FloatType:
    item = t.item_types[0] if isinstance(t, mi.TupleType) else t.item_type
    return item if isinstance(item, mi.FloatType) else mi.FloatType()


def decode(prefix: str, table: dict[str, Any], cls: type, docs: str | None = None) -> Any:
    """``cls`` from ``table`` (keys already known to be its fields), every value checked with ``prefix`` naming
    it (``controller.``, ``faults[2].``). A matrix whose shape depends on other sections (``kind = "matrix"``)
    is the scenario's to check; here it need only be a matrix."""
    info = fields(cls)
    for name, x in table.items():
        reader = extra(info[name]).get("kind")
        if reader is None:
            check(f"{prefix}{name}", x, info[name], docs)
        elif reader != "matrix":
            array(f"{prefix}{name}", x, info[name])
    try:
        return msgspec.convert(table, cls)
    except msgspec.ValidationError as exc:  # only a "matrix" field can get here: its type is its form
        name = str(exc).rpartition("$.")[2].rstrip("`").split(".")[0].split("[")[0]
        form = doc(info[name]) if name in info else str(exc)
        raise ScenarioError(f"{prefix}{name} must be {form}; got {table.get(name)!r}") from None


def array(key: str, x: Any, field: mi.Field) -> Array:
    """A weight or gain field's value as the matrix it means (c·I for a number c, zeros for a gain of 0)."""
    e = extra(field)
    if e["kind"] == "weight":
        return weight(key, x, doc(field), e["size"], definite=e.get("definite", True))
    return gain(key, x, doc(field), tuple(e["shape"]))


# ---- matrix-valued readers (the scenario calls them with the shapes it knows)

def vector(key: str, x: Any, docs: str, *, length: int | None = None, minimum: float | None = None) -> Array:
    what = f"a list of {length} finite numbers" if length is not None else "a list of finite numbers"
    if not isinstance(x, list) or not all(_is_number(e) and math.isfinite(e) for e in x):
        raise fail(key, x, what, docs)
    if length is not None and len(x) != length:
        raise fail(key, x, what, docs)
    if minimum is not None and any(e < minimum for e in x):
        raise fail(key, x, f"{what}, each at least {minimum:g}", docs)
    return np.array(x, dtype=float)


def matrix(key: str, x: Any, docs: str, *, shape: tuple[int, int] | None = None) -> Array:
    what = (f"a {shape[0]}×{shape[1]} matrix (a list of {shape[0]} rows of {shape[1]} finite numbers)" if shape
            else "a matrix (a list of equal-length rows of finite numbers)")
    rows_ok = isinstance(x, list) and len(x) > 0 and all(isinstance(row, list) and row for row in x)
    if not rows_ok or len({len(row) for row in x}) != 1 or not all(
            _is_number(e) and math.isfinite(e) for row in x for e in row):
        raise fail(key, x, what, docs)
    A = np.array(x, dtype=float)
    if shape is not None and A.shape != shape:
        raise fail(key, x, what, docs)
    return A


def weight(key: str, x: Any, docs: str, size: int, *, definite: bool = True) -> Array:
    """A number c (meaning c·I) or a size×size symmetric matrix; positive definite unless semidefinite allowed."""
    what = (f"a positive number or a {size}×{size} symmetric "
            f"{'positive definite' if definite else 'positive semidefinite'} matrix")
    if _is_number(x):
        if not math.isfinite(x) or x <= 0:
            raise fail(key, x, what, docs)
        return float(x) * np.eye(size)
    if not isinstance(x, list):
        raise fail(key, x, what, docs)
    try:
        W = matrix(key, x, docs, shape=(size, size))
    except ScenarioError:
        raise fail(key, x, what, docs) from None
    eig = np.linalg.eigvalsh(0.5 * (W + W.T))
    if not np.allclose(W, W.T) or (eig[0] <= 0 if definite else eig[0] < -1e-12 * max(1.0, eig[-1])):
        raise fail(key, x, what, docs)
    return W


def gain(key: str, x: Any, docs: str, shape: tuple[int, int]) -> Array:
    """0 (no gain) or a matrix of ``shape``."""
    if _is_number(x) and x == 0:
        return np.zeros(shape)
    if not isinstance(x, list):
        raise fail(key, x, f"0 or a {shape[0]}×{shape[1]} matrix", docs)
    return matrix(key, x, docs, shape=shape)

"""A scenario's [[dispersion]] tables: how a Monte Carlo campaign varies it, run by run (``adpdock montecarlo``).

Each entry names one dotted scenario key, a distribution and its bounds, and how the draw changes the scenario's
value: ``set`` replaces it, ``add`` adds to it, ``scale`` multiplies it. The parameters' shape is the draw's
shape: scalar bounds draw one number for the whole value (a scale of the whole matrix cost.R), a list draws one
per element (an offset per axis of plant.initial_state). The entries draw in the order written, from one
generator seeded by the campaign seed and the run's index, so a campaign is a reviewable file and any run can be
drawn again alone.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta

from deploy.scenario.decode import ScenarioError, decode, fields
from deploy.scenario.sections import KEYS

Bound = float | list[float]
# a bound is a number or a list whose length the entry's key decides: its form is checked here, not by the reader
SHAPED = {"kind": "matrix"}


class Dispersion(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    key: Annotated[str, Meta(description="the dotted scenario key it varies, e.g. sensor.sigma")]
    distribution: Annotated[Literal["normal", "uniform", "log_uniform", "integer"], Meta(
        description="normal (mean, sigma), uniform or log_uniform (low, high), integer (low ≤ n < high)")]
    apply: Annotated[Literal["set", "add", "scale"], Meta(
        description="set: the draw replaces the value; add: it is added; scale: it multiplies the value")] = "set"
    mean: Annotated[Bound, Meta(description="a number or a list of numbers, one per element: the normal's mean",
                                extra=SHAPED)] = 0.0
    sigma: Annotated[Bound | None, Meta(description="a number or a list of numbers, one per element: the normal's 1σ",
                                        extra=SHAPED)] = None
    low: Annotated[Bound | None, Meta(description="a number or a list of numbers: the lower bound of a uniform, "
                                                  "log_uniform or integer draw", extra=SHAPED)] = None
    high: Annotated[Bound | None, Meta(description="a number or a list of numbers: the upper bound of a uniform, "
                                                   "log_uniform or integer draw", extra=SHAPED)] = None

    def parameters(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, sigma) of a normal, else (low, high), as arrays broadcast to the draw's shape."""
        a, b = (self.mean, self.sigma) if self.distribution == "normal" else (self.low, self.high)
        return tuple(np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float)))  # type: ignore[return-value]


def base_value(s: Any, key: str) -> Any:
    """A dotted key's value in scenario ``s`` as a table holds it: as written, else its default (KeyError: no such
    key); what a draw adds to or scales."""
    if key in s.table:
        return s.table[key]
    if "." not in key or key not in KEYS or not hasattr(s, key.split(".", 1)[0]):
        raise KeyError(key)
    return msgspec.to_builtins(s.value(key))


def read(value: Any, s: Any) -> tuple[Dispersion, ...]:
    """The [[dispersion]] tables decoded and checked against scenario ``s`` (the values they vary)."""
    if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
        raise ScenarioError("dispersion must be written as [[dispersion]] tables, one per varied key")
    out = []
    for i, table in enumerate(value):
        where = f"dispersion[{i}]"
        known = fields(Dispersion)
        if extra := sorted(set(table) - set(known)):
            raise ScenarioError(f"{where} has no key {extra[0]}; it takes {', '.join(known)}")
        if missing := [n for n, f in known.items() if f.required and n not in table]:
            raise ScenarioError(f"{where} needs {missing[0]}")
        d = decode(f"{where}.", table, Dispersion, docs="a [[dispersion]] entry")
        need = ("sigma",) if d.distribution == "normal" else ("low", "high")
        if missing := [n for n in need if getattr(d, n) is None]:
            raise ScenarioError(f"{where} ({d.distribution} {d.key}) needs {missing[0]}")
        try:
            a, b = d.parameters()
        except ValueError:
            raise ScenarioError(f"{where} ({d.key}): its bounds have different lengths; give numbers or lists of "
                                "one length") from None
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ScenarioError(f"{where} ({d.key}): its bounds must be finite numbers")
        if d.distribution == "normal" and np.any(b < 0):
            raise ScenarioError(f"{where} ({d.key}): sigma must not be negative")
        if d.distribution != "normal" and np.any(a > b):
            raise ScenarioError(f"{where} ({d.key}): low must not exceed high")
        if d.distribution == "log_uniform" and np.any(a <= 0):
            raise ScenarioError(f"{where} ({d.key}): a log_uniform draw needs low > 0")
        if d.distribution == "integer" and (d.apply != "set" or a.ndim or b <= a
                                            or not (float(a).is_integer() and float(b).is_integer())):
            raise ScenarioError(f"{where} ({d.key}): an integer draw sets one whole number (apply = \"set\", whole "
                                "low < high)")
        try:
            current = base_value(s, d.key)
        except KeyError:
            raise ScenarioError(f"{where}: {d.key} is not a scenario key this scenario holds; name a dotted key "
                                "such as sensor.sigma") from None
        if d.apply != "set":
            try:
                np.broadcast_to(a, np.shape(np.asarray(current, float)))
            except (TypeError, ValueError):
                raise ScenarioError(f"{where}: {d.key} = {current!r} cannot take a draw of shape {list(a.shape)} "
                                    f"(apply = {d.apply}); give bounds that are numbers or one per element") from None
        out.append(d)
    return tuple(out)


def draw(entries: tuple[Dispersion, ...], s: Any, rng: np.random.Generator) -> dict[str, Any]:
    """One run's changes (dotted keys) to scenario ``s`` from ``rng``, in the entries' order."""
    changes: dict[str, Any] = {}
    for d in entries:
        a, b = d.parameters()
        if d.distribution == "normal":
            x = rng.normal(a, b)
        elif d.distribution == "uniform":
            x = rng.uniform(a, b)
        elif d.distribution == "log_uniform":
            x = np.exp(rng.uniform(np.log(a), np.log(b)))
        else:
            changes[d.key] = int(rng.integers(int(a), int(b)))
            continue
        if d.apply != "set":
            current = np.asarray(base_value(s, d.key), float)
            x = current + x if d.apply == "add" else current * x
        changes[d.key] = np.asarray(x).tolist()  # plain numbers and lists: what a scenario table holds
    return changes

"""Operator-tunable parameters: how a service declares one, the store's pure core, and the services' client.

One parameter store on the bus (``python -m services.params``) holds every value with its allowed range and is
the only place a value changes: ground tools ask it through ``params/set``, it refuses anything out of range,
publishes the whole table on ``params`` after each change and persists it. Services follow the table
(:class:`ParamsFollower`); their JSON configurations hold the same starting values, so a run in which nobody
tunes anything behaves exactly as without a store. A change takes effect at whatever plant step it arrives:
operator input is not part of lockstep determinism.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bus_schema.messages import ParamSetResult, ParamTable
from bus_schema.runtime import Node, QueryRefusedError


@dataclass(frozen=True)
class Param:
    """A tunable parameter as its service declares it (in its spec.py): the store's table, the starting values and
    the README's table derive from these."""

    name: str  # its MAVLink param_id (at most 16 characters)
    key: str  # the scenario key it starts from, e.g. "controller.stale_s"
    text: str  # what it sets, with its unit
    range_text: str  # its range, as the README says it
    bounds: Callable[[float, Any], tuple[float, float]]  # (starting value, scenario) -> (minimum, maximum)


@dataclass(frozen=True)
class ParamSpec:
    """One parameter as the store holds it."""

    name: str
    value: float
    minimum: float
    maximum: float


class ParameterStore:
    """The table of values and ranges; ``set`` is the only way a value changes."""

    def __init__(self, specs: list[ParamSpec], seq: int = 0) -> None:
        for p in specs:
            if not p.minimum <= p.value <= p.maximum:
                raise ValueError(f"parameter {p.name} = {p.value:g} lies outside its range "
                                 f"[{p.minimum:g}, {p.maximum:g}]")
        self.specs = {p.name: p for p in specs}
        self.seq = seq

    def set(self, name: str, value: float) -> ParamSetResult:
        """Change one value; out of range, unknown or non-finite is refused with the value kept and a reason."""
        spec = self.specs.get(name)
        if spec is None:
            return ParamSetResult(name=name, accepted=False, value=0.0, seq=self.seq,
                                  reason=f"no parameter named {name}")
        if not math.isfinite(value) or not spec.minimum <= value <= spec.maximum:
            return ParamSetResult(name=name, accepted=False, value=spec.value, seq=self.seq,
                                  reason=f"{name} = {value:g} is outside [{spec.minimum:g}, {spec.maximum:g}]; "
                                         f"kept {spec.value:g}")
        if value != spec.value:
            self.specs[name] = ParamSpec(name, float(value), spec.minimum, spec.maximum)
            self.seq += 1
        return ParamSetResult(name=name, accepted=True, value=float(value), seq=self.seq, reason="")

    def table(self) -> ParamTable:
        specs = list(self.specs.values())
        return ParamTable(seq=self.seq, names=[p.name for p in specs], values=[p.value for p in specs],
                          minimums=[p.minimum for p in specs], maximums=[p.maximum for p in specs])

    @classmethod
    def from_table(cls, table: ParamTable) -> ParameterStore:
        specs = [ParamSpec(*row) for row in zip(table.names, table.values, table.minimums, table.maximums,
                                                strict=True)]
        return cls(specs, seq=table.seq)


class ParamsFollower:
    """A service's view of the store: the latest table, and ``apply(values)`` called whenever it changes.

    It asks ``params/get`` once at start (a service that restarts mid-run learns what was tuned) and then
    follows ``params``; a table not newer than the one held is ignored, so the two paths cannot reorder.
    A service that started before the store holds its configuration's values, which are the store's starting
    values, until the first change; one that needs the table itself (the MAVLink bridge) calls :meth:`refresh`.
    """

    def __init__(self, node: Node, apply: Callable[[dict[str, float]], None], timeout_s: float = 0.5) -> None:
        self.node, self.apply = node, apply
        self.lock = threading.Lock()
        self.table: ParamTable | None = None
        node.subscribe("params", ParamTable, self.on_table)
        self.refresh(timeout_s)

    def refresh(self, timeout_s: float = 0.5) -> bool:
        """Ask the store for the table if none is held yet; whether one is held now."""
        if self.table is None:
            with contextlib.suppress(QueryRefusedError):  # no store yet: the configuration holds until it answers
                self.on_table(self.node.query("params/get", None, timeout_s))
        return self.table is not None

    def on_table(self, table: ParamTable) -> None:
        with self.lock:
            if self.table is not None and table.seq <= self.table.seq:
                return
            self.table = table
        self.apply(dict(zip(table.names, table.values, strict=True)))

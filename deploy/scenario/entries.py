"""A scenario's [[faults]] and [[expect]] tables: each entry decoded into the Struct that its kind's code
declares (world faults: sim_bridge/faults.py, bus faults: bus_schema/faults.py, process faults:
deploy/run/process_faults.py, expectations: deploy/scenario/expectations.py), with the same one-sentence errors
as every other key."""

from __future__ import annotations

from typing import Any

from bus_schema import faults as bus
from bus_schema.faults import BusFault
from deploy.run import process_faults as process
from deploy.run.process_faults import ProcessFault
from deploy.scenario.decode import ScenarioError, decode, fields
from deploy.scenario.expectations import KINDS, Expectation
from sim_bridge import faults as world
from sim_bridge.faults import DYNAMICS_FAULTS, WorldFault

Fault = WorldFault | BusFault | ProcessFault
# fault kind -> its Struct (its fields are what a [[faults]] entry of that kind may name)
FAULT_KINDS: dict[str, type] = {**world.KINDS, **bus.KINDS, **process.KINDS}
# fault kind -> the parameters it takes beyond at and duration
FAULT_PARAMS = {kind: tuple(n for n in fields(cls) if n not in ("at", "duration")) for kind, cls in FAULT_KINDS.items()}


def _table_list(value: Any, key: str) -> list[dict[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
        raise ScenarioError(f"{key} must be written as [[{key}]] tables, one per entry")
    return value


def _kind(key: str, i: int, entry: dict[str, Any], allowed: tuple[str, ...], kinds: dict[str, tuple[str, ...]]):
    """The kind of the i-th [[key]] entry, after checking that it names only keys its kind takes."""
    kind = entry.get("kind")
    if kind not in kinds:
        raise ScenarioError(f"{key}[{i}].kind = {kind!r} is not one of {', '.join(kinds)}")
    extra = set(entry) - {"kind", *allowed, *kinds[kind]}
    if extra:
        raise ScenarioError(f"{key}[{i}] ({kind}) has no key {sorted(extra)[0]}; it takes "
                            f"{', '.join((*allowed, *kinds[kind]))}")
    return kind


def faults(value: Any) -> tuple[Fault, ...]:
    out = []
    for i, entry in enumerate(_table_list(value, "faults")):
        kind = _kind("faults", i, entry, ("at", "duration"), FAULT_PARAMS)
        cls = FAULT_KINDS[kind]
        missing = sorted((n for n, f in fields(cls).items() if f.required and n not in entry), key=lambda n: n != "at")
        if missing:
            raise ScenarioError(f"faults[{i}] ({kind}) needs {missing[0]}")
        if kind in DYNAMICS_FAULTS and "duration" in entry:
            raise ScenarioError(f"faults[{i}]: {kind} changes the spacecraft from at on; remove duration")
        out.append(decode(f"faults[{i}].", {k: v for k, v in entry.items() if k != "kind"}, cls,
                          docs=f"a {kind} fault"))
    return tuple(out)


FROM_START = ("mode_never", "abort_within")  # kinds that time from the run's start in a scenario with no faults


def expectations(value: Any, declared: tuple[Fault, ...]) -> tuple[Expectation, ...]:
    out = []
    params = {kind: tuple(n for n in fields(cls) if n != "name") for kind, cls in KINDS.items()}
    for i, entry in enumerate(_table_list(value, "expect")):
        kind = _kind("expect", i, entry, ("name",), params)
        cls = KINDS[kind]
        missing = [n for n, f in fields(cls).items() if f.required and n != "name" and n not in entry]
        if missing:
            raise ScenarioError(f"expect[{i}] ({kind}) needs {missing[0]}")
        table = {k: v for k, v in entry.items() if k != "kind"}
        table["name"] = str(entry.get("name", f"{kind} #{i}"))
        e = decode(f"expect[{i}].", table, cls, docs=f"a {kind} expectation")
        fault = getattr(e, "fault", None)
        # the times refer to a declared fault, the first by default; with none declared, the default is the start
        if fault is not None and fault >= len(declared) and (declared or fault or kind not in FROM_START):
            raise ScenarioError(f"expect[{i}] refers to fault {fault} but the scenario declares "
                                f"{len(declared)} [[faults]]")
        if kind == "rejections_counted" and declared[fault].kind != "message_garbage":
            raise ScenarioError(f"expect[{i}] (rejections_counted) refers to fault {fault}, a "
                                f"{declared[fault].kind}; it needs a message_garbage fault")
        out.append(e)
    return tuple(out)

"""The parameter store process: ``python -m services.params``.

Serves ``params/get`` (the whole table) and ``params/set`` (one change, refused outside its range), publishes
the table on ``params`` after every change, reports each accepted change as an event (a
refusal goes back to the asker alone), and writes the table atomically to ``persist_path`` so that a restarted
store keeps what operators tuned.
"""

from __future__ import annotations

import contextlib
import sys
import threading
from typing import NoReturn

import msgspec

from bus_schema.messages import ParamSet, ParamSetResult, ParamTable, Severity
from bus_schema.runtime import Node, bus_config, load_config, log, service_main, write_atomic
from services.common.params import ParameterStore, ParamSpec
from services.common.persist import read_json
from services.params.spec import ROLE, SERVICE, ParamsConfig


def load_store(cfg: ParamsConfig) -> ParameterStore:
    """The persisted table when there is a readable one with the same names, else the configuration's."""
    store = ParameterStore([ParamSpec(*row) for row in cfg.params])
    try:
        table = read_json(cfg.persist_path, ParamTable)
        saved = None if table is None else ParameterStore.from_table(table)
    except ValueError as exc:
        log(SERVICE, "warning", "ignoring the persisted parameters", path=cfg.persist_path, reason=str(exc))
        return store
    return saved if saved is not None and set(saved.specs) == set(store.specs) else store


def run(args) -> int:
    cfg: ParamsConfig = load_config(args.config, ParamsConfig)
    store = load_store(cfg)
    lock = threading.Lock()  # queries arrive on Zenoh threads
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        def on_get(_request: None) -> ParamTable:
            with lock:
                return store.table()

        def on_set(req: ParamSet) -> ParamSetResult:
            with lock:
                before = store.seq
                old = store.specs[req.name].value if req.name in store.specs else None
                result = store.set(req.name, req.value)
                table = store.table()
                if store.seq != before:
                    if cfg.persist_path:
                        with contextlib.suppress(OSError):  # a full disk must not stop the store serving
                            write_atomic(cfg.persist_path, msgspec.json.encode(table))
                    node.publish("params", table)
            if result.accepted and old != result.value:
                node.event(Severity.INFO, f"parameter {req.name} set to {result.value:g} (was {old:g}) by {req.source}")
            elif not result.accepted:  # the asker reports the refusal to its operator; an event would say it twice
                log(SERVICE, "warning", "parameter change refused", source=req.source, reason=result.reason)
            return result

        node.serve("params/get", on_get)
        node.serve("params/set", on_set)
        node.ready()
        # No table is published at start: a publication before a subscriber is known reaches nobody, and the
        # services start with the same values. They ask params/get when they start; changes are published.
        node.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())

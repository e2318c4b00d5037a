"""The engine a campaign's runs are spread over: Dask distributed, on an embedded local cluster or on a scheduler
the user already runs (its workers on any number of machines).

:func:`map_runs` is the one place that knows it: it submits one task per run, yields each run's result as it
finishes (so the caller can keep it at once), and reports the workers lost on the way. Dask reschedules a lost
worker's runs on the others by itself; a run that kills ``distributed.scheduler.allowed-failures`` workers in a
row (3) ends as a failed run, not as a lost one.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

CONNECT_TIMEOUT_S = 10.0  # a scheduler given by --cluster must answer within this long


class EngineError(RuntimeError):
    """The engine could not be reached or started; the message says which and how to fix it."""


@dataclass(frozen=True)
class Lost:
    """A worker that died while it held runs: its address, and the runs Dask sends to another worker (those it
    was running or had queued, and those it had finished that the campaign had not yet collected)."""

    worker: str
    runs: tuple[int, ...]


def map_runs(fn: Callable[..., dict[str, Any]], tasks: dict[int, tuple], *, cluster: str | None = None,
             workers: int | None = None, name: str = "run", on_start: Callable[[int], None] | None = None,
             on_lost: Callable[[Lost], None] | None = None,
             timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[tuple[int, dict[str, Any]]]:
    """``fn(*tasks[i])`` for every i, on an embedded cluster of ``workers`` processes (one thread each: a run is
    single-threaded numerics) or on the scheduler at ``cluster`` (``tcp://HOST:PORT``); yields (i, result) in the
    order they finish. A run that raised, or whose worker died too often, gives ``{"error": text}``. ``name``
    prefixes the task keys (unique per campaign on a shared scheduler); ``on_start`` is told how many workers
    the engine has once it has one; ``timeout_s`` bounds the wait for a scheduler and for its first worker."""
    import distributed

    keys = {f"{name}-{i}": i for i in tasks}
    lock = threading.Lock()
    collected: set[int] = set()

    def on_event(event: tuple[float, dict[str, Any]]) -> None:
        """The scheduler's events (on the client's thread): a worker removed unexpectedly held these runs."""
        msg = event[1]
        if msg.get("action") != "remove-worker" or msg.get("expected") or on_lost is None:
            return
        held = set(msg.get("processing-tasks", ())) | set(msg.get("lost-computed-tasks", ()))
        with lock:
            runs = tuple(sorted(keys[k] for k in held if k in keys and keys[k] not in collected))
        on_lost(Lost(worker=str(msg.get("worker")), runs=runs))

    with contextlib.ExitStack() as stack:
        try:
            if cluster is None:
                local = stack.enter_context(distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                    dashboard_address=None, silence_logs=logging.CRITICAL))  # the campaign reports what matters
                client = stack.enter_context(distributed.Client(local, set_as_default=False))
            else:
                client = stack.enter_context(distributed.Client(cluster, timeout=timeout_s, set_as_default=False))
        except OSError as exc:  # the scheduler did not answer (distributed raises OSError or its TimeoutError)
            raise EngineError(f"no Dask scheduler answered at {cluster} within {timeout_s:g} s ({exc}); start "
                              "one with `dask scheduler` and give its tcp://HOST:PORT") from None
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except TimeoutError:
            raise EngineError(f"the Dask scheduler at {cluster} has no worker after {timeout_s:g} s; start "
                              f"one with `dask worker {cluster}` on each machine") from None
        if on_start is not None:
            on_start(len(client.scheduler_info()["workers"]))
        client.subscribe_topic("all", on_event)
        stack.callback(client.unsubscribe_topic, "all")  # before the client closes, or the scheduler logs it
        futures = [client.submit(fn, *args, key=key, pure=False) for key, args in
                   ((k, tasks[i]) for k, i in keys.items())]
        for future in distributed.as_completed(futures, loop=client.loop):
            i = keys[future.key]
            try:
                result = future.result()
            except distributed.KilledWorker as exc:
                result = {"error": f"killed its worker {exc.allowed_failures + 1} times"}
            except Exception as exc:  # the run's own failure: reported as that run's, the campaign goes on
                result = {"error": f"{type(exc).__name__}: {exc}"}
            future.release()  # its result is the caller's now: a worker lost later owes nothing for it
            with lock:
                collected.add(i)
            yield i, result


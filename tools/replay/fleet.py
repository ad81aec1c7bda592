"""Where the cells run: in this process (`--serial`), on an embedded Dask `LocalCluster`
(the default), or on an external Dask scheduler (`--scheduler tcp://...`).

Every cell runs the same function (`cell.run_cell`) wherever it runs, and the results
come back here to be written, so a cluster needs no shared folder for results (only the
recordings and the files the configs name, at the same paths). The embedded cluster is
on loopback: its scheduler, nannies and workers listen on 127.0.0.1 only, ephemeral
ports, no dashboard, and Dask's HTTP routes (health, metrics, the dashboard proxy) are
emptied, so its HTTP listeners serve nothing. Its workers are this interpreter's
processes (`sys.executable`), so they run in fencekit's environment; an external
cluster's workers are compared with this process (fencekit, Python, every plugin and
version) before anything is sent.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from fencekit.types import FencekitError

from .cell import environment, run_cell
from .manifest import Cell

LOOPBACK = "127.0.0.1"
QUIET_DASK: dict[str, Any] = {
    "distributed.scheduler.http.routes": [],
    "distributed.worker.http.routes": [],
    "distributed.worker.profile.enabled": False,
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.scheduler.work-stealing": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.tick.limit": "60s",
    "distributed.admin.event-loop-monitor.interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.admin.system-monitor.gil.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
}
"""Dask settings for the embedded cluster. No HTTP routes, so nothing is served on the HTTP
listeners Dask always opens. No statistical profiler: by default it samples every thread's
stack every 10 ms, and a cell's pipeline runs several threads. A worker takes one cell at
a time (`worker-saturation` 1) and the rest wait at the scheduler, so no work needs
stealing. The event loops' housekeeping (tick, event-loop and system monitors, memory
checks) once a second or two instead of every 20-500 ms: on two cores that CPU is the
cells' (docs/FLEET.md, measured here)."""
CONNECT_TIMEOUT_S = 20
WORKERS_TIMEOUT_S = 60


@dataclass
class Done:
    cell: Cell
    ran: dict[str, Any] | None
    """What run_cell returned; None when the cell was lost (its worker died, the
    cluster failed): nothing is written, so the next run tries it again."""
    problem: str | None = None


Runner = Callable[[list[Cell]], Iterator[Done]]


def serial(cells: list[Cell]) -> Iterator[Done]:
    """Each cell in this process, in manifest order."""
    for cell in cells:
        yield Done(cell, run_cell(cell.task()))


@contextlib.contextmanager
def _dask_logs_quiet() -> Iterator[None]:
    """Dask logs its start and stop at INFO (with a "dashboard at" line for an HTTP listener
    that serves nothing here); a replay prints a line per cell instead. -v shows them."""
    logger = logging.getLogger("distributed")
    previous = logger.level
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(previous)


@contextlib.contextmanager
def local_cluster(workers: int) -> Iterator[Any]:
    """A Dask LocalCluster of `workers` processes (one thread each) on loopback."""
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set(QUIET_DASK), _dask_logs_quiet():
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host=LOOPBACK,
            scheduler_port=0,
            dashboard_address=None,
            worker_dashboard_address=None,
            scheduler_kwargs={"dashboard": False, "dashboard_address": f"{LOOPBACK}:0"},
            silence_logs=40,
        )
        try:
            client = Client(cluster)
            try:
                yield client
            finally:
                client.close()
        finally:
            cluster.close()


@contextlib.contextmanager
def external_cluster(address: str) -> Iterator[Any]:
    """A client of the scheduler at `address`, once its workers match this environment."""
    from distributed import Client

    with _dask_logs_quiet():
        yield from _external(address, Client)


def _external(address: str, client_class: Any) -> Iterator[Any]:
    try:
        client = client_class(address, timeout=f"{CONNECT_TIMEOUT_S}s")
    except Exception as exc:
        raise FencekitError(f"--scheduler {address}: cannot connect: {_one_line(exc)}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
        except Exception:
            raise FencekitError(
                f"--scheduler {address}: no worker joined within {WORKERS_TIMEOUT_S} s"
            ) from None
        check_workers(client, address)
        yield client
    finally:
        client.close()


def check_workers(client: Any, address: str) -> None:
    """Every worker must run the fencekit, Python and plugins this process runs."""
    here = environment()
    try:
        theirs = client.run(environment)
    except Exception as exc:
        raise FencekitError(
            f"--scheduler {address}: a worker cannot run fencekit: {_one_line(exc)} "
            "(start the workers in fencekit's environment)"
        ) from None
    for worker, env in sorted(theirs.items()):
        if env == here:
            continue
        differ = [k for k in here if env.get(k) != here[k]]
        detail = ""
        if "plugins" in differ:
            missing = sorted(set(here["plugins"]) - set(env.get("plugins", [])))
            extra = sorted(set(env.get("plugins", [])) - set(here["plugins"]))
            detail = f" (missing here-only {missing[:3]}, extra {extra[:3]})"
        raise FencekitError(
            f"--scheduler {address}: worker {worker} runs another environment: "
            f"{', '.join(differ)} differ{detail}; start the workers in fencekit's environment"
        )


def on_cluster(client: Any) -> Runner:
    """Cells as Dask tasks, one per cell (a clip is never split), yielded as they finish."""

    def run(cells: list[Cell]) -> Iterator[Done]:
        from distributed import as_completed

        by_key = {cell.key: cell for cell in cells}
        futures = [
            client.submit(
                run_cell,
                cell.task(),
                key=cell.key,
                pure=False,
                retries=0,
                priority=cell.recording.size_bytes,  # the longest first
            )
            for cell in cells
        ]
        try:
            for future in as_completed(futures):
                cell = by_key[future.key]
                try:
                    yield Done(cell, future.result())
                except Exception as exc:  # the worker died or the cluster failed
                    yield Done(cell, None, _one_line(exc))
                finally:
                    future.release()
        finally:
            client.cancel([f for f in futures if not f.done()])

    return run


def default_workers() -> int:
    return max(
        1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    )


class Progress:
    """A line per finished cell; on a terminal each also shows the counts and an ETA."""

    def __init__(self, total: int, skipped: int, stream: Any = None):
        self.total = total
        self.skipped = skipped
        self.done = 0
        self.failed = 0
        self.started = time.monotonic()
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def line(self, text: str, failed: bool = False) -> None:
        self.done += 1
        self.failed += failed
        count = f"[{self.skipped + self.done}/{self.total}]"
        tail = ""
        if self.tty:
            tail = f"  ({self._counts()})"
        print(f"{count} {text}{tail}", file=self.stream, flush=True)

    def _counts(self) -> str:
        left = self.total - self.skipped - self.done
        elapsed = time.monotonic() - self.started
        eta = elapsed / self.done * left if self.done else None
        parts = [f"{self.done} run", f"{self.skipped} kept", f"{left} to go"]
        if self.failed:
            parts.append(f"{self.failed} failed")
        if eta is not None and left:
            parts.append(f"ETA {_duration(eta)}")
        return ", ".join(parts)


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    minutes, s = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes} min {s:02d} s"
    hours, m = divmod(minutes, 60)
    return f"{hours} h {m:02d} min"


def _one_line(exc: BaseException) -> str:
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= 300 else text[:297] + "..."

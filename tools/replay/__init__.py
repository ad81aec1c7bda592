"""`fencekit replay MANIFEST`: a fleet's recordings x candidate configs, as whole clips.

The manifest (tools/replay/manifest.py) lists recordings (each a source section) and
configs; every (recording, config) cell runs the real pipeline over the whole clip on
the clip's own clock, so its decisions are the same wherever and whenever it runs: in
this process (`--serial`), on an embedded Dask LocalCluster on loopback (the default), or
on an external Dask cluster (`--scheduler`). Each cell's result is one JSON-lines file
(tools/replay/store.py), written atomically; a rerun keeps every complete result made for
the same recording and config digests and runs the rest. The report compares the configs
with a reference, recording by recording (tools/replay/report.py). See docs/FLEET.md.

This module is imported at every `fencekit` start (for `register_commands`): Dask, the
pipeline and matplotlib are imported only when the command runs.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from fencekit import hookimpl
from fencekit.errors import user_errors

if TYPE_CHECKING:
    from .fleet import Done, Progress
    from .manifest import Cell, Manifest
    from .store import CellResult

EXIT_INCOMPLETE = 1
EXIT_INTERRUPTED = 130


@click.command("replay")
@click.argument("manifest_path", metavar="MANIFEST", type=click.Path(dir_okay=False))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    help="Result folder (default: the manifest's `out`, else runs/replay-NAME beside it).",
)
@click.option("--serial", is_flag=True, help="Run every cell in this process, in order (no Dask).")
@click.option(
    "--workers",
    type=click.IntRange(min=1, max=256),
    help="Worker processes of the embedded cluster (default: one per CPU).",
)
@click.option(
    "--scheduler",
    metavar="tcp://HOST:PORT",
    help="Run on this external Dask scheduler instead of an embedded cluster.",
)
@click.option("--rerun", is_flag=True, help="Run every cell again, even those already finished.")
@click.option("--no-figure", is_flag=True, help="Skip the PNG figure.")
def replay_command(
    manifest_path: str,
    out_dir: str | None,
    serial: bool,
    workers: int | None,
    scheduler: str | None,
    rerun: bool,
    no_figure: bool,
) -> None:
    """Run every recording of MANIFEST through every config and compare the configs.

    Each cell (recording, config) is a whole clip: the pipeline keeps state from frame to
    frame, so a clip is never split. Results go to OUT/cells/RECORDING/CONFIG.jsonl;
    finished cells (a complete file for the same recording and config sha256) are kept
    and not run again. Prints a line per finished cell, then a table of how the configs
    differ (also OUT/summary.md, OUT/summary.json and the figure OUT/replay.png).
    Exit 0 when every cell has a result without error, 1 otherwise, 2 for a bad manifest.
    """
    code = user_errors(_replay)(
        manifest_path, out_dir, serial, workers, scheduler, rerun, no_figure
    )
    if code:
        sys.exit(code)


def _replay(
    manifest_path: str,
    out_dir: str | None,
    serial: bool,
    workers: int | None,
    scheduler: str | None,
    rerun: bool,
    no_figure: bool,
) -> int:
    from fencekit.errors import FencekitError
    from fencekit.registry import load_registry

    from . import fleet, store
    from .manifest import load_manifest

    if serial and (scheduler or workers):
        raise FencekitError("--serial runs in this process: it takes no --scheduler or --workers")
    if scheduler and workers:
        raise FencekitError("--workers is for the embedded cluster: an external one has its own")
    if scheduler is not None and not scheduler.startswith(("tcp://", "tls://")):
        raise FencekitError(
            f"--scheduler: expected tcp://HOST:PORT or tls://HOST:PORT, got {scheduler!r}"
        )
    registry = load_registry()
    for problem in registry.errors:
        click.echo(f"warning: {problem}", err=True)
    manifest = load_manifest(manifest_path, registry)
    for i, config in enumerate(manifest.configs):
        for note in config.notes:
            click.echo(f"note: configs.{i} ({config.id}): {note}", err=True)
    out = Path(out_dir) if out_dir else manifest.default_out()
    cells = list(manifest.cells())
    with store.locked(out), _sigterm_as_interrupt():
        store.remove_strays(out)
        results: dict[tuple[str, str], CellResult] = {}
        todo: list[Cell] = []
        for cell in cells:
            kept = None if rerun else store.finished(store.result_path(out, cell), cell)
            if kept is not None:
                results[(cell.recording.id, cell.config.id)] = kept
            else:
                todo.append(cell)
        where = _where(serial, scheduler, workers, len(todo))
        click.echo(
            f"replay {manifest.spec.name}: {len(manifest.recordings)} recordings x "
            f"{len(manifest.configs)} configs = {len(cells)} cells; {len(results)} finished "
            f"before, {len(todo)} to run{where}; results in {out}",
            err=True,
        )
        progress = fleet.Progress(len(cells), len(results))
        lost: list[str] = []
        try:
            for done in _run(todo, serial, scheduler, workers):
                _record(done, out, results, lost, progress)
        except KeyboardInterrupt:
            click.echo(
                f"interrupted: {progress.done} cells finished in this run are kept; run the "
                "same command again to go on",
                err=True,
            )
            return EXIT_INTERRUPTED
        _report(manifest, out, results, lost, no_figure)
    bad = sum(r.summary["status"] != "ok" for r in results.values()) + len(lost)
    if bad:
        click.echo(f"{bad} of {len(cells)} cells without a clean result (see above)", err=True)
        return EXIT_INCOMPLETE
    return 0


def _where(serial: bool, scheduler: str | None, workers: int | None, todo: int) -> str:
    if not todo:
        return ""
    if serial:
        return " in this process"
    if scheduler:
        return f" on {scheduler}"
    from .fleet import default_workers

    n = min(workers or default_workers(), todo)
    return f" on a local cluster of {n} worker{'s' * (n != 1)}"


def _run(
    todo: list[Cell], serial: bool, scheduler: str | None, workers: int | None
) -> Iterator[Done]:
    from . import fleet

    if not todo:
        return
    if serial:
        yield from fleet.serial(todo)
        return
    if scheduler:
        with fleet.external_cluster(scheduler) as client:
            yield from fleet.on_cluster(client)(todo)
        return
    n = min(workers or fleet.default_workers(), len(todo))
    with fleet.local_cluster(n) as client:
        yield from fleet.on_cluster(client)(todo)


def _record(
    done: Done,
    out: Path,
    results: dict[tuple[str, str], CellResult],
    lost: list[str],
    progress: Progress,
) -> None:
    from . import store

    cell = done.cell
    if done.ran is None:
        lost.append(f"{cell.name}: lost ({done.problem}); the next run tries it again")
        progress.line(f"{cell.name}: lost: {done.problem}", failed=True)
        return
    text = store.encode(cell, done.ran)
    store.write_atomic(store.result_path(out, cell), text)
    result = store.CellResult([json.loads(line) for line in text.splitlines()])
    results[(cell.recording.id, cell.config.id)] = result
    s = result.summary
    if s["status"] != "ok":
        progress.line(f"{cell.name}: error after {s['frames']} frames: {s['error']}", failed=True)
        return
    modes = ", ".join(f"{m} {v:.1f} s" for m, v in s["time_per_mode_s"].items())
    timings = result.timings
    progress.line(
        f"{cell.name}: {s['frames']} frames, {modes}, {s['fault_frames']} fault frames, "
        f"{s['end']} ({timings.get('wall_s')} s, pid {timings.get('pid')} on {timings.get('host')})"
    )


def _report(
    manifest: Manifest,
    out: Path,
    results: dict[tuple[str, str], CellResult],
    lost: list[str],
    no_figure: bool,
) -> None:
    from . import report, store

    recordings = [r.id for r in manifest.recordings]
    configs = [c.id for c in manifest.configs]
    text = report.summary_markdown(
        manifest.spec.name, results, recordings, configs, manifest.reference, lost
    )
    store.write_atomic(out / "summary.md", text)
    data = report.summary_json(results, recordings, configs, manifest.reference)
    store.write_atomic(out / "summary.json", json.dumps(data, indent=2) + "\n")
    click.echo(text.rstrip())
    if not no_figure and results:
        figure = report.write_figure(
            out / "replay.png", results, recordings, configs, manifest.reference
        )
        click.echo(f"\nfigure: {figure}", err=True)


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM ends a replay as Ctrl-C does: finished cells kept, the cluster closed."""

    def handler(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (a test calling in): no handler to install
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@hookimpl
def register_commands(cli: click.Group) -> None:
    cli.add_command(replay_command)

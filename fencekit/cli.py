"""The `fencekit` command line. `fencekit COMMAND --help` is the manual for each command."""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import click
import yaml

from fencekit import __version__
from fencekit.config import Config, json_schema, load_config
from fencekit.errors import user_errors
from fencekit.registry import KINDS, Registry, load_registry


@functools.cache
def _registry() -> Registry:
    """The plugins, loaded once per `fencekit` process (commands and configs share them)."""
    return load_registry()


def registry_with_warnings() -> Registry:
    registry = _registry()
    for problem in registry.errors:
        click.echo(f"warning: {problem}", err=True)
    return registry


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO
    logging.basicConfig(
        level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="fencekit")
@click.option("-v", "--verbose", count=True, help="Debug logging.")
@click.option("-q", "--quiet", is_flag=True, help="Warnings and errors only.")
def cli(verbose: int, quiet: bool) -> None:
    """fencekit: a camera-based virtual fence for collaborative robots.

    A source gives frames, a detector finds people, a zoner places them in zones, a
    policy picks NORMAL / SLOW / STOP, an optimizer picks the move duration, and a
    robot backend executes it. Every stage is a plugin chosen in one YAML file.

    fencekit is a research and integration tool, NOT a safety-rated function
    (ISO 13849 / IEC 62061): it must never be the only protection of a person.
    """
    _setup_logging(verbose, quiet)


def load(config_path: str) -> tuple[Registry, Config]:
    registry = registry_with_warnings()
    return registry, load_config(config_path, registry)


@cli.command()
@click.argument("config_path", metavar="CONFIG", type=click.Path())
@click.option("--realtime", is_flag=True, help="Pace a replay at the file's frame rate.")
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop after this many frames.")
@click.option(
    "--events", "events", help="Write events here ('-' = stdout); overrides telemetry.events."
)
@click.option(
    "--every", type=click.Choice(["frame", "change"]), help="Events per frame or per change."
)
@click.option("--web", is_flag=True, help="Serve the live view (telemetry.web, or its defaults).")
@user_errors
def run(
    config_path: str,
    realtime: bool,
    max_frames: int | None,
    events: str | None,
    every: str | None,
    web: bool,
) -> None:
    """Run the pipeline described by CONFIG until the source ends or Ctrl-C.

    The config is validated and every plugin is built (the model is loaded) before
    any camera or robot is opened. Prints a JSON summary at the end. A replay on a
    terminal shows a progress line (frames, fps, mode, ETA); -q turns it off.
    """
    try:
        _run(config_path, realtime, max_frames, events, every, web)
    except StoppedBeforeRun as exc:
        logging.getLogger("fencekit").info("%s before the run started; nothing was opened", exc)


def _run(
    config_path: str,
    realtime: bool,
    max_frames: int | None,
    events: str | None,
    every: str | None,
    web: bool,
) -> None:
    from fencekit.integrations import observers_for
    from fencekit.pipeline import Pipeline
    from fencekit.views.progress import ProgressObserver

    with stop_on_signals() as stop:
        _, config = load(config_path)
        config = config.with_telemetry(events=events, every=every)
        if web and config.telemetry.web is None:
            from fencekit.config import WebConfig

            web_on = {"web": WebConfig()}
            config = replace(config, telemetry=config.telemetry.model_copy(update=web_on))
        quiet = bool(click.get_current_context().find_root().params.get("quiet"))
        observers = [ProgressObserver(quiet, max_frames), *observers_for(config)]
        pipeline = Pipeline(config, realtime=realtime, max_frames=max_frames, observers=observers)
        stop.target = pipeline
        if pipeline.views is not None and pipeline.views.url:
            click.echo(f"live view: {pipeline.views.url}", err=True)
        summary = pipeline.run()
        if config.telemetry.summary:
            out = json.dumps({"summary": summary}, indent=2)
            click.echo(out, err=config.telemetry.events == "-")
        if pipeline.abandoned:
            _exit_now(0)


@cli.command()
@click.argument("config_path", metavar="CONFIG", type=click.Path())
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop after this many frames.")
@click.pass_context
def view(ctx: click.Context, config_path: str, max_frames: int | None) -> None:
    """Run CONFIG with the live web view on (default http://127.0.0.1:8080/).

    A replay is paced at its frame rate, so it can be watched. The page shows the
    annotated stream, the mode and d*, a chart of d* and latency and the recent events;
    /status and /metrics beside it. Read-only: nothing there can move the robot.
    """
    ctx.invoke(run, config_path=config_path, realtime=True, max_frames=max_frames, web=True)


@cli.command()
@click.argument("config_path", metavar="CONFIG", type=click.Path())
@click.option(
    "--print", "show", is_flag=True, help="Print the effective config, every default filled in."
)
@user_errors
def validate(config_path: str, show: bool) -> None:
    """Check CONFIG: prints OK, or one line per error and exits 2.

    With --print the output is itself a config (the OK line a comment): saved, it
    validates to the same sha256.
    """
    _, config = load(config_path)
    ok = f"OK {config_path} (sha256 {config.sha256[:12]})"
    if show:
        click.echo(yaml.safe_dump(config.as_dict(), sort_keys=False).rstrip())
        ok = f"# {ok}"
    click.echo(ok)


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def plugins(as_json: bool) -> None:
    """List every installed plugin by kind: name, distribution, version, description."""
    registry = registry_with_warnings()
    rows = [
        {
            "kind": p.kind,
            "name": p.name,
            "distribution": p.distribution,
            "version": p.version,
            "module": p.module,
            "description": p.description,
        }
        for p in registry.all()
    ]
    if as_json:
        click.echo(json.dumps({"plugins": rows, "errors": registry.errors}, indent=2))
        return
    for kind in KINDS:
        click.echo(f"{kind}:")
        for row in (r for r in rows if r["kind"] == kind):
            click.echo(
                f"  {row['name']:<20} {row['distribution']} {row['version']:<8} "
                f"{row['description']}"
            )


@cli.command()
def schema() -> None:
    """Print a JSON Schema of the config, including every installed plugin's options."""
    click.echo(json.dumps(json_schema(registry_with_warnings()), indent=2))


class StopRequest:
    """What a signal asked for, handed to the pipeline once there is one."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self._target: Any = None

    @property
    def target(self) -> Any:
        return self._target

    @target.setter
    def target(self, pipeline: Any) -> None:
        """The pipeline to stop; a signal that came while it was being built stops it now."""
        self._target = pipeline
        if self.reason is not None:
            pipeline.request_stop(self.reason)

    def __call__(self, signum: int, _frame: object) -> None:
        reason = f"signal {signal.Signals(signum).name}"
        if self.reason is None:
            self.reason = reason
        if self._target is None:
            raise StoppedBeforeRun(reason)  # nothing is open yet: no robot to stop
        self._target.request_stop(reason)


class StoppedBeforeRun(BaseException):
    """A signal came while the config was read or the plugins built (no device open)."""


@contextmanager
def stop_on_signals(pipeline: Any = None) -> Iterator[StopRequest]:
    """SIGINT / SIGTERM end the run: the robot is halted at once, the logs flushed, exit 0.

    Installed before the config is read and the model loaded, and kept until the summary is
    out, so a signal at any moment of `fencekit run` ends it the same way. The handler only
    sets a flag (it takes no lock, so it cannot deadlock on one the interrupted thread
    holds); the pipeline's stop thread halts the robot, and the loop stops waiting for any
    stage that hangs, so the process ends even if a plugin never returns. A signal before
    the pipeline exists stops it as soon as it is built: it opens, sends its STOP and ends.
    """
    stop = StopRequest()
    if pipeline is not None:
        stop.target = pipeline
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _exit_now(code: int) -> None:
    """Exit without running the interpreter's teardown: a stage thread is still inside a
    plugin (the run has ended, the robot is stopped and every log is closed), and tearing
    down a native runtime under it aborts the process."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


@cli.command()
@click.argument("log_path", metavar="LOG", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@user_errors
def audit(log_path: str, as_json: bool) -> None:
    """Summarise an audit log for an operator, run by run: time per mode, faults, stops, damage.

    Every record names the run that wrote it, so the runs a log holds are summarised apart
    (a log from before run ids is split at each start). Damaged lines (torn by a power cut,
    not UTF-8, not JSON, not a record) are listed with their line and byte offset; the
    records around them are still summarised. What the log says is printed escaped, one
    line per item (a record cannot forge a line).
    """
    from datetime import UTC, datetime

    from fencekit.audit import read_audit, summarise
    from fencekit.errors import one_line, shown_path

    shown_runs = 20  # the newest; --json lists all
    read = read_audit(log_path)
    records, damage, torn = read.records, read.damage, read.torn_last_line
    summary: dict[str, Any] = summarise(records) | {
        "records": len(records),
        "torn_last_line": torn,
        "damage": [d.as_dict() for d in damage],
    }
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return

    def say(text: str) -> None:
        click.echo(one_line(text, 300))

    def modes_and_faults(part: dict[str, Any], indent: str) -> None:
        for mode, seconds in part["time_per_mode_s"].items():
            say(f"{indent}{mode:<7} {seconds:10.2f} s")
        say(f"{indent}commands {part['commands']}, stops {part['stops']}")
        faults = ", ".join(f"{cause} x{n}" for cause, n in part["faults"].items()) or "none"
        say(f"{indent}faults: {faults}")

    runs = summary["per_run"]
    say(
        f"{shown_path(log_path)}: {summary['records']} records, {summary['runs']} run(s), "
        f"config {str(summary['config_sha256'])[:12]}"
    )
    if len(runs) > shown_runs:
        say(f"  ... {len(runs) - shown_runs} earlier run(s) (--json lists all)")
    for run in runs[-shown_runs:]:
        wall = run["started_wall"]
        started = (
            datetime.fromtimestamp(wall, UTC).strftime("%Y-%m-%d %H:%M:%SZ")
            if isinstance(wall, int | float) and abs(wall) < 1e11
            else "?"
        )
        say(
            f"  run {run['run']} (started {started}, config {str(run['config_sha256'])[:12]}, "
            f"{run['records']} records)"
        )
        modes_and_faults(run, "    ")
        say(f"    ended: {run['ended']}")
    if len(runs) > 1:
        say("  all runs:")
        modes_and_faults(summary, "    ")
    if torn:
        say("  torn last line dropped (its write did not finish)")
    say(f"  damage: {len(damage)} line(s)" if damage else "  damage: none")
    for d in damage[:20]:
        say(f"    line {d.line} (byte {d.offset}, {d.bytes} bytes): {d.problem}")
    if len(damage) > 20:
        say(f"    ... and {len(damage) - 20} more (--json lists all)")


def _add_commands() -> None:
    """Let every installed tool add its subcommands (`register_commands`)."""
    for problem in _registry().add_commands(cli):
        click.echo(f"warning: {problem}", err=True)


def main() -> None:
    _add_commands()
    cli()

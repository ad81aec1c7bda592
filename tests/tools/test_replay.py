"""`fencekit replay`: a fleet's recordings x candidate configs, on Dask or in one process.

The recordings are scenario clips (people on timed paths, ground truth for the simulated
detector), so the main tests need no shared data; one test replays clips cut from the
shared video. The clusters are real: a Dask LocalCluster of worker processes, and an
external `dask scheduler` + `dask worker` started here on 127.0.0.1.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import yaml
from click.testing import CliRunner
from conftest import shared_path
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

pytest.importorskip("distributed", reason="needs the `fleet` extra (dask[distributed])")

from fencekit_tools.replay import (
    replay_command,
    store,
)
from fencekit_tools.replay.cell import run_cell
from fencekit_tools.replay.manifest import load_manifest, manifest_from_tree

from fencekit.errors import ConfigError

BIN = Path(sys.executable).parent
BOUND_S = 60
"""Every process a test starts is waited for at most this long."""


def _walker(t0: float, x0: float, x1: float, stay: float = 2.0) -> dict[str, Any]:
    mid = (x0 + x1) / 2
    return {
        "size": [160, 440],
        "path": [[t0, x0, 420], [t0 + 2, mid, 420], [t0 + 2 + stay, mid, 420], [t0 + 5, x1, 420]],
    }


def _recordings(duration: float = 8.0) -> list[dict[str, Any]]:
    scene = {"plugin": "scenario", "fps": 10, "duration": duration}
    return [
        {"id": "walk-in-left", "source": {**scene, "people": [_walker(1.0, -80, 1360)]}},
        {"id": "walk-in-right", "source": {**scene, "people": [_walker(2.0, 1360, -80)]}},
        {
            "id": "two-people",
            "source": {**scene, "people": [_walker(0.5, -80, 900), _walker(3.0, 1360, 300, 1)]},
        },
        {"id": "empty-cell", "source": {**scene, "people": []}},
    ]


CONFIGS: list[dict[str, Any]] = [
    {"id": "paper", "detector": {"plugin": "simulated"}},
    {"id": "whole-frame", "detector": {"plugin": "simulated"}, "zoner": "whole-frame"},
    {
        "id": "missing-detector",
        "detector": {"plugin": "simulated", "miss_rate": 0.2, "seed": 3},
        "policy": {"stop_release_s": 0.0},
    },
]


def _manifest(folder: Path, duration: float = 8.0, **extra: Any) -> Path:
    tree = {"name": "fleet", "recordings": _recordings(duration), "configs": CONFIGS, **extra}
    path = folder / "fleet.yaml"
    path.write_text(yaml.safe_dump(tree, sort_keys=False))
    return path


def _replay(*args: str) -> Any:
    result = CliRunner().invoke(replay_command, [str(a) for a in args], catch_exceptions=False)
    return result


def _decisions(out: Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Every cell's lines but its timings and end: what must not depend on where it ran."""
    found = {}
    for path in sorted((out / "cells").glob("*/*.jsonl")):
        result = store.read_result(path)
        assert result is not None, f"{path} is not a complete result"
        found[(path.parent.name, path.stem)] = [
            line for line in result.lines if line["kind"] not in ("timings", "end")
        ]
    return found


def _digests(out: Path) -> dict[tuple[str, str], str]:
    return {
        (p.parent.name, p.stem): r.decisions_sha256
        for p in sorted((out / "cells").glob("*/*.jsonl"))
        if (r := store.read_result(p)) is not None
    }


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    """The reference: every cell in one process, one after another."""
    folder = tmp_path_factory.mktemp("serial")
    manifest = _manifest(folder)
    result = _replay(manifest, "--serial", "--out", folder / "out")
    assert result.exit_code == 0, result.output
    return manifest, folder / "out", result


def test_the_serial_run_records_every_cell_and_compares_the_configs(serial_run):
    _, out, _ = serial_run
    decisions = _decisions(out)
    assert len(decisions) == 12
    for (rec, cfg), lines in decisions.items():
        head, summary = lines[0], lines[-1]
        assert (head["recording"], head["config"]) == (rec, cfg)
        assert summary["status"] == "ok" and summary["frames"] == 80
        segments = [x for x in lines if x["kind"] == "segment"]
        assert sum(s["frames"] for s in segments) == 80
        assert [s["from"] for s in segments] == sorted(s["from"] for s in segments)
    people = decisions[("walk-in-left", "paper")]
    assert {"normal", "slow", "stop"} <= {x["mode"] for x in people if x["kind"] == "segment"}
    empty = decisions[("empty-cell", "whole-frame")]
    assert [x["mode"] for x in empty if x["kind"] == "segment"] == ["normal"]
    table = (out / "summary.md").read_text()
    assert "| `walk-in-left` | `whole-frame` |" in table and "frame" in table
    assert (out / "replay.png").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["cells"]) == 12 and summary["reference"] == "paper"
    differs = {(d["recording"], d["config"]): d for d in summary["differences"]}
    assert differs[("walk-in-left", "whole-frame")]["frames"] > 0
    assert differs[("empty-cell", "whole-frame")]["frames"] == 0


def test_a_two_worker_local_cluster_decides_exactly_as_the_serial_run(serial_run, tmp_path):
    manifest, serial_out, _ = serial_run
    result = _replay(manifest, "--workers", "2", "--out", tmp_path / "out", "--no-figure")
    assert result.exit_code == 0, result.output
    assert "local cluster of 2 workers" in result.output
    assert _decisions(tmp_path / "out") == _decisions(serial_out)
    pids = {
        store.read_result(p).timings["pid"]  # type: ignore[union-attr]
        for p in (tmp_path / "out" / "cells").glob("*/*.jsonl")
    }
    assert len(pids) == 2 and os.getpid() not in pids  # two worker processes shared the cells


def test_the_embedded_cluster_listens_on_loopback_only_and_serves_no_dashboard():
    psutil = pytest.importorskip("psutil")
    from fencekit_tools.replay import fleet

    with fleet.local_cluster(2) as client:
        me = psutil.Process()
        listening = [
            (p.pid, c.laddr)
            for p in (me, *me.children(recursive=True))
            for c in p.net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN
        ]
        assert listening and all(addr.ip == "127.0.0.1" for _, addr in listening), listening
        assert 8787 not in {addr.port for _, addr in listening}
        scheduler = client.cluster.scheduler
        for port in {s.getsockname()[1] for s in scheduler.http_server._sockets.values()}:
            for route in ("/status", "/health", "/metrics", "/info/main/workers.html"):
                with pytest.raises(urllib.error.HTTPError) as err:
                    urllib.request.urlopen(f"http://127.0.0.1:{port}{route}", timeout=5)
                assert err.value.code == 404
        executables = client.run(lambda: sys.executable)
        assert set(executables.values()) == {sys.executable}  # fencekit's environment


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


def test_a_replay_killed_mid_run_resumes_keeping_finished_cells(serial_run, tmp_path):
    """SIGKILL to the command and its cluster (its process group) after two cells."""
    manifest, serial_out, _ = serial_run
    out = tmp_path / "out"
    command = [str(BIN / "fencekit"), "replay", str(manifest), "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen(
        command,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        start_new_session=True,
        text=True,
    )
    try:
        deadline = time.monotonic() + BOUND_S
        assert proc.stderr is not None
        for line in proc.stderr:
            if line.startswith("[2/12]") or time.monotonic() > deadline:
                break
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=BOUND_S)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + BOUND_S
    while not _group_gone(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _group_gone(proc.pid), "a worker outlived the killed replay"
    files = sorted((out / "cells").glob("*/*.jsonl"))
    assert 2 <= len(files) < 12, "the kill came too late to test a resume"
    assert all(store.read_result(p) is not None for p in files)  # no half result by its name
    kept = {p: p.read_bytes() for p in files}
    # What a crash of another kind can leave: a torn result and a stray temporary file.
    unfinished = sorted(
        set((serial_out / "cells").glob("*/*.jsonl"))
        - set(serial_out / p.relative_to(out) for p in files)
    )
    reference = unfinished[0].read_bytes()
    victim = out / unfinished[0].relative_to(serial_out)
    victim.parent.mkdir(parents=True, exist_ok=True)
    victim.write_bytes(reference[: len(reference) // 2])
    stray = victim.with_name(f".{victim.name}{store.TMP_MARK}99999")
    stray.write_text(reference.decode())

    result = _replay(manifest, "--serial", "--out", out, "--no-figure")
    assert result.exit_code == 0, result.output
    assert f"{len(kept)} finished before, {12 - len(kept)} to run" in result.output
    for p, data in kept.items():
        assert p.read_bytes() == data, f"{p} was run again"
    assert f"{victim.parent.name} x {victim.stem}:" in result.output  # the torn file: run again
    assert not stray.exists()
    assert _decisions(out) == _decisions(serial_out)
    again = _replay(manifest, "--serial", "--out", out, "--no-figure")
    assert "12 finished before, 0 to run" in again.output


def _start(args: list[str], env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        args,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        env=env,
    )


def _end(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=BOUND_S)


def test_an_external_dask_scheduler_runs_the_same_cells_and_refuses_an_odd_worker(
    serial_run, tmp_path
):
    from distributed import Client

    manifest, serial_out, _ = serial_run
    info = tmp_path / "scheduler.json"
    loopback = ["--host", "127.0.0.1", "--no-dashboard"]
    scheduler = _start(
        [str(BIN / "dask"), "scheduler", *loopback, "--port", "0", "--scheduler-file", str(info)]
    )
    started = [scheduler]
    try:
        deadline = time.monotonic() + BOUND_S
        while not info.exists() and time.monotonic() < deadline and scheduler.poll() is None:
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = [str(BIN / "dask"), "worker", address, "--nthreads", "1", *loopback]
        started.append(_start([*worker, "--nworkers", "2"]))
        result = _replay(manifest, "--scheduler", address, "--out", tmp_path / "out", "--no-figure")
        assert result.exit_code == 0, result.output
        assert f"on {address}" in result.output
        assert _decisions(tmp_path / "out") == _decisions(serial_out)

        # A worker that sees other plugins (here: every installed one, the example's too)
        # would run other configs: the replay refuses to start, naming it.
        odd = {k: v for k, v in os.environ.items() if k != "FENCEKIT_LOAD_PLUGINS"}
        started.append(_start(worker, env=odd))
        with Client(address, timeout="20s") as client:
            client.wait_for_workers(3, timeout=BOUND_S)
        refused = _replay(manifest, "--scheduler", address, "--out", tmp_path / "odd", "--rerun")
        assert refused.exit_code == 2
        lines = [x for x in refused.output.splitlines() if x.startswith("error:")]
        assert len(lines) == 1 and "runs another environment: plugins differ" in lines[0]
        assert not (tmp_path / "odd" / "cells").exists()
    finally:
        for proc in reversed(started):
            _end(proc)


def test_a_fault_during_a_clip_is_recorded_in_its_cell(tmp_path):
    configs = [
        {
            "id": "drill",
            "detector": {"plugin": "simulated"},
            "faults": {
                "inject": [{"stage": "detector", "kind": "raise", "at_frame": 20, "frames": 5}]
            },
        }
    ]
    manifest = _manifest(tmp_path, duration=4.0, configs=configs)
    result = _replay(manifest, "--serial", "--out", tmp_path / "out", "--no-figure")
    assert result.exit_code == 0, result.output
    lines = _decisions(tmp_path / "out")[("walk-in-left", "drill")]
    faults = [x for x in lines if x["kind"] == "faults"]
    assert faults and faults[0]["from"] == 20 and "detector" in faults[0]["causes"][0]
    at_fault = [x for x in lines if x["kind"] == "segment" and x["from"] <= 20]
    assert at_fault[-1]["mode"] == "stop"
    assert lines[-1]["fault_frames"] >= 5


def test_a_cell_a_worker_cannot_run_as_checked_is_an_error_result_not_a_crash():
    task = {
        "recording": "r",
        "config": "c",
        "tree": {"source": {"plugin": "scenario", "duration": 1, "people": []}},
        "config_sha256": "0" * 64,
        "max_frames": None,
    }
    ran = run_cell(task)
    assert ran["summary"]["status"] == "error"
    assert "plugins differ" in ran["summary"]["error"] and ran["summary"]["frames"] == 0
    task["tree"] = {"source": {"plugin": "no-such-source"}}
    assert "no-such-source" in run_cell(task)["summary"]["error"]


def test_a_changed_recording_is_run_again_and_the_others_kept(tmp_path, models):
    """Clips cut from the shared video and an image folder, through the YOLOv8 detector
    (a tiny model of its shape, so no inference time is spent)."""
    import cv2

    video = shared_path("video", "one-by-one-person-detection.mp4")
    model = models()
    cap = cv2.VideoCapture(str(video))
    frames = [cap.read()[1] for _ in range(8)]
    cap.release()
    small = [cv2.resize(f, (320, 180)) for f in frames]
    clip = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 180))
    for f in small[:4]:
        writer.write(f)
    writer.release()
    stills = tmp_path / "stills"
    stills.mkdir()
    for k, f in enumerate(small[4:]):
        cv2.imwrite(str(stills / f"{k:03d}.png"), f)
    tree = {
        "name": "footage",
        "recordings": [
            {"id": "clip", "source": {"plugin": "video", "path": "clip.avi"}},
            {"id": "stills", "source": {"plugin": "images", "path": "stills", "fps": 10}},
        ],
        "configs": [
            {"id": "default", "detector": {"plugin": "yolov8-onnx", "model": str(model)}},
            {
                "id": "strict",
                "detector": {"plugin": "yolov8-onnx", "model": str(model), "tau": 0.8},
            },
        ],
    }
    manifest = tmp_path / "footage.yaml"
    manifest.write_text(yaml.safe_dump(tree))
    first = _replay(manifest, "--serial", "--no-figure")
    assert first.exit_code == 0, first.output
    out = tmp_path / "runs" / "replay-footage"
    before = {k: v for k, v in _digests(out).items()}
    assert len(before) == 4
    assert all(lines[-1]["frames"] == 4 for lines in _decisions(out).values())
    cv2.imwrite(str(stills / "003.png"), small[0])  # the folder's content changes
    second = _replay(manifest, "--serial", "--no-figure")
    assert "2 finished before, 2 to run" in second.output
    assert "stills x default:" in second.output and "clip x default:" not in second.output


# --- the manifest: every problem one line naming its YAML path, before anything runs -----

KEYS = ["name", "out", "max_frames", "time_limit_s", "reference", "recordings", "configs"]
INNER = ["id", "source", "path", "plugin", "max_frames", "detector", "zoner", "cameras", "people"]
LEAVES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["scenario", "video", "images", "simulated", "..", "/", "\0", "a" * 300]),
)
TREES = st.recursive(
    LEAVES,
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(st.one_of(st.sampled_from(INNER), st.text(max_size=6)), inner, max_size=4),
    ),
    max_leaves=12,
)
MANIFESTS = st.dictionaries(st.sampled_from(KEYS), TREES, max_size=5)
GOOD_SOURCE = {"plugin": "scenario", "duration": 1, "people": []}
SECTIONS = ["detector", "zoner", "policy", "motion", "faults", "robot", "telemetry", "safety"]
HOSTILE_SOURCES = st.one_of(
    TREES,
    st.fixed_dictionaries(
        {"plugin": st.sampled_from(["scenario", "video", "images", "camera", "stream", "x"])},
        optional={
            "path": st.one_of(st.text(max_size=8), st.sampled_from(["/", "/dev/zero", "."])),
            "people": TREES,
            "duration": LEAVES,
            "loop": st.booleans(),
            "fps": LEAVES,
        },
    ),
)
CONFIG_PATHS = st.sampled_from(["/", "/dev/zero", ".", "fleet.yaml", "\0", "missing.yaml"])
HOSTILE_CONFIGS = st.lists(
    st.dictionaries(
        st.sampled_from(["path", "cameras", "source", *SECTIONS]),
        st.one_of(TREES, CONFIG_PATHS, st.sampled_from(["simulated", "whole-frame", "sim"])),
        max_size=4,
    ),
    min_size=1,
    max_size=3,
)
HALF_GOOD = st.builds(
    lambda sources, configs: {
        "recordings": [
            {"id": "good", "source": GOOD_SOURCE},
            *({"id": f"r{i}", "source": s} for i, s in enumerate(sources)),
        ],
        "configs": [
            {"id": "good", "detector": "simulated"},
            *({"id": f"c{i}", **c} for i, c in enumerate(configs)),
        ],
    },
    st.lists(HOSTILE_SOURCES, max_size=2),
    HOSTILE_CONFIGS,
)
PATHS = ("(top level)", *KEYS)


def _one_line_each(errors: list[str], where: Path, tree: Any) -> None:
    """Each problem is one bounded line that starts with a YAML path of the manifest (a key
    it has or should have) or with the file it read."""
    from fencekit.yamlfile import key_text

    assert errors
    keys = tuple(key_text(k) for k in tree) if isinstance(tree, dict) else ()
    for line in errors:
        assert "\n" not in line and len(line) <= 600, line
        assert line.startswith((*PATHS, *keys, str(where.parent))), line


@pytest.fixture(scope="module")
def hostile_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("hostile")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=st.one_of(MANIFESTS, TREES, HALF_GOOD))
@example(tree=None)
@example(tree=[])
@example(tree={"recordings": [], "configs": []})
@example(tree={"recordings": [{"id": "a", "source": GOOD_SOURCE}], "configs": [{"id": "a"}]})
@example(
    tree={
        "recordings": [{"id": "a", "source": GOOD_SOURCE}, {"id": "A", "source": GOOD_SOURCE}],
        "configs": [{"id": "c", "detector": "simulated", "source": GOOD_SOURCE}],
    }
)
@example(
    tree={
        "recordings": [{"id": "../x", "source": {"plugin": "camera"}}],
        "configs": [{"id": "c", "path": "\0"}],
    }
)
@example(
    tree={
        "recordings": [{"id": "loop", "source": {"plugin": "scenario", "people": [], "fps": -1}}],
        "configs": [{"id": "c", "cameras": {}}, {"id": "d", "path": "missing.yaml", "zoner": 1}],
        "reference": "nope",
    }
)
@example(
    tree={
        "recordings": [{"id": "cam", "source": {"plugin": "camera", "device": 0}}],
        "configs": [{"id": "c", "detector": {"plugin": "simulated", "miss_rate": 7}}],
    }
)
@example(
    tree={
        "recordings": [{"id": "r", "source": GOOD_SOURCE}],
        "configs": [{"id": "c", "robot": 3, "telemetry": [1], "safety": "x"}],
        "out": "\0",
    }
)
@example(
    tree={
        "recordings": [{"id": "r", "source": GOOD_SOURCE}],
        "configs": [
            {"id": "c", "path": "\0"},
            {"id": "d", "path": "/dev/zero"},
            {"id": "e", "path": "."},
        ],
    }
)
@example(
    tree={
        "recordings": [
            {"id": "r", "source": GOOD_SOURCE},
            {"id": "v", "source": {"plugin": "video", "path": "x\nerror: forged"}},
        ],
        "configs": [{"id": "c", "path": "y\nerror: forged"}],
        "out": "z\n",
    }
)
def test_a_hostile_manifest_is_one_line_per_problem_never_a_traceback(registry, hostile_dir, tree):
    where = hostile_dir / "fleet.yaml"
    try:
        manifest_from_tree(tree, where, registry)
    except ConfigError as exc:
        _one_line_each(exc.errors, where, tree)


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("recordings: [\n", "FILE"),
        ("recordings: !!python/object:os.system ls\n", "recordings"),
        ("configs: []\nconfigs: []\n", "configs"),
        ("\xff\xfe", "FILE"),
        ("- a\n- b\n", "FILE"),
    ],
)
def test_a_broken_manifest_file_is_one_line_before_anything_starts(tmp_path, text, named):
    path = tmp_path / "fleet.yaml"
    path.write_bytes(text.encode("latin-1"))
    result = CliRunner().invoke(replay_command, [str(path), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    start = f"error: {path if named == 'FILE' else named}:"
    assert len(lines) == 1 and lines[0].startswith(start), result.output
    assert not (tmp_path / "out").exists()


def test_a_bad_config_stops_the_replay_before_any_cell_naming_its_path(tmp_path, registry):
    cell = tmp_path / "cell.yaml"
    cell.write_text("source: {plugin: camera}\nzoner: {plugin: vertical-three, rule: nope}\n")
    configs = [{"id": "file", "path": "cell.yaml"}, {"id": "inline", "policy": {"t_buffer_s": -1}}]
    manifest = _manifest(tmp_path, configs=configs)
    with pytest.raises(ConfigError) as exc:
        load_manifest(manifest, registry)
    assert exc.value.errors[0].startswith(f"{cell}: zoner.rule: ")
    assert exc.value.errors[1].startswith("configs.1.policy.t_buffer_s: must be >= 0")
    result = CliRunner().invoke(replay_command, [str(manifest), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and not (tmp_path / "out" / "cells").exists()


def test_one_replay_at_a_time_writes_a_result_folder(tmp_path):
    manifest = _manifest(tmp_path, duration=1.0)
    out = tmp_path / "out"
    with store.locked(out):
        result = CliRunner().invoke(replay_command, [str(manifest), "--serial", "--out", str(out)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"error: {out}: another fencekit replay is writing results here; wait for it or give "
        "--out another folder"
    ]
    assert not (out / "cells").exists()


BAG_FRAMES = 6
BAG_PERIOD_NS = 100_000_000
LAST_BAG_START_NS = (2**31 - 1) * 10**9 + 999_999_999 - (BAG_FRAMES - 1) * BAG_PERIOD_NS
"""The latest start whose last frame a ROS 2 stamp (int32 seconds) still holds."""


def _bag(path: Path, t0_ns: int) -> Path:
    """A bag of one camera topic, its first frame stamped `t0_ns` (ROS time: ns since 1970)."""
    import numpy as np
    from bag_writers import Shot, write_mcap

    rng = np.random.default_rng(0)
    shots = [
        Shot(
            t0_ns + i * BAG_PERIOD_NS,
            t0_ns + i * BAG_PERIOD_NS,
            rng.integers(0, 255, (120, 160, 3), np.uint8),
        )
        for i in range(BAG_FRAMES)
    ]
    return write_mcap(path, {"/cam/image": shots})


def _bag_manifest(folder: Path, model: str) -> Path:
    detector = {"plugin": "yolov8-onnx", "model": model}
    tree = {
        "name": "bags",
        "recordings": [{"id": "bag", "source": {"plugin": "rosbag", "path": "cell.mcap"}}],
        "configs": [
            {"id": "bands", "detector": detector},
            {"id": "whole-frame", "detector": detector, "zoner": "whole-frame"},
        ],
    }
    manifest = folder / "bags.yaml"
    manifest.write_text(yaml.safe_dump(tree))
    return manifest


def test_a_bag_is_a_recording_like_any_other_source(tmp_path, models):
    """The manifest names a source section, so the rosbag source replays a bag unchanged.
    The bag is stamped in ROS time (since 1970) and the cells drive the simulated arm,
    which keeps time from its first poll."""
    pytest.importorskip("rosbags", reason="needs the `ros` extra (the rosbag source)")
    _bag(tmp_path / "cell.mcap", 1_700_000_000_000_000_000)
    manifest = _bag_manifest(tmp_path, str(models()))
    result = _replay(manifest, "--serial", "--out", tmp_path / "out", "--no-figure")
    assert result.exit_code == 0, result.output
    decisions = _decisions(tmp_path / "out")
    assert set(decisions) == {("bag", "bands"), ("bag", "whole-frame")}
    for lines in decisions.values():
        assert lines[-1]["frames"] == BAG_FRAMES and lines[-1]["status"] == "ok"
        assert lines[-1]["zone_frames"]  # the model's person is in a zone on every frame
        assert lines[-1]["fault_frames"] == 0  # the arm polled and moved on every frame


def _shape(ran: dict[str, Any]) -> list[tuple[Any, ...]]:
    """A cell's decisions without the clip's times."""
    return [(s["from"], s["frames"], s["mode"], tuple(s["zones"])) for s in ran["segments"]]


@settings(
    max_examples=3,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(t0_ns=st.integers(1, LAST_BAG_START_NS))
@example(t0_ns=1)  # the earliest stamp (0 is a driver that stamps nothing: refused)
@example(t0_ns=1_700_000_000_000_000_000)
@example(t0_ns=1_700_000_000_033_333_333)
@example(t0_ns=LAST_BAG_START_NS)
def test_a_bag_replays_the_same_decisions_on_the_simulated_arm_whatever_its_epoch(
    tmp_path_factory, models, registry, t0_ns
):
    """Bags are stamped in Unix time; the simulated arm takes its time origin from its first
    poll, so a bag decides as the same bag stamped from 1 s does, wherever its stamps start
    (1 ns, today, the end of a ROS stamp's range; 1e12 s, past what a stamp holds, is the
    arm's own test), and no cell fails for the clock's size."""
    pytest.importorskip("rosbags", reason="needs the `ros` extra (the rosbag source)")
    folder = tmp_path_factory.mktemp("epoch")
    model = str(models())
    if model not in _FROM_ONE_SECOND:
        _FROM_ONE_SECOND[model] = _bag_cells(folder, model, registry, 10**9)
    assert _bag_cells(folder, model, registry, t0_ns) == _FROM_ONE_SECOND[model]


_FROM_ONE_SECOND: dict[str, dict[str, list[tuple[Any, ...]]]] = {}
"""The decisions of the bag stamped from 1 s, by model: the reference, made once."""


def _bag_cells(
    folder: Path, model: str, registry: Any, t0_ns: int
) -> dict[str, list[tuple[Any, ...]]]:
    """Each config's decisions (times left out) on the bag stamped from `t0_ns`, each cell
    checked to have run clean."""
    _bag(folder / "cell.mcap", t0_ns)
    shapes = {}
    for cell in load_manifest(_bag_manifest(folder, model), registry).cells():
        ran = run_cell(cell.task())
        summary = ran["summary"]
        assert summary["status"] == "ok", summary
        assert summary["frames"] == BAG_FRAMES and summary["end"] == "source ended"
        assert summary["fault_frames"] == 0, ran["faults"]
        assert ran["segments"][0]["t"] == pytest.approx(t0_ns / 1e9, abs=1e-6)
        shapes[cell.config.id] = _shape(ran)
    return shapes


def test_a_cell_over_its_time_limit_is_stopped_and_recorded_as_such(tmp_path):
    manifest = _manifest(tmp_path, duration=100_000.0, time_limit_s=0.5)
    tree = yaml.safe_load(manifest.read_text())
    tree["recordings"], tree["configs"] = tree["recordings"][:1], tree["configs"][:1]
    manifest.write_text(yaml.safe_dump(tree))
    result = _replay(manifest, "--serial", "--out", tmp_path / "out", "--no-figure")
    assert result.exit_code == 0, result.output
    summary = _decisions(tmp_path / "out")[("walk-in-left", "paper")][-1]
    assert summary["end"] == "cell time limit 0.5 s"
    assert 0 < summary["frames"] < 1_000_000


def test_progress_on_a_terminal_gives_counts_and_an_eta():
    import io

    from fencekit_tools.replay.fleet import Progress

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    plain, terminal = io.StringIO(), Terminal()
    for stream in (plain, terminal):
        progress = Progress(total=4, skipped=1, stream=stream)
        progress.line("a x b: 10 frames")
        progress.line("a x c: error", failed=True)
    assert plain.getvalue().splitlines() == ["[2/4] a x b: 10 frames", "[3/4] a x c: error"]
    first, second = terminal.getvalue().splitlines()
    assert first.startswith("[2/4] a x b: 10 frames  (1 run, 1 kept, 2 to go, ETA ")
    assert second.startswith("[3/4] a x c: error  (2 run, 1 kept, 1 to go, 1 failed, ETA ")

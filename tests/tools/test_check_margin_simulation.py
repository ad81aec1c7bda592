"""The accuracy report's simulated `check_margin` (bench.runtimes --accuracy) decides as the
detector's real check does: it is what tells a user which margin their footage needs."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from conftest import shared_path
from fencekit_tools.bench import runtimes
from fencekit_tools.bench.runtimes import FLOOR, REFERENCE, simulated_check
from hypothesis import example, given
from hypothesis import strategies as st

TAU = 0.65


def boxes(scores: list[float]) -> list[list[float]]:
    return [[10.0 * i, 0.0, 10.0 * i + 8.0, 20.0, s] for i, s in enumerate(scores)]


score = st.floats(FLOOR, 1.0, exclude_min=True)
frame = st.lists(score, max_size=3)
footage = st.lists(st.tuples(frame, frame), min_size=1, max_size=12)
margin = st.sampled_from([0.0, *runtimes.MARGINS])


def run(pairs: list[tuple[list[float], list[float]]], m: float) -> dict[str, int]:
    ref = [boxes(r) for r, _ in pairs]
    got = [boxes(g) for _, g in pairs]
    return simulated_check(ref, got, TAU, m)


@given(footage, margin)
@example([([TAU + 0.1], [TAU + 0.1])], 0.1)
def test_a_setting_that_equals_the_reference_never_errs(pairs, m):
    same = [(r, r) for r, _ in pairs]
    result = run(same, m)
    assert result["lost"] == result["extra"] == 0


@given(footage, margin, margin)
def test_a_wider_margin_reruns_more_frames_and_never_errs_more(pairs, a, b):
    narrow, wide = run(pairs, min(a, b)), run(pairs, max(a, b))
    assert wide["rerun"] >= narrow["rerun"]
    assert wide["lost"] + wide["extra"] <= narrow["lost"] + narrow["extra"]


@given(footage)
def test_with_no_margin_nothing_is_rerun_and_every_difference_counts(pairs):
    result = run(pairs, 0.0)
    found = [any(s > TAU for s in r) for r, _ in pairs]
    decided = [any(s > TAU for s in g) for _, g in pairs]
    assert result["rerun"] == 0
    assert result["lost"] == sum(f and not d for f, d in zip(found, decided, strict=True))
    assert result["extra"] == sum(d and not f for f, d in zip(found, decided, strict=True))


def test_the_margin_edges_are_the_detectors():
    """The detector keeps a score > tau - m and trusts only scores > tau + m: a score of
    exactly tau + m is re-run, one of exactly tau - m is not kept, so not re-run."""
    low, high = TAU - 0.1, TAU + 0.1
    assert run([([], [high])], 0.1) == {"frames": 1, "lost": 0, "extra": 0, "rerun": 1}
    assert run([([], [low])], 0.1) == {"frames": 1, "lost": 0, "extra": 0, "rerun": 0}
    assert run([([high], [high + 1e-6])], 0.1)["rerun"] == 0


def test_a_margin_below_the_recorded_floor_is_refused():
    with pytest.raises(ValueError, match="below the recorded floor"):
        simulated_check([[]], [[]], 0.5, 0.5 - FLOOR + 0.01)


def test_only_settings_a_check_accepts_are_simulated():
    names = {s.name for s in runtimes.SETTINGS if runtimes.checkable(s)}
    assert "openvino f32 384x640" in names and "openvino bf16" in names
    assert REFERENCE not in names and "openvino f32" not in names
    assert "openvino int8 f32" not in names  # its check would not be against the float graph
    assert "openvino f32 384x640 + 640x640 check" not in names


def test_input_sizes_are_parsed_as_the_detector_takes_them():
    assert runtimes.parse_input_size("352x608") == (352, 608)
    rect, own = runtimes.openvino_f32_at([(384, 640), runtimes.OWN_SIZE])
    assert rect.name == "openvino f32 384x640" and own.name == "openvino f32"
    assert {rect, own} <= set(runtimes.SETTINGS)  # the same settings, so each is recorded once
    for bad in ("352", "352x600", "0x640", "ax640"):
        with pytest.raises(argparse.ArgumentTypeError, match=bad):
            runtimes.parse_input_size(bad)


def test_the_report_gives_each_margin_its_errors_and_reruns():
    pairs = [([0.7], [0.62]), ([0.9], [0.9]), ([], [0.3])]
    raw = {
        "clip": {
            REFERENCE: [boxes(r) for r, _ in pairs],
            "openvino f32 384x640": [boxes(g) for _, g in pairs],
        }
    }
    settings = tuple(s for s in runtimes.SETTINGS if s.name in raw["clip"])
    result = runtimes.margins(raw, settings)
    assert result["openvino f32 384x640"]["0.65"]["0.05"] == {
        "frames": 3,
        "lost": 0,
        "extra": 0,
        "rerun": 1,
    }
    text = "\n".join(runtimes.margins_markdown(result))
    assert "| openvino f32 384x640 | 0.05 | 0 / 0, re-run 1 (33.3%) | " in text


WINDOWS = ((224, 8), (500, 12), (1234, 4))
"""(start, count) of office-clip frames: 224-231 hold the one frame 384x640 alone decides
otherwise than the reference at 0.65 (228); the others frames the check re-runs, near both
edges of (0.55, 0.75]: 1235 at 0.738, 1236 at 0.579, 503 and 507 at 0.585."""


def test_on_shared_frames_the_simulation_is_the_real_check():
    """Real runs on shared frames near tau: the recorded 384x640 boxes, simulated with the
    real check's margin, re-run the same frames and decide as the checked detector did."""
    pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    shared = shared_path("models", "yolov8n_f32.onnx").parents[1]
    shared_path("video", "one-by-one-person-detection.mp4")
    plain = next(s for s in runtimes.SETTINGS if s.name == "openvino f32 384x640")
    checked = next(s for s in runtimes.SETTINGS if s.name == f"{plain.name} + 640x640 check")
    dets = runtimes.build((runtimes.SETTINGS[0], plain), shared, tau=FLOOR)
    (real,) = runtimes.build((checked,), shared, tau=TAU).values()
    recorded: dict[str, list[list[list[float]]]] = {name: [] for name in dets}
    decided = []
    for start, count in WINDOWS:
        for px in runtimes.read_frames(shared, count, start=start):
            for name, det in dets.items():
                recorded[name].append(runtimes.people(det, det.preprocess(px), px))
            found = runtimes.people(real, real.preprocess(px), px)
            decided.append(any(b[4] > TAU for b in found))
    ref, own = recorded[REFERENCE], recorded[plain.name]
    assert simulated_check(ref, own, TAU, 0.0)["lost"] == 1  # the check has work to do
    sim = simulated_check(ref, own, TAU, checked.check_margin)
    assert sim["rerun"] == real.checked_frames >= 7
    found = [any(b[4] > TAU for b in f) for f in ref]
    assert sim["lost"] + sim["extra"] == sum(f != d for f, d in zip(found, decided, strict=True))


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--input-size", "352x608"], "--input-size: only with --accuracy"),
        (["--settings", "openvino f32"], "--settings: only with --accuracy"),
        (["--accuracy", "--rounds", "3"], "--rounds: for the speed run, not --accuracy"),
        (
            ["--accuracy", "--frames", "9", "--accurate-from", "a.json"],
            "--accurate-from, --frames: for the speed run, not --accuracy",
        ),
        (["--rounds", "0"], "'0': expected a whole number >= 1"),
    ],
)
def test_an_option_the_mode_would_ignore_is_one_line(capsys, argv, says):
    with pytest.raises(SystemExit) as exc:
        runtimes.main(argv)
    assert exc.value.code == 2
    assert says in capsys.readouterr().err


def test_the_report_runs_on_your_own_footage_with_only_the_float_model(tmp_path, capsys):
    """`--shared DIR` with your own images and only yolov8n_f32.onnx: every size you name gets
    its margins, and nothing asks for the int8 model or a video folder."""
    pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    model = shared_path("models", "yolov8n_f32.onnx")
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / model.name).symlink_to(model)
    (tmp_path / "images").mkdir()
    for name in ("bus.jpg", "zidane.jpg"):
        (tmp_path / "images" / name).symlink_to(shared_path("images", name))
    out = tmp_path / "accuracy.json"
    argv = ["--shared", str(tmp_path), "--accuracy", "--json", str(out)]
    runtimes.main([*argv, "--settings", "openvino f32 384x640", "--input-size", "288x512"])
    text = capsys.readouterr().out
    for size in ("384x640", "288x512"):
        assert f"| openvino f32 {size} | 0.1 | " in text
    (clip,) = json.loads(out.read_text())["accuracy"]["table"]["0.65"]
    assert clip == "images/ (2 photos and frames)"


def test_footage_with_no_readable_frame_is_one_line(tmp_path, capsys):
    """A folder whose only clip cannot be read: that clip is left out and said so, and with
    nothing left the report ends in one line instead of a table of nothing."""
    pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    model = shared_path("models", "yolov8n_f32.onnx")
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / model.name).symlink_to(model)
    (tmp_path / "video").mkdir()
    (tmp_path / "video" / "torn.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42 torn by a crash")
    argv = ["--shared", str(tmp_path), "--accuracy", "--settings", "openvino f32 384x640"]
    with pytest.raises(SystemExit, match=r"--accuracy: no frames in .*video"):
        runtimes.main(argv)
    assert "torn.mp4: no frame could be read; left out" in capsys.readouterr().err


def test_the_lower_edge_is_compared_in_float32_as_the_detector_decodes():
    """The detector keeps a float32 score > float32(tau - m): a score of exactly that float32
    (0.550000011920929 as a float) is not kept, so not re-run."""
    edge = float(np.float32(TAU - 0.1))
    assert edge > TAU - 0.1  # in float64 it would count
    assert run([([], [edge])], 0.1)["rerun"] == 0
    assert run([([], [float(np.nextafter(np.float32(edge), np.float32(1)))])], 0.1)["rerun"] == 1


def test_margins_below_the_floor_are_left_out_not_raised(monkeypatch):
    monkeypatch.setattr(runtimes, "MARGINS", (0.1, 0.3))
    raw = {"clip": {REFERENCE: [boxes([0.7])], "openvino f32 384x640": [boxes([0.7])]}}
    settings = tuple(s for s in runtimes.SETTINGS if s.name in raw["clip"])
    result = runtimes.margins(raw, settings)
    (by_tau,) = result.values()
    assert list(by_tau["0.65"]) == ["0.1", "0.3"] and list(by_tau["0.5"]) == ["0.1"]
    (row,) = [r for r in runtimes.margins_markdown(result) if "| 0.3 |" in r]
    assert row.endswith(" | —|") or row.endswith("| — |")


def test_a_valid_command_passes_the_option_checks(tmp_path):
    """Past the checks, a missing model is the first thing said: no option was refused."""
    for argv in (
        ["--accuracy", "--settings", "openvino f32", "--input-size", "352x608"],
        ["--rounds", "3", "--frames", "10", "--accurate-from", "a.json"],
    ):
        with pytest.raises(SystemExit, match=r"needs .*models"):
            runtimes.main(["--shared", str(tmp_path), *argv])


def test_the_models_own_size_is_not_simulated():
    f32 = next(s for s in runtimes.SETTINGS if s.name == "openvino f32")
    sized = runtimes.replace(f32, input_size=runtimes.OWN_SIZE)
    assert sized.name == "openvino f32" and not runtimes.checkable(sized)  # refused there


def test_footage_with_no_person_reports_no_box_iou():
    empty = runtimes.compare({REFERENCE: [[]], "x": [[]]}, "x", TAU)
    text = runtimes.accuracy_markdown({"table": {"0.65": {"clip": {REFERENCE: empty}}}})
    assert "| onnxruntime f32 | 0.0% — 100.0%, 0 / 0 | nan / nan |" in text

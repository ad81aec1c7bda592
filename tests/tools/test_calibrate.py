"""`fencekit calibrate`: four marked floor points in, the zoner's YAML out; bad points, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from fencekit_plugins.zoners.separation import SeparationZoner, solve_homography

from fencekit.cli import _add_commands, cli
from fencekit.config import parse_config
from fencekit.types import Detection, Mode

PIXELS = [[368.0, 468.4], [912.0, 468.4], [818.5, 252.7], [461.5, 252.7]]
FLOOR = [[-1.5, -1.0], [1.5, -1.0], [1.5, 2.0], [-1.5, 2.0]]


def pairs(pixels=PIXELS, floor=FLOOR) -> list[str]:
    args = []
    for (u, v), (x, y) in zip(pixels, floor, strict=True):
        args += ["--pair", f"{u},{v},{x},{y}"]
    return args


def run(*args: str):
    _add_commands()  # what `fencekit` does at start: every tool's register_commands
    return CliRunner().invoke(cli, ["calibrate", *args])


def test_good_pairs_print_the_homography_and_a_snippet_that_validates(registry):
    result = run(*pairs())
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert "# reprojection error:" in out and "# homography, image pixels -> floor metres" in out
    snippet = yaml.safe_load(out)  # the whole output is YAML: the report is comments
    assert set(snippet) == {"calibration", "homography"}
    assert snippet["calibration"] == {"pixels": PIXELS, "floor_m": FLOOR}
    zoner = {
        "plugin": "separation",
        **snippet,
        "robot": {"base_m": [0, 0], "reach_m": 0.9},
        "v_max_m_s": 1.0,
    }
    config = parse_config(
        {"source": {"plugin": "scenario", "people": [], "duration": 1}, "zoner": zoner}, registry
    )
    z = config.stages["zoner"].build()
    assert isinstance(z, SeparationZoner)
    assert np.asarray(snippet["homography"]) == pytest.approx(
        solve_homography(PIXELS, FLOOR).matrix, rel=1e-12, abs=1e-15
    )
    # the floor point at pixel 1's spot is floor point 1 (metres), through the printed matrix
    x, y, _ = z.map.to_floor(*PIXELS[0])
    assert (x, y) == pytest.approx(tuple(FLOOR[0]), abs=1e-9)
    person = Detection(610, 300, 670, 375.14, 0.9)  # feet at (0, 0), on the base
    assert [h.level for h in z.zones([person], 1280, 720)] == [Mode.STOP]


def test_a_file_and_an_image_size_give_the_same_snippet_with_the_size(tmp_path: Path):
    points = tmp_path / "points.yaml"
    points.write_text(yaml.safe_dump({"pixels": PIXELS, "floor_m": FLOOR}))
    from_file = run("--file", str(points), "--image-size", "1280x720")
    from_pairs = run(*pairs(), "--image-size", "1280x720")
    assert from_file.exit_code == 0 and from_file.stdout == from_pairs.stdout
    assert yaml.safe_load(from_file.stdout)["calibration"]["image_size"] == [1280, 720]
    again = tmp_path / "again.yaml"  # the printed snippet is itself a valid --file
    again.write_text(from_file.stdout)
    assert run("--file", str(again)).stdout == from_file.stdout


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (
            pairs(pixels=[PIXELS[0], PIXELS[1], PIXELS[2], [640.0, 468.4]]),
            "error: calibration.pixels: points 1, 2, 4 are collinear",
        ),
        (
            pairs(floor=[[-x, y] for x, y in FLOOR]),
            "error: calibration: the floor points run the same way round as the pixels, a "
            "mirrored mapping",
        ),
        (
            pairs(floor=[FLOOR[0], FLOOR[2], FLOOR[1], FLOOR[3]]),
            "error: calibration.floor_m: points 1-4 do not form a convex quadrilateral",
        ),
        (pairs()[:6], "error: give exactly four --pair options, got 3"),
        (["--pair", "1,2,3", *pairs()[2:]], "error: --pair '1,2,3': expected four finite"),
        (["--pair", "1,2,nan,4", *pairs()[2:]], "error: --pair '1,2,nan,4': expected four"),
        ([*pairs(), "--image-size", "1280"], "error: --image-size '1280': expected WIDTHxHEIGHT"),
        ([], "error: give the four points as --pair u,v,x,y (four times) or --file"),
    ],
    ids=["collinear", "mirrored", "crossed", "three", "short", "nan", "size", "nothing"],
)
def test_bad_input_gives_one_line_and_exit_2(args, line):
    result = run(*args)
    assert result.exit_code == 2
    assert result.stdout == ""
    (only,) = result.stderr.splitlines()
    assert only.startswith(line), only


def test_help_is_the_manual():
    result = run("--help")
    assert result.exit_code == 0
    text = " ".join(result.output.split())
    for words in ("--pair U,V,X,Y", "--file", "--image-size", "z up", "exit code 2", "SSM.md"):
        assert words in text


def test_the_installed_command_is_wired_through_its_entry_point():
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "calibrate", *pairs()[:2]],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: give exactly four --pair options, got 1"

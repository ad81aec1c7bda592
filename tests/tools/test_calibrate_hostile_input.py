"""`fencekit calibrate` given what a hand or a file can hold: numbers past the float range,
nan, inf, words, 9,999 digits, YAML of any shape, image sizes that are no size. It answers
exit 0 and the zoner's YAML, or exit 2 and `error:` lines of bounded length; never a
traceback.
"""

from __future__ import annotations

import math
from typing import Any

from click.testing import CliRunner
from hostile_values import FLOOR, PIXELS_OF_FLOOR, scaled
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.sampled_from(["1e200", "1e308", "nan", "inf", "-0", "1e-320", "x", "", "7" * 9999]),
        min_size=4,
        max_size=4,
    )
)
@example(["1e200", "1e200", "1e200", "1e200"])  # broke: a traceback, exit 1
@example(["7" * 9999, "1", "1", "1"])  # broke: a 10,000-character error line
def test_fencekit_calibrate_with_hostile_numbers_is_one_line_and_exit_2(
    scales: list[str],
) -> None:
    """`fencekit calibrate --pair` with numbers a hand can type: exit 2 and one `error:`
    line, or exit 0 and YAML, never a traceback."""
    from fencekit.cli import _add_commands, cli

    pairs = []
    for (u, v), (x, y), k in zip(PIXELS_OF_FLOOR, FLOOR, scales, strict=True):
        pairs += ["--pair", f"{_times(u, k)},{_times(v, k)},{x},{y}"]
    _add_commands()  # what `fencekit` does at start
    result = CliRunner().invoke(cli, ["calibrate", *pairs])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    if result.exit_code == 0:
        assert "homography:" in result.output
    else:
        assert result.exit_code == 2, result.output
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert len(errors) >= 1 and "Traceback" not in result.output, result.output
        assert all(len(line) <= 420 for line in errors), result.output


def _times(value: float, k: str) -> str:
    """`value` times `k` written as text; `k` itself when it is no finite number (a word,
    nan, 9,999 digits)."""
    try:
        factor = float(k)
    except ValueError:
        return k
    return repr(value * factor) if math.isfinite(factor) else k


HOSTILE_YAML = st.recursive(
    st.sampled_from([None, True, 0, -1, 10**400, 1.5, math.nan, math.inf, "", "x" * 10_000])
    | st.sampled_from(["pixels", "floor_m", "image_size", "calibration"]),
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(
            st.sampled_from(["pixels", "floor_m", "image_size", "calibration", "homography", "ü"]),
            inner,
            max_size=4,
        )
    ),
    max_leaves=12,
)


def _dump(value: Any) -> str:
    import yaml

    return yaml.safe_dump(value, allow_unicode=True)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    HOSTILE_YAML,
    st.one_of(
        st.none(),
        st.sampled_from(["1280x720", "0x0", "-5x5", "1x2x3", "x", "", "١٢٨٠x٧٢٠", "9" * 5000]),
    ),
)
@example({}, "9" * 5000)  # broke: the error line echoed all 5000 characters
@example({"calibration": {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}}, "65537x1")
@example({"pixels": PIXELS_OF_FLOOR, "floor_m": scaled(FLOOR, 1e200)}, None)
def test_fencekit_calibrate_file_with_anything_in_it_is_yaml_out_or_one_line_and_exit_2(
    tmp_path_factory: Any, data: Any, image_size: str | None
) -> None:
    from fencekit.cli import _add_commands, cli

    path = tmp_path_factory.mktemp("cal") / "points.yaml"
    path.write_text(_dump(data), encoding="utf-8")
    args = ["calibrate", "--file", str(path)]
    if image_size is not None:
        args += ["--image-size", image_size]
    _add_commands()
    result = CliRunner().invoke(cli, args)
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert errors and all(len(line) <= 420 for line in errors), result.output

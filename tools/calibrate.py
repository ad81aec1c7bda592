"""`fencekit calibrate`: the floor homography of the `separation` zoner from four marked points.

The pairs are validated by the zoner's own settings model (fencekit_plugins.zoners.separation
.Calibration), so a set the command accepts is a set the zoner accepts, and the other way round.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import click

from fencekit import hookimpl
from fencekit.contracts import show
from fencekit.errors import ConfigError, FencekitError, user_errors


def _pair(text: str) -> tuple[float, float, float, float]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise FencekitError(f"--pair {show(text, 60)}: expected four finite numbers u,v,x,y")
    return values


def _size(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        width, height = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise FencekitError(
            f"--image-size {show(text, 60)}: expected WIDTHxHEIGHT, e.g. 1280x720"
        ) from None
    return [width, height]


def _from_file(path: str) -> dict[str, Any]:
    from fencekit.yamlfile import read_yaml_file

    data = read_yaml_file(Path(path))
    if isinstance(data, dict) and isinstance(data.get("calibration"), dict):
        data = data["calibration"]  # a snippet this command printed, or a zoner section
    if not isinstance(data, dict):
        raise FencekitError(f"{path}: expected a mapping with `pixels` and `floor_m`")
    return data


def calibrate(
    pairs: tuple[str, ...], file: str | None, image_size: str | None
) -> tuple[dict[str, Any], list[str]]:
    """The snippet (`calibration` and `homography`) and the report lines, or a FencekitError."""
    from fencekit_plugins.zoners.separation import Calibration
    from pydantic import ValidationError

    from fencekit.config import format_errors

    if bool(pairs) == (file is not None):
        raise FencekitError("give the four points as --pair u,v,x,y (four times) or --file")
    if file is not None:
        data = _from_file(file)
        if image_size is not None:
            data = {**data, "image_size": _size(image_size)}
    else:
        if len(pairs) != 4:
            raise FencekitError(f"give exactly four --pair options, got {len(pairs)}")
        values = [_pair(p) for p in pairs]
        data = {"pixels": [list(v[:2]) for v in values], "floor_m": [list(v[2:]) for v in values]}
        if image_size is not None:
            data["image_size"] = _size(image_size)
    try:
        calibration = Calibration.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_errors(exc, ("calibration",))) from None
    solved = calibration.homography()
    snippet: dict[str, Any] = {"calibration": calibration.model_dump(mode="json")}
    if snippet["calibration"]["image_size"] is None:
        del snippet["calibration"]["image_size"]
    snippet["homography"] = [[float(c) for c in row] for row in solved.matrix]
    report = [
        "homography, image pixels -> floor metres (w > 0 on the floor):",
        *(f"  [{', '.join(f'{c: .9e}' for c in row)}]" for row in solved.matrix),
        f"reprojection error: {solved.reprojection_m:.2e} m on the floor, "
        f"{solved.reprojection_px:.2e} px in the image",
        f"condition number (normalised points): {solved.condition:.3g}",
    ]
    return snippet, report


def snippet_text(snippet: dict[str, Any]) -> list[str]:
    """YAML lines, every list in flow style and every float at full precision."""
    cal = snippet["calibration"]
    lines = ["calibration:"]
    lines += [
        f"  {key}: {json.dumps(cal[key])}"
        for key in ("pixels", "floor_m", "image_size")
        if key in cal
    ]
    lines.append("homography:")
    lines += [f"  - {json.dumps(row)}" for row in snippet["homography"]]
    return lines


def calibrate_command() -> click.Command:
    @click.command("calibrate")
    @click.option(
        "--pair",
        "pairs",
        multiple=True,
        metavar="U,V,X,Y",
        help="A marked floor point: pixel u,v and floor x,y in metres. Four times, in order "
        "around the quadrilateral.",
    )
    @click.option(
        "--file",
        type=click.Path(dir_okay=False, exists=True),
        help="A YAML file with `pixels` and `floor_m` (and `image_size`), or a `calibration:` "
        "mapping holding them.",
    )
    @click.option(
        "--image-size",
        metavar="WxH",
        help="The size of the image the pixels were marked in (e.g. 1280x720): frames of "
        "another size are rescaled, or STOP if their aspect differs.",
    )
    def calibrate_cli(pairs: tuple[str, ...], file: str | None, image_size: str | None) -> None:
        """The floor homography for the `separation` zoner, from four marked floor points.

        Mark four points on the floor that the camera sees (tape crosses, the corners of a
        mat: spread out, no three in a line), read their pixels in a frame from the camera,
        and measure them in metres in the robot's base frame (right-handed, z up). Give them
        in order around their quadrilateral:

        \b
          fencekit calibrate --pair 368,468.4,-1.5,-1 --pair 912,468.4,1.5,-1 \\
                             --pair 818.5,252.7,1.5,2 --pair 461.5,252.7,-1.5,2

        The points are checked exactly as the zoner checks them (four finite pairs, no three
        collinear, a convex quadrilateral in both, not mirrored, on one side of the horizon,
        reprojection error and condition). Prints the homography, its reprojection error and
        the YAML to paste under `zoner:` (beside `plugin: separation`, `robot:` and
        `v_max_m_s:`); the whole output is valid YAML. A bad point gives one line naming it
        and exit code 2. See docs/SSM.md.
        """
        snippet, report = user_errors(calibrate)(pairs, file, image_size)
        for line in report:
            click.echo(f"# {line}")
        click.echo("# paste under zoner: (with plugin: separation, robot: and v_max_m_s:)")
        for line in snippet_text(snippet):
            click.echo(line)

    return calibrate_cli


@hookimpl
def register_commands(cli: click.Group) -> None:
    cli.add_command(calibrate_command())

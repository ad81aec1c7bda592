"""The productivity frontier (`fencekit experiment --frontier`) and the method on it.

The experiment's promises are checked on a small grid (the docs command runs the full one):
no point with CAR below 100 % on any scene is called safe, OE on the paper's scene never
exceeds its bound 60 / (60 + 10), the front is exactly the undominated points, and the
graded method keeps CAR 100 % with no reaction budget while reaching OE >= 75 %. The graded
policy's bound on the arm's speed is checked against the real sim arm, controller and
`direct` optimizer in closed loop.
"""

from __future__ import annotations

import bisect
import json
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from click.testing import CliRunner
from fencekit_plugins.policies.graded import GradedPolicy, GradedPolicySettings
from fencekit_plugins.robots.sim import SimArm, SimArmSettings
from fencekit_plugins.zoners.approach import ApproachSettings, ApproachZoner
from fencekit_tools.experiment import experiment_command
from fencekit_tools.experiment.frontier import MARK_END, MARK_START, check_invariants, pareto
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from fencekit.config import MotionConfig
from fencekit.controller import MotionController
from fencekit.testing import build_plugin, check_policy, check_zoner, plugin_factory
from fencekit.types import Detection, Mode, ZoneHit

ROOT = Path(__file__).resolve().parents[2]
FRONTIER = ROOT / "examples" / "frontier.yaml"
W, H = 1280, 720
ZONER = {"px_per_m": 250, "v_human_m_s": 2.0, "reaction_time_s": 0.0373, "stopping_time_s": 0.1964}
POLICY = {"stopping_time_s": 0.1964, "blend_s": 1.0, "settle_s": 0.1}
CRUISE = (math.pi / 2) / (5 * 0.8)
"""The sim arm's cruise speed on a d_normal leg (rad/s): speed fraction 1."""


# --------------------------------------------------------------------------- the plugins
@pytest.mark.parametrize("step", [0.06, 0.0], ids=["rounded", "unrounded"])
def test_approach_zoner_keeps_the_zoner_rules(step: float) -> None:
    check_zoner(
        plugin_factory("zoner", "approach", {**ZONER, "speed_step": step}),
        covers_frame=False,
        monotone_toward=(0.5, None),
    )


@pytest.mark.parametrize("options", [{}, {"stop_release_s": 0.5, "limit_hold_s": 1.0}])
def test_graded_policy_keeps_the_policy_rules(options: dict[str, float]) -> None:
    check_policy(plugin_factory("policy", "graded", {**POLICY, **options}))


@given(gap=st.floats(0.0, 400.0), step=st.sampled_from([0.0, 0.06]))
@example(gap=0.0, step=0.06)
@example(gap=ApproachZoner(ApproachSettings(**ZONER)).full_px, step=0.06)
def test_the_limit_lets_a_stop_at_the_next_frame_end_before_contact(gap: float, step: float):
    """Allowed speed s at a gap: reaction + s x stop time <= the time a person at v_human needs."""
    zoner = ApproachZoner(ApproachSettings(**ZONER, speed_step=step))
    left = W / 4
    det = Detection(left - gap - 160, 200, left - gap, 640, 0.9)
    hits = zoner.zones([det], W, H)
    time_to_contact = gap / (2.0 * 250)
    if not hits:
        assert time_to_contact + 1e-9 >= 0.0373 + 0.1964
        return
    (hit,) = hits
    if hit.level == Mode.STOP:
        assert gap < zoner.stop_px + 1e-9 or hit.zone == "critical"
    else:
        assert 0.46 <= hit.speed < 1.0
        assert 0.0373 + hit.speed * 0.1964 <= time_to_contact + 1e-9


def test_a_box_touching_the_band_is_critical() -> None:
    zoner = ApproachZoner(ApproachSettings(**ZONER))
    det = Detection(160, 200, 320, 640, 0.9)  # right edge on the band's left edge
    assert [(h.zone, h.level) for h in zoner.zones([det], W, H)] == [("critical", Mode.STOP)]


def test_speed_steps_the_controller_would_not_reissue_are_refused() -> None:
    from fencekit.config import ConfigError, parse_config
    from fencekit.registry import load_registry

    tree = {
        "source": {"plugin": "scenario", "duration": 1.0, "people": []},
        "zoner": {"plugin": "approach", "speed_step": 0.03},
        "policy": {"plugin": "graded", "speed_step": 0.04},
    }
    with pytest.raises(ConfigError) as err:
        parse_config(tree, load_registry())
    text = "\n".join(err.value.errors)
    assert "zoner" in text and "speed_step must be 0 or > 0.05, got 0.03" in text
    assert "policy.speed_step: must be 0 or > 0.05, got 0.04" in text


class GradedArmLoop(RuleBasedStateMachine):
    """The graded policy, the controller, `direct` and the sim arm in closed loop at 30 fps:
    whatever the limits, the arm is never faster than the policy's bound on it."""

    def __init__(self) -> None:
        super().__init__()
        self.policy = GradedPolicy(GradedPolicySettings(**POLICY, speed_step=0.0))
        self.solver = build_plugin("optimizer", "direct", {})
        self.arm: SimArm | None = None
        self.controller: MotionController | None = None
        self.now = 0.0
        self.frame = 0
        self.checked = 0
        self.bounds: list[tuple[float, float, float, float]] = []
        """(decision time, level, high, high_until): the policy's bound from that frame on."""

    def _start(self, reissue: str, update: str) -> None:
        self.arm = SimArm(SimArmSettings(reissue=reissue))  # type: ignore[arg-type]
        self.arm.connect()
        motion = MotionConfig(d_slow=5, d_prev_update=update)  # type: ignore[arg-type]
        self.controller = MotionController(self.solver, motion)

    @rule(
        reissue=st.sampled_from(["full", "scaled"]),
        update=st.sampled_from(["per_frame", "per_move"]),
    )
    def begin(self, reissue: str, update: str) -> None:
        if self.arm is None:
            self._start(reissue, update)

    @rule(
        frames=st.integers(1, 90),
        limit=st.one_of(st.none(), st.just(0.0), st.floats(0.46, 1.0)),
    )
    def frames_with(self, frames: int, limit: float | None) -> None:
        if self.arm is None:
            self._start("full", "per_frame")
        assert self.arm is not None and self.controller is not None
        det = Detection(0, 200, 100, 640, 0.9)
        if limit is None:
            hits: list[ZoneHit] = []
        elif limit == 0.0:
            hits = [ZoneHit(det, "stop", Mode.STOP, 0.46)]
        else:
            hits = [ZoneHit(det, "limit", Mode.NORMAL, limit)]
        for _ in range(frames):
            state = self.arm.poll(self.now)
            decision = self.policy.decide(hits, self.now, None)
            command = self.controller.step(decision, state, self.frame, self.now)
            if command is not None:
                self.arm.execute(command)
            p = self.policy
            self.bounds.append((self.now, p._level, p._high, p._high_until))
            self.frame += 1
            self.now = self.frame / 30
        self.arm.poll(self.now)
        self._check()

    def _check(self) -> None:
        """Every control tick since the last check, against the bound of the decision before."""
        assert self.arm is not None
        trace = self.arm.trace()
        starts = [b[0] for b in self.bounds]
        for k in range(self.checked, trace.t.size):
            tick = float(trace.t[k])
            i = bisect.bisect_right(starts, tick) - 1
            if i < 0:
                continue
            _, level, high, until = self.bounds[i]
            bound = max(level, high) if tick < until else level
            assert trace.speed[k] <= bound * CRUISE + 1e-6, (
                f"arm at {trace.speed[k]:.4f} rad/s at t={tick:.3f}, bound {bound:.3f}"
            )
        self.checked = trace.t.size

    @invariant()
    def decided_moves_respect_the_limit(self) -> None:
        assert self.policy.bound(self.now) >= 0.0


TestGradedArmLoop = GradedArmLoop.TestCase
TestGradedArmLoop.settings = settings(max_examples=15, stateful_step_count=10, deadline=None)


# --------------------------------------------------------------------------- the front
def _row(ident: str, oe: float, car: float) -> dict[str, Any]:
    return {"id": ident, "paper": {"oe": oe}, "car_all": car}


@given(st.lists(st.tuples(st.floats(0, 1), st.sampled_from([0.0, 0.5, 0.9, 1.0])), max_size=12))
def test_the_front_is_exactly_the_undominated_points(scores: list[tuple[float, float]]) -> None:
    rows = [_row(f"p{i}", oe, car) for i, (oe, car) in enumerate(scores)]
    front = set(pareto(rows))
    for r in rows:
        beaten = any(
            o["paper"]["oe"] >= r["paper"]["oe"]
            and o["car_all"] >= r["car_all"]
            and (o["paper"]["oe"] > r["paper"]["oe"] or o["car_all"] > r["car_all"])
            for o in rows
        )
        assert (r["id"] in front) == (not beaten)


def _small_grid(tmp_path: Path) -> Path:
    """examples/frontier.yaml cut down: zone and graded, both arms, every scene kind once."""
    data = yaml.safe_load(FRONTIER.read_text())
    data["scenario"] = str(FRONTIER.parent / data["scenario"])
    fr = data["frontier"]
    data["methods"] = [m for m in data["methods"] if m["id"] in ("zone", "graded")]
    fr["axes"] = {"arm": fr["axes"]["arm"]}
    fr["scene_overrides"]["sweep"].pop("separation")
    fr["runs"] = 1
    data["monte_carlo"]["duration_s"] = 40  # one short random scene
    fr["sweep"] = {**fr["sweep"], "speeds_m_s": [1.6], "latencies_ms": [100], "miss_rates": [0.0]}
    doc = tmp_path / "doc.md"
    doc.write_text(f"# results\n\n{MARK_START}\nold\n{MARK_END}\n\nafter\n")
    fr["docs"] = str(doc)
    fr["figure"] = str(tmp_path / "figures" / "frontier.png")
    path = tmp_path / "frontier.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    tmp = tmp_path_factory.mktemp("frontier")
    config = _small_grid(tmp)
    out = tmp / "out"
    result = CliRunner().invoke(
        experiment_command(), [str(config), "--frontier", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    data = json.loads((out / "results.json").read_text())
    return tmp, {r["id"]: r for r in data["frontier"]["points"]}, result.output


def test_the_fronts_invariants_hold(small) -> None:
    _, rows, output = small
    assert set(rows) == {"zone-movej", "zone-slider", "graded-movej", "graded-slider"}
    assert check_invariants({"points": list(rows.values())}) == []
    assert "warning: frontier" not in output
    for r in rows.values():
        cars = [r[s]["car"] for s in ("paper", "monte_carlo", "sweep") if s in r]
        if any(c is not None and c < 1.0 for c in cars):
            assert not r["safe"], r["id"]
        assert r["paper"]["oe_bound"] == pytest.approx(60 / 70, abs=1e-3)
        assert r["paper"]["oe"] <= 60 / 70


def test_graded_with_the_speed_slider_is_safe_and_keeps_three_quarters(small) -> None:
    _, rows, _ = small
    graded = rows["graded-slider"]
    assert graded["safe"] and graded["front"]
    assert graded["paper"]["car"] == 1.0 and graded["paper"]["possible"] == 1
    assert graded["paper"]["oe"] >= 0.75
    zone = rows["zone-movej"]  # the paper's zone method, judged with no reaction budget
    assert not zone["safe"] and zone["sweep"]["car"] == 0.0
    assert graded["paper"]["smoothness"]["max_dv"] <= 0.004 + 1e-9  # the STOP deceleration


def test_the_table_goes_between_the_markers_and_the_figure_is_written(small) -> None:
    tmp, _, _ = small
    doc = (tmp / "doc.md").read_text()
    assert "old" not in doc and doc.endswith("after\n")
    assert "| Graded (approach + graded policy) / slider (`graded-slider`) | **front** | yes" in doc
    for png in (tmp / "figures" / "frontier.png", tmp / "out" / "frontier.png"):
        assert png.read_bytes().startswith(b"\x89PNG")
    assert (tmp / "out" / "frontier.md").read_text().startswith("| point |")


def test_frontier_errors_name_the_yaml_path(tmp_path: Path) -> None:
    data = yaml.safe_load(FRONTIER.read_text())
    data["scenario"] = str(FRONTIER.parent / data["scenario"])
    data["frontier"]["axes"]["arm"]["bad"] = {"optimizer": "nope"}
    data["frontier"]["methods"] = ["zone", "ghost"]
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(experiment_command(), [str(path), "--frontier", "--no-figures"])
    assert result.exit_code == 2
    assert "frontier.methods[1]: unknown method id 'ghost'" in result.output
    data["frontier"]["methods"] = ["zone"]
    path.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(experiment_command(), [str(path), "--frontier", "--no-figures"])
    assert result.exit_code == 2
    assert "frontier.axes.arm.bad" in result.output and "optimizer.plugin: unknown" in result.output
    del data["frontier"]
    path.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(experiment_command(), [str(path), "--frontier", "--no-figures"])
    assert result.exit_code == 2
    assert "frontier: --frontier needs a `frontier:` section" in result.output

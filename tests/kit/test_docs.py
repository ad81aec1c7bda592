"""The reference docs are generated from the code, and stay so."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np

from fencekit import hookspecs
from fencekit.registry import STAGE_KINDS, load_registry
from fencekit.types import Frame

ROOT = Path(__file__).resolve().parents[2]


def test_hooks_md_is_what_the_generator_writes():
    from fencekit_tools.hookdoc import render

    written = (ROOT / "docs" / "HOOKS.md").read_text()
    assert written == render(load_registry()), (
        "docs/HOOKS.md is stale: run `python -m fencekit_tools.hookdoc > docs/HOOKS.md`"
    )


def test_every_hook_documents_each_argument_and_has_a_heading():
    from fencekit_tools.hookdoc import hook_names

    text = (ROOT / "docs" / "HOOKS.md").read_text()
    pm_hooks = {n for n in dir(hookspecs) if n.startswith("register_")}
    assert set(hook_names()) == pm_hooks
    for name in pm_hooks:
        spec = getattr(hookspecs, name)
        for arg in inspect.signature(spec).parameters:
            assert f":param {arg}:" in (spec.__doc__ or ""), f"{name} does not document {arg}"
        assert re.search(rf"^### `{name}\(", text, re.M), f"no heading for {name}"


def test_every_kind_has_a_hook_and_a_protocol_with_a_contract():
    for kind in STAGE_KINDS:
        assert hasattr(hookspecs, kind.hook)
        assert "Contract" in (kind.protocol.__doc__ or ""), kind.protocol.__name__


def test_plugins_guide_covers_every_hook_and_links_the_reference():
    guide = (ROOT / "docs" / "PLUGINS.md").read_text()
    for kind in STAGE_KINDS:
        assert f"`{kind.hook}`" in guide
    assert "HOOKS.md" in guide


def test_the_guides_example_plugin_works_as_written(tmp_path, monkeypatch):
    """docs/PLUGINS.md's detector, exactly as printed, registers, validates, detects and passes
    the conformance kit, as the guide says it does."""
    import numpy as np

    from fencekit.config import ConfigError, parse_config
    from fencekit.types import Frame

    guide = (ROOT / "docs" / "PLUGINS.md").read_text()
    code = re.search(r"```python\n# fencekit_motion.py\n(.*?)```", guide, re.S)
    assert code is not None
    (tmp_path / "fencekit_motion_doc.py").write_text(code.group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    import fencekit_motion_doc

    registry = load_registry([fencekit_motion_doc])
    base = {"source": {"plugin": "scenario", "people": [], "duration": 1}}
    config = parse_config({**base, "detector": {"plugin": "motion", "min_area_px": 900}}, registry)
    detector = config.stages["detector"].build()
    still = np.full((360, 640, 3), 90, np.uint8)
    seen = [detector.detect(Frame(still, i, i / 10)) for i in range(30)]
    assert len(seen[0]) == 1, "the first frame, with no background learned, is all motion"
    assert seen[1:] == [[]] * 29
    moved = still.copy()
    moved[100:250, 300:360] = 220
    (person,) = detector.detect(Frame(moved, 30, 3.0))
    assert (person.x1, person.y1, person.x2, person.y2) == (300, 100, 360, 250)
    from fencekit.testing import check_detector

    check_detector(fencekit_motion_doc.MotionDetector(fencekit_motion_doc.MotionSettings()))
    try:
        parse_config({**base, "detector": {"plugin": "motion", "min_area_px": 0}}, registry)
    except ConfigError as exc:
        assert exc.errors == ["detector.min_area_px: must be >= 1, got 0"]
    else:
        raise AssertionError("min_area_px 0 was accepted")


def test_the_detector_guides_configs_are_valid(monkeypatch):
    """Every `detector:` YAML block in docs/DETECTOR.md validates and builds as printed (its
    model paths are relative to the repository root, as the examples' are)."""
    import pytest
    import yaml

    pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")

    from fencekit.config import parse_config

    text = (ROOT / "docs" / "DETECTOR.md").read_text()
    blocks = [yaml.safe_load(b) for b in re.findall(r"```yaml\n(.*?)```", text, re.S)]
    detectors = [b for b in blocks if isinstance(b, dict) and "detector" in b]
    assert detectors, "DETECTOR.md has no detector config to check"
    models = {Path(b["detector"]["model"]) for b in detectors}
    monkeypatch.chdir(ROOT)
    if not all(m.is_file() for m in models):
        pytest.skip(f"needs the shared models {sorted(map(str, models))} beside the repository")
    for block in detectors:
        scene = {"plugin": "scenario", "duration": 1.0, "people": []}
        config = parse_config({"source": scene, **block}, load_registry())
        detector = config.stages["detector"].build()
        assert detector.detect(Frame(np.zeros((432, 768, 3), np.uint8), 0, 0.0)) == []


def test_every_relative_link_in_the_docs_resolves_to_a_file():
    """A link in README.md or docs/ that points at a moved or renamed file fails here, with the
    file and the link, instead of leaving a reader at a 404 (code blocks are not links)."""
    link = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.M | re.S)
        for target in link.findall(text):
            if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue  # another site, or a heading on the same page
            path = target.split("#", 1)[0]
            if not (page.parent / path).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "links to nothing:\n" + "\n".join(broken)

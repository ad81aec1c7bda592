"""The live page in a real browser (headless Chromium) while a scenario replays in real time.

A person walks into the critical zone and out; the page must show the image updating, the
banner turning STOP while they are in it and NORMAL again only after T_buffer. Screenshots
are kept in the test's tmp_path; FENCEKIT_VIEW_SCREENSHOT=PATH also saves the STOP one there
(docs/view.png is made so).
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from pathlib import Path

import pytest
from view_doubles import recorded, scenario, watched

from fencekit.types import Mode

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
T_BUFFER = 1.0
WALK_IN_AND_OUT = [  # attention, critical from ~0.8 s to ~1.9 s, gone at 2.1 s
    [0.3, -60, 200],
    [0.6, 100, 200],
    [0.9, 320, 200],
    [1.6, 320, 200],
    [2.1, 700, 200],
]
RECORD_BANNER = """
window.__banner = [];
document.addEventListener("DOMContentLoaded", () => {
  const banner = document.getElementById("banner");
  new MutationObserver(() => {
    const last = window.__banner[window.__banner.length - 1];
    if (banner.dataset.mode && (!last || last.mode !== banner.dataset.mode))
      window.__banner.push({mode: banner.dataset.mode, t: Number(banner.dataset.t)});
  }).observe(banner, {attributeFilter: ["data-mode"]});
});
"""
CHART_PIXELS = """() => {
  const chart = document.getElementById("chart");
  const rgba = chart.getContext("2d").getImageData(0, 0, chart.width, chart.height).data;
  let drawn = 0;
  for (let i = 3; i < rgba.length; i += 4) if (rgba[i] > 0) drawn++;
  return drawn;
}"""
STOP_THEN_NORMAL = """() => window.__banner.some(
  (b, i) => b.mode === "NORMAL" && window.__banner.slice(0, i).some((a) => a.mode === "STOP"))"""


def until(page, predicate: str, timeout_s: float = 20.0) -> None:
    """Poll a predicate from outside the page (its CSP forbids the in-page eval Playwright's
    wait_for_function uses, and rightly)."""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(predicate):
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {predicate}"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def chromium():
    if not CHROMIUM.exists():
        pytest.skip(f"needs Chromium at {CHROMIUM} (Debian: apt-get install -y chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs the playwright package")
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        yield browser
        browser.close()


def test_the_page_follows_a_person_into_the_critical_zone_and_out(chromium, tmp_path):
    config = scenario(
        tmp_path,
        fps=15,
        duration=3.8,  # NORMAL again at 2.1 s + T_buffer
        walk=WALK_IN_AND_OUT,
        t_buffer_s=T_BUFFER,
        web={"port": 0, "fps": 15},
    )
    pipeline, views = watched(config, realtime=True)
    results = recorded(pipeline)
    page = chromium.new_page(viewport={"width": 1280, "height": 800})
    page.add_init_script(RECORD_BANNER)
    page.goto(views.url, wait_until="domcontentloaded")
    run = threading.Thread(target=pipeline.run, name="test-run")
    try:
        run.start()
        until(page, "() => document.getElementById('stream').naturalWidth > 0")
        first = page.locator("#stream").screenshot()
        until(page, "() => document.getElementById('banner').dataset.mode === 'STOP'")
        later = int(page.locator("#frame").inner_text()) + 4
        until(page, f"() => Number(document.getElementById('frame').textContent) > {later}")
        page.screenshot(path=tmp_path / "stop.png")  # the image has caught up with the banner
        assert page.locator("#stream").screenshot() != first, "the image updates"
        until(page, STOP_THEN_NORMAL)
        page.screenshot(path=tmp_path / "normal-again.png")
        banner = page.evaluate("() => window.__banner")
        charted = page.evaluate(CHART_PIXELS)
        events = page.locator("#events li").all_inner_texts()
    finally:
        run.join(30)
        views.close()
        page.close()

    modes = [b["mode"] for b in banner]
    stop = modes.index("STOP")
    assert "NORMAL" in modes[stop:], modes
    assert modes[0] in ("NORMAL", "SLOW"), "the person is not in the critical zone at the start"
    normal_again = next(b for b in banner[stop:] if b["mode"] == "NORMAL")
    released = next(
        r.now for r in results if r.now > banner[stop]["t"] and r.decision.mode == Mode.NORMAL
    )
    last_seen = max(r.now for r in results if r.detections and r.now < released)
    assert released - last_seen >= T_BUFFER - 1e-9, "the pipeline waited T_buffer"
    assert normal_again["t"] >= released, "the page never shows NORMAL before the pipeline"
    assert any("STOP" in e for e in events), events
    assert charted > 1000, "the chart of d* and latency is drawn"
    assert (tmp_path / "stop.png").stat().st_size > 10_000
    if target := os.environ.get("FENCEKIT_VIEW_SCREENSHOT"):
        shutil.copy(tmp_path / "stop.png", target)


def test_with_a_token_the_page_passes_it_to_the_stream_and_the_events(chromium, tmp_path):
    token = "browser-token-0123456789"
    config = scenario(tmp_path, duration=2.0, web={"port": 0, "token": token})
    pipeline, views = watched(config, realtime=True)
    run = threading.Thread(target=pipeline.run, name="test-run")
    page = chromium.new_page()
    try:
        assert page.goto(views.url).status == 401
        page.goto(f"{views.url}?token={token}", wait_until="domcontentloaded")
        run.start()
        until(page, "() => document.getElementById('stream').naturalWidth === 640")
        until(
            page,
            "() => /^(NORMAL|SLOW|STOP)$/.test(document.getElementById('banner').dataset.mode)",
        )
        assert token in page.locator("a[data-path=status]").get_attribute("href")
    finally:
        if run.is_alive():
            run.join(30)
        views.close()
        page.close()

"""Issue 10 item 4: the operator console in a real browser.

A real detector process on loopback is fed by real Zenoh publishers driving both vans of the demo
scenario (their missions as ``tod demo`` generates them, telemetry at 10 Hz); headless Chromium (the
Debian package) is driven over CDP with playwright's ``connect_over_cdp``. The map shows both vans and
their routes, a new alert appears in the feed within 2 s of being stored, an acknowledgement made in the
page (token entered in the page) persists in the REST API, the keyboard works, and the browser console
shows no error. A screenshot is written under the test's tmp dir (and ``$TOD_TEST_ARTIFACTS`` if set).
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tod_detector import events
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.fuzz import Drive
from tod_detector.model import AlertKind, NewAlert
from tod_detector.reference import parse_reference
from tod_detector.residual import ResidualCalibration
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_lab.bench_console import (
    DEMO_VANS,
    GAP,
    TOKEN,
    Chromium,
    Detector,
    Fleet,
    PageLog,
    alert_versions,
    gap_alert,
    wait_for,
)

pytestmark = pytest.mark.e2e


def _residual_alert(mission_text: str) -> NewAlert:
    """The first physics.residual alert of the real core on van-1's mission driven with a 200 deg FDI."""
    core = DetectorCore(CoreConfig(idle_ttl_s=math.inf, stale_after_s=math.inf), residual=ResidualCalibration.load())
    ref = parse_reference(mission_text)
    core.on_reference("van-1", ref, 0.0, geojson=mission_text)
    d = Drive("van-1", ref, config="ev4", speed_mps=8.0)
    for k in range(300):
        d.fdi_deg = 200.0 if 30 <= k < 160 else 0.0
        cmd, tlm = d.step()
        core.on_command("van-1", events.command(cmd), 0.0, authenticated=True)
        for a in core.on_telemetry("van-1", events.telemetry(tlm), 0.0, authenticated=True):
            if a.kind is AlertKind.PHYSICS_RESIDUAL:
                return a
    raise AssertionError("no residual alert")


@pytest.fixture
def stack(zenoh_endpoint: str, tmp_path: Path) -> Iterator[tuple[Detector, Fleet, Chromium]]:
    det = Detector(zenoh_endpoint, tmp_path / "alerts.sqlite", tmp_path / "detector.log")
    fleet = Fleet(zenoh_endpoint, DEMO_VANS)
    chrome = Chromium()
    repo = SqliteAlertRepository(det.db)  # a physics alert with its trace, stored before the detector starts
    repo.upsert(_residual_alert(fleet.vans[0].mission_text))
    repo.close()
    try:
        det.start()
        fleet.start()
        chrome.start()
        yield det, fleet, chrome
    finally:
        chrome.stop()
        fleet.stop()
        det.stop()


def _missions_known(url: str, vids: set[str], timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    items: list[dict[str, Any]] = []
    while time.monotonic() < deadline:
        items = httpx.get(f"{url}/api/v1/vehicles", timeout=5).json()["items"]
        if vids <= {v["vehicle_id"] for v in items if v.get("mission_id")}:
            return
        time.sleep(0.2)
    raise AssertionError(f"the detector does not know both missions: {items}")


def _screenshot(page: Any, tmp_path: Path) -> Path:
    path = tmp_path / "console.png"
    page.screenshot(path=str(path))
    print(f"console screenshot: {path}")
    out = os.environ.get("TOD_TEST_ARTIFACTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        copy = Path(out) / "console.png"
        shutil.copyfile(path, copy)
        print(f"console screenshot: {copy}")
    return path


def test_console_shows_the_vans_a_new_alert_and_persists_an_ack(
        stack: tuple[Detector, Fleet, Chromium], tmp_path: Path) -> None:
    det, fleet, chrome = stack
    vids = {v[0] for v in DEMO_VANS}
    _missions_known(det.url, vids)
    page = chrome.page()
    log = PageLog(page)
    page.goto(f"{det.url}/")

    # the map: both vans drawn at a position, with their routes and intersections from the missions
    for vid in sorted(vids):
        page.wait_for_selector(f'#layer-vehicles g.veh[data-vid="{vid}"][transform]', timeout=10_000)
        page.wait_for_selector(f'#layer-routes path.route[data-vid="{vid}"]', state="attached", timeout=10_000)
    assert page.locator("#layer-grid line.street").count() > 0  # the city grid of the missions
    assert page.locator("#layer-intersections .inter").count() >= 8
    label = page.locator('#layer-vehicles g.veh[data-vid="van-1"]').get_attribute("aria-label")
    assert label and label.startswith("van-1: ") and "m/s" in label
    wait_for(page, "window.pcads.links.alerts === 'live' && window.pcads.links.vehicles === 'live'", 15.0)

    # a new alert appears in the feed within 2 s of being stored
    known = alert_versions(det.url, "van-2")
    fleet.gap("van-2")
    alert = None
    deadline = time.monotonic() + 10
    while alert is None and time.monotonic() < deadline:
        alert = gap_alert(det.url, "van-2", known)
        time.sleep(0.02)
    assert alert is not None, "the detector raised no stream-gap alert"
    row = f'#feed li[data-id="{alert["id"]}"]'
    page.wait_for_function("([sel, text]) => document.querySelector(sel)?.textContent.includes(text)",
                           arg=[row, f"{GAP} message(s) missing"], timeout=2_000)
    assert "van-2" in (page.locator(row).text_content() or "")
    # its vehicle turns the colour of its worst firing alert (the gap is a warning)
    wait_for(page, """(() => { const c = document.querySelector('#layer-vehicles g.veh[data-vid="van-2"]').classList;
                       return c.contains('warning') || c.contains('critical'); })()""", 5.0)

    # keyboard: the feed row is a link (Enter opens the alert page), Escape comes back
    page.locator(f"{row} a").focus()
    page.keyboard.press("Enter")
    wait_for(page, f"location.hash === '#/alerts/{alert['id']}'", 5.0)
    page.wait_for_selector('#panel [aria-label="Lifecycle actions"]', timeout=5_000)  # the alert page, drawn
    page.keyboard.press("Escape")
    wait_for(page, "location.hash === '#/'", 5.0)

    # acknowledge in the page: the token is asked once (a dialog), then the ack persists in the REST API
    page.click(f"{row} a")
    page.get_by_role("button", name="Acknowledge").click()
    page.wait_for_selector("#token-dialog[open]", timeout=5_000)
    page.fill("#token-input", TOKEN)
    page.click('#token-form button[value="save"]')
    wait_for(page, "document.querySelector('#panel dl.kv') && "
                   "document.querySelector('#panel').textContent.includes('acknowledged')", 10.0)
    stored = httpx.get(f"{det.url}/api/v1/alerts/{alert['id']}", timeout=5).json()
    assert stored["lifecycle"]["state"] == "acknowledged"
    assert [e["action"] for e in stored["lifecycle"]["audit"]][-1] == "ack"
    assert stored["lifecycle"]["audit"][-1]["actor"]  # the token's principal
    assert page.evaluate("sessionStorage.getItem('pcads.console.token')") == TOKEN
    page.reload()
    page.wait_for_selector("#panel dl.kv", timeout=10_000)
    assert "acknowledged" in (page.locator("#panel dl.kv").first.text_content() or "")  # what the API says, reloaded
    page.keyboard.press("Escape")
    page.wait_for_selector(row, timeout=5_000)
    assert "acknowledged" in (page.locator(row).text_content() or "")

    # a comment, then a silence of the alert's vehicle and kind made from its page, then expired
    page.click(f"{row} a")
    page.fill("#comment-text", "looked at the link quality")
    page.get_by_role("button", name="Add comment").click()
    wait_for(page, "document.querySelector('#panel .audit') && "
                   "document.querySelector('#panel .audit').textContent.includes('looked at the link quality')", 10.0)
    audit = httpx.get(f"{det.url}/api/v1/alerts/{alert['id']}", timeout=5).json()["lifecycle"]["audit"]
    assert [(e["action"], e["text"]) for e in audit][-1] == ("comment", "looked at the link quality")
    page.get_by_role("link", name="Silence similar…").click()
    page.wait_for_selector("#silence-comment", timeout=5_000)
    page.fill("#silence-comment", "known link issue")
    page.get_by_role("button", name="Create silence").click()
    page.wait_for_selector("#panel table.list button.danger", timeout=10_000)
    (silence,) = httpx.get(f"{det.url}/api/v1/silences", timeout=5).json()["items"]
    assert {(m["name"], m["value"]) for m in silence["matchers"]} == {("vehicle_id", "van-2"),
                                                                       ("kind", "integrity.stream_gap")}
    assert silence["comment"] == "known link issue" and silence["status"]["state"] == "active"
    page.locator("#panel table.list button.danger").click()
    wait_for(page, "!document.querySelector('#panel table.list button.danger')", 10.0)
    expired = httpx.get(f"{det.url}/api/v1/silences", timeout=5).json()["items"]
    assert [x["status"]["state"] for x in expired] == ["expired"]

    # the vehicle page: speed, next intersection, mission progress, recent alerts
    page.evaluate("location.hash = '#/vehicles/van-1'")
    page.wait_for_selector("#panel [role=progressbar]", timeout=5_000)
    text = page.locator("#panel dl.kv").first.text_content() or ""
    assert "m/s" in text and "Next intersection" in text and "intersections passed" in text
    assert page.locator("#panel table.list tbody tr").count() >= 8  # the mission's intersections
    # a physics alert's page plots its trace (SVG): one plot per signal group, each with a drawn line
    residual = httpx.get(f"{det.url}/api/v1/alerts", params={"kind": "physics.residual"}, timeout=5).json()["items"][0]
    page.evaluate(f"location.hash = '#/alerts/{residual['id']}'")
    page.wait_for_selector("#panel svg.plot path.s", timeout=5_000)
    plots = page.locator("#panel svg.plot")
    assert plots.count() == 5
    labels = [plots.nth(i).get_attribute("aria-label") or "" for i in range(5)]
    assert labels[0].startswith("CUSUM / threshold") and any(lab.startswith("Yaw rate") for lab in labels)
    assert all(len(p.get_attribute("d") or "") > 100 for p in page.locator("#panel svg.plot path.s").all())
    assert page.locator("#panel svg.plot line.thr").count() >= 2  # the alarm threshold and k
    _screenshot(page, tmp_path)
    assert page.evaluate("window.pcads.errors") == []
    assert log.errors == [], log.errors  # no uncaught exception, no console error (network ones included)

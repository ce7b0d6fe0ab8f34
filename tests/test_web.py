"""The operator's web view and status line: the API (token, actions, read-only), hold/land from the operator on
in-memory vehicles, and the real page in a real headless Chromium against emulated vehicles."""
import asyncio
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from aiohttp.test_utils import TestClient, TestServer

from fleet_bridge.flight import demo
from fleet_bridge.live import LiveState
from fleet_bridge.operator import OperatorOptions
from fleet_bridge.status import status_line
from fleet_bridge.web import make_app, parse_listen, read_token
from mission.config import FlightConfig, load_mission
from mission.coverage.grid import Grid
from mission.errors import InputError

from .test_bridge import SMALL, events

TOKEN = "t0ken-for-the-tests-0123456789"


def live_with_data() -> LiveState:
    live = LiveState("m1", (0.0, 60.0, 0.0, 97.5), 1.0)
    live.coverage(12.5, 40.0, 100.0)
    live.update_vehicles([{"sysid": k, "x": 10.0 * k, "y": 20.0, "lat": 44.59, "lon": 7.49, "alt_rel": 10.0,
                           "mode": "OFFBOARD", "armed": True, "battery": 0.9, "active": True} for k in (1, 2, 3)])
    g = Grid(-5.0, -5.0, 0.75, 0.77, 94, 140)
    live.psi(12.5, g, np.linspace(0, 1, g.size), 1.0)
    return live


async def test_api_state_psi_events_and_the_command_token():
    calls = []

    async def commander(action):
        calls.append(action)
        return f"{action} done"

    live = live_with_data()
    async with TestClient(TestServer(make_app(live, TOKEN, commander))) as c:
        s = await (await c.get("/api/state")).json()
        assert s["t"] == 12.5 and s["J"] == 40.0 and s["J0"] == 100.0 and s["J_fraction"] == 0.4
        assert [v["id"] for v in s["vehicles"]] == [1, 2, 3]
        for v in s["vehicles"]:
            assert {"id", "x", "y", "lat", "lon", "alt", "mode", "armed", "battery"} <= set(v)
        assert s["psi_extent"] == pytest.approx([-5.0, -5.0 + 94 * 0.75, -5.0, -5.0 + 140 * 0.77])
        r = await c.get("/api/psi.png")
        img = cv2.imdecode(np.frombuffer(await r.read(), np.uint8), cv2.IMREAD_COLOR)
        assert r.status == 200 and img.shape[:2] == (140, 94)          # rows of y, north up
        page = await (await c.get("/")).text()
        assert "/static/plotly.min.js" in page and 'data-action="land"' in page
        js = await c.get("/static/plotly.min.js")
        assert js.status == 200 and len(await js.read()) > 1_000_000     # served locally, from the package
        # the live stream: server-sent events carrying the state
        r = await c.get("/api/events")
        line = await asyncio.wait_for(r.content.readline(), 5)
        assert line.startswith(b"data: ") and json.loads(line[6:])["J"] == 40.0
        r.close()
        # commands: no token, a wrong one, a malformed body, an unknown action, then the right one
        assert (await c.post("/api/command", json={"action": "land"})).status == 401
        bad = {"Authorization": "Bearer " + TOKEN[:-1] + "x"}
        assert (await c.post("/api/command", json={"action": "land"}, headers=bad)).status == 401
        ok = {"Authorization": "Bearer " + TOKEN}
        assert (await c.post("/api/command", data="land", headers=ok)).status == 400
        assert (await c.post("/api/command", json={"action": "disarm"}, headers=ok)).status == 400
        assert calls == []
        r = await c.post("/api/command", json={"action": "rtl"}, headers=ok)
        assert r.status == 200 and (await r.json())["result"] == "rtl done" and calls == ["rtl"]
        assert (await c.post("/api/command", data=b"x" * 10_000, headers=ok)).status == 413   # bounded body


async def test_read_only_view_and_no_psi_yet():
    async with TestClient(TestServer(make_app(LiveState(), TOKEN, None))) as c:
        assert (await c.get("/api/psi.png")).status == 404
        s = await (await c.get("/api/state")).json()
        assert s["vehicles"] == [] and s["J"] is None
        r = await c.post("/api/command", json={"action": "land"}, headers={"Authorization": "Bearer " + TOKEN})
        assert r.status == 501 and "read-only" in (await r.json())["error"]


def test_listen_addresses_and_token_files(tmp_path):
    assert parse_listen("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_listen(":9000") == ("127.0.0.1", 9000)             # loopback unless named
    assert parse_listen("[::1]:8080") == ("::1", 8080)
    with pytest.raises(InputError, match="HOST:PORT"):
        parse_listen("localhost")
    (tmp_path / "tok").write_text("short\n")
    with pytest.raises(InputError, match="at least 16"):
        read_token(str(tmp_path / "tok"))
    (tmp_path / "tok").write_text(TOKEN + "\n")
    assert read_token(str(tmp_path / "tok")) == TOKEN
    assert read_token(None) != read_token(None) and len(read_token(None)) >= 24


def test_live_state_from_mqtt_and_the_status_line():
    live = LiveState()
    live.mqtt("fleet-bridge/v1/orchard/coverage", {"t": 30.0, "J": 25.0, "J_fraction": 0.25})
    live.mqtt("fleet-bridge/v1/orchard/vehicles/2/state", {"x": 1.0, "y": 2.0, "mode": "OFFBOARD", "armed": True,
                                                           "alt_rel": 10.0, "battery": 0.5, "phase": "in_coverage"})
    live.mqtt("fleet-bridge/v1/orchard/vehicles/x/state", {"x": 1.0})             # not a vehicle id: ignored
    live.mqtt("fleet-bridge/v1/orchard/psi", {"nx": 2, "ny": 3, "x0": 0, "y0": 0, "cx": 1, "cy": 1,
                                              "data": [0, 10, 20, 30, 40, 500]})
    live.mqtt("fleet-bridge/v1/orchard/psi", {"nx": 2, "ny": 3, "data": [1, 2]})  # wrong size: ignored
    s = live.snapshot()
    assert s["mission"] == "orchard" and s["J0"] == pytest.approx(100.0) and s["J_fraction"] == 0.25
    assert [v["id"] for v in s["vehicles"]] == [2] and s["vehicles"][0]["alt"] == 10.0
    assert live.psi_image is not None and live.psi_image.max() == 255 and s["psi_extent"] == [0, 2, 0, 3]
    line = status_line(live)
    assert "t   30.0 s" in line and "J/J0  25.0 %" in line and "airborne 1/1" in line and "in_coverage OFFBOARD" in line
    live.vehicles[2]["seen"] -= 5.0                      # silent for 5 s: flagged
    assert "link: 2 silent 5 s" in status_line(live)


@pytest.mark.looptime
async def test_operator_hold_then_land_on_memory_vehicles(tmp_path):
    """Hold all: the coverage stops and the fleet hovers in HOLD; Land all later brings it down."""
    m = load_mission(preset="ifac2022", overrides=SMALL)
    managers, fleets = [], []

    async def operator():
        while not managers or managers[0].ticks < 100:
            await asyncio.sleep(0.1)
        assert "hold all" in await managers[0].operator("hold")
        await asyncio.sleep(20.0)
        assert all(v.model.armed and v.model.mode.name == "HOLD" for v in fleets[0].vehicles)
        await managers[0].operator("land")

    task = asyncio.create_task(operator())
    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.0, time_limit=200),
                   on_manager=managers.append, on_fleet=fleets.append, console=OperatorOptions(status=False))
    await task
    ev = events(tmp_path)
    kinds = [e["event"] for e in ev]
    ends = [e["action"] for e in ev if e["event"] == "ending"]
    assert kinds.count("operator_command") == 2 and ends == ["hold", "land"]
    assert s["outcome"] == "aborted" and "time_limit" not in kinds
    assert all(v.model.landed and not v.model.armed for v in fleets[0].vehicles)


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (installed by .ci/run)")
async def test_page_in_a_real_browser_against_emulated_vehicles(tmp_path):
    """The page loads, shows the three vehicles, J falls; Land all is refused without the token and lands the
    fleet with it. DOM assertions; a screenshot is kept in the test's folder."""
    playwright = pytest.importorskip("playwright.async_api")
    m = load_mission(preset="ifac2022", overrides={**SMALL, "run": {"duration": 300.0}})
    fleets, consoles = [], []
    opts = OperatorOptions(web=("127.0.0.1", 0), token=TOKEN, status=False)

    async def browse():
        while not (fleets and consoles and consoles[0].url):
            await asyncio.sleep(0.1)
        url = consoles[0].url
        async with playwright.async_playwright() as pw:
            browser = await pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = await browser.new_page(viewport={"width": 1400, "height": 900})
            await page.goto(url)
            await page.wait_for_function("document.querySelectorAll('#vehicles tbody tr').length === 3",
                                         timeout=60_000)
            await page.wait_for_function("document.getElementById('field').dataset.markers === '3'",
                                         timeout=60_000)
            assert await page.locator("#field .scatterlayer .point").count() == 3
            await page.wait_for_function("document.getElementById('jfrac').textContent.includes('%')",
                                         timeout=60_000)
            first = float((await page.text_content("#jfrac")).split()[0])
            await page.wait_for_function(f"parseFloat(document.getElementById('jfrac').textContent) < {first - 1}",
                                         timeout=90_000)
            await page.wait_for_function("[...document.querySelectorAll('#vehicles tbody tr')]"
                                         ".every(r => r.children[1].textContent === 'in_coverage')")
            await page.wait_for_timeout(2500)                      # trails, psi image and J plot drawn
            await page.screenshot(path=str(tmp_path / "web.png"))
            # Land all without the token: refused, nothing happens
            await page.click("button[data-action=land]")
            await page.wait_for_function("document.getElementById('cmd-result').dataset.status === '401'")
            assert all(v.model.armed for v in fleets[0].vehicles)
            await page.fill("#token", TOKEN)
            await page.click("button[data-action=land]")
            await page.wait_for_function("document.getElementById('cmd-result').dataset.status === '200'")
            await page.wait_for_function("[...document.querySelectorAll('#vehicles tbody tr')]"
                                         ".every(r => r.children[3].textContent === 'no')", timeout=90_000)
            await browser.close()

    from fleet_bridge.operator import OperatorConsole
    real_enter = OperatorConsole.__aenter__

    async def spy(self):
        consoles.append(self)
        return await real_enter(self)

    OperatorConsole.__aenter__ = spy
    try:
        task = asyncio.create_task(browse())
        s = await demo(3, tmp_path / "run", "pymavlink", base_port=15340, speed_factor=2.0, mission=m,
                       on_fleet=fleets.append, console=opts)
        await asyncio.wait_for(task, 30)
    finally:
        OperatorConsole.__aenter__ = real_enter
    assert s["outcome"] == "aborted"
    kinds = [e["event"] for e in events(tmp_path / "run")]
    assert kinds.count("operator_command") == 1 and "landed" in kinds
    assert all(not v.model.armed for v in fleets[0].vehicles)
    assert (tmp_path / "web.png").stat().st_size > 20_000
    if os.environ.get("FLEET_BRIDGE_SCREENSHOT"):             # the README's picture: make it with this test
        shutil.copy(tmp_path / "web.png", Path(os.environ["FLEET_BRIDGE_SCREENSHOT"]))

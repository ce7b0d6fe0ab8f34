"""`fleet-bridge watch`: a live terminal view of every vehicle and the coverage, from MQTT."""
from __future__ import annotations

import asyncio
import json
import logging
import re
import sys
import time
from typing import Any, TextIO

from mission.errors import FleetBridgeError, InputError

from .live import LiveState
from .mqtt import PREFIX, BrokerSettings, check_mission_name, valid_payload

log = logging.getLogger(__name__)

CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def printable(x: object) -> str:
    """Text from the broker as the terminal may show it: no escape sequences or other control characters."""
    return CONTROL.sub("?", str(x))


def render(missions: dict, invalid: int = 0) -> str:
    lines = [f"{invalid} invalid message(s) skipped"] if invalid else []
    for name, m in sorted((k, v) for k, v in missions.items() if not k.startswith("_")):
        name = printable(name)
        cov = m.get("coverage", {})
        jf = cov.get("J_fraction")
        lines.append(f"mission {name}: {m.get('status', '?')}   t = {cov.get('t', 0):7.1f} s   "
                     f"J/J0 = {jf:.3f}" if jf is not None else f"mission {name}: {m.get('status', '?')}")
        lines.append(f"  {'id':>3} {'phase':>11} {'mode':>9} {'armed':>5} {'x':>7} {'y':>7} {'alt':>6} "
                     f"{'speed':>6} {'batt':>5}")
        for sid, v in sorted(m.get("vehicles", {}).items()):
            sp = (v.get("vx") or 0) ** 2 + (v.get("vy") or 0) ** 2
            fmt = lambda x, f: (f"{x:{f}}" if isinstance(x, (int, float)) else "   -")
            mode = printable(v.get("mode", "?"))
            phase = printable(v.get("phase", "?"))
            lines.append(f"  {sid:>3} {phase:>11} {mode:>9} {v.get('armed')!s:>5} {fmt(v.get('x'), '7.1f')} "
                         f"{fmt(v.get('y'), '7.1f')} {fmt(v.get('alt_rel'), '6.1f')} {sp ** 0.5:6.2f} "
                         f"{fmt((v.get('battery') or 0) * 100, '4.0f')}%" + ("" if v.get("active", True) else "  out"))
        for e in m.get("events", [])[-5:]:
            lines.append(f"  event {printable(e.get('event'))} t={printable(e.get('t'))}")
    return "\n".join(lines)


async def watch(broker: BrokerSettings | None, mission: str = "+", seconds: float | None = None,
                out: TextIO = sys.stdout, web: tuple[str, int] | None = None) -> dict:
    """The terminal view; with ``web``, also the operator page fed from the same messages (read-only)."""
    if broker is None:
        raise InputError("watch needs --broker HOST[:PORT]")
    if web is None:
        return await _watch(broker, mission, seconds, out, None)
    from .web import WebView, read_token

    live = LiveState()
    view = WebView(live, *web, read_token(None))
    url = await view.start()
    log.warning("web view (read-only): %s", url)
    try:
        return await _watch(broker, mission, seconds, out, live)
    finally:
        await view.stop()


async def _watch(broker: BrokerSettings, mission: str, seconds: float | None, out: TextIO,
                 live: LiveState | None) -> dict:
    import aiomqtt

    check_mission_name(mission, wildcard=True)
    try:
        return await _listen(aiomqtt.Client(**broker.client_args()), mission, seconds, out, live)
    except aiomqtt.MqttError as e:
        raise FleetBridgeError(f"--broker {broker.host}:{broker.port}: cannot reach the broker: {e}") from None


async def _listen(client: Any, mission: str, seconds: float | None, out: TextIO,
                  live: LiveState | None) -> dict:
    missions: dict = {}
    invalid = 0
    end = time.monotonic() + seconds if seconds else None
    async with client as c:
        await c.subscribe(f"{PREFIX}/{mission}/#")
        last = 0.0
        drawn = True           # nothing new since the last frame
        # one receive kept pending across the half-second wake-ups: cancelling it on a timeout (wait_for)
        # dropped a message aiomqtt had already taken from its queue
        pending: asyncio.Future | None = None
        try:
            while end is None or time.monotonic() < end:
                if pending is None:
                    pending = asyncio.ensure_future(anext(c.messages))
                done, _ = await asyncio.wait({pending}, timeout=0.5)
                if not done:
                    continue
                msg, pending = pending.result(), None
                parts = str(msg.topic).split("/")
                if parts[2] == "share":
                    continue                    # bridges sharing a field (fleet_bridge.share), not telemetry
                try:
                    payload = json.loads(msg.payload)
                except (ValueError, TypeError):
                    payload = None
                if payload is None or not valid_payload(str(msg.topic), payload):
                    invalid += 1                # malformed, or not what the schema says: skipped, counted
                    missions.setdefault("_invalid", 0)
                    missions["_invalid"] = invalid
                    continue
                if live is not None and isinstance(payload, dict):
                    live.mqtt(str(msg.topic), payload)
                m = missions.setdefault(parts[2], {"vehicles": {}, "events": []})
                kind = parts[3]
                if kind == "status":
                    m["status"] = printable(payload.get("state"))
                elif kind == "coverage":
                    m["coverage"] = payload
                elif kind == "events":
                    m["events"].append(payload)
                elif kind == "vehicles":
                    m["vehicles"][int(parts[4])] = payload
                drawn = False
                if time.monotonic() - last > 1.0:
                    last = time.monotonic()
                    _draw(out, missions, invalid)
                    drawn = True
        finally:
            if pending is not None:
                pending.cancel()
    if not drawn:        # what came in the last second before --seconds ran out is on screen too
        _draw(out, missions, invalid)
    return missions


def _draw(out: TextIO, missions: dict, invalid: int) -> None:
    out.write("\x1b[2J\x1b[H" + render(missions, invalid) + "\n")
    out.flush()

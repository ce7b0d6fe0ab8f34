"""`fleet-bridge watch`: a live terminal view of every vehicle and the coverage, from MQTT."""
from __future__ import annotations

import asyncio
import json
import sys
import time

from mission.errors import InputError

from .live import LiveState
from .mqtt import PREFIX, BrokerSettings


def render(missions: dict) -> str:
    lines = []
    for name, m in sorted(missions.items()):
        cov = m.get("coverage", {})
        jf = cov.get("J_fraction")
        lines.append(f"mission {name}: {m.get('status', '?')}   t = {cov.get('t', 0):7.1f} s   "
                     f"J/J0 = {jf:.3f}" if jf is not None else f"mission {name}: {m.get('status', '?')}")
        lines.append(f"  {'id':>3} {'mode':>9} {'armed':>5} {'x':>7} {'y':>7} {'alt':>6} {'speed':>6} {'batt':>5}")
        for sid, v in sorted(m.get("vehicles", {}).items()):
            sp = (v.get("vx") or 0) ** 2 + (v.get("vy") or 0) ** 2
            fmt = lambda x, f: (f"{x:{f}}" if isinstance(x, (int, float)) else "   -")
            lines.append(f"  {sid:>3} {v.get('mode', '?'):>9} {v.get('armed')!s:>5} {fmt(v.get('x'), '7.1f')} "
                         f"{fmt(v.get('y'), '7.1f')} {fmt(v.get('alt_rel'), '6.1f')} {sp ** 0.5:6.2f} "
                         f"{fmt((v.get('battery') or 0) * 100, '4.0f')}%" + ("" if v.get("active", True) else "  out"))
        for e in m.get("events", [])[-5:]:
            lines.append(f"  event {e.get('event')} t={e.get('t')}")
    return "\n".join(lines)


async def watch(broker: BrokerSettings | None, mission: str = "+", seconds: float | None = None,
                out=sys.stdout, web: tuple[str, int] | None = None) -> dict:
    """The terminal view; with ``web``, also the operator page fed from the same messages (read-only)."""
    if broker is None:
        raise InputError("watch needs --broker HOST[:PORT]")
    if web is None:
        return await _watch(broker, mission, seconds, out, None)
    from .web import WebView, read_token

    live = LiveState()
    view = WebView(live, *web, read_token(None))
    url = await view.start()
    print(f"web view (read-only): {url}", file=sys.stderr, flush=True)
    try:
        return await _watch(broker, mission, seconds, out, live)
    finally:
        await view.stop()


async def _watch(broker: BrokerSettings, mission: str, seconds: float | None, out, live: LiveState | None) -> dict:
    import aiomqtt

    missions: dict = {}
    end = time.monotonic() + seconds if seconds else None
    async with aiomqtt.Client(broker.host, broker.port, username=broker.username, password=broker.password) as c:
        await c.subscribe(f"{PREFIX}/{mission}/#")
        last = 0.0
        while end is None or time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(anext(c.messages), 0.5)
            except TimeoutError:
                continue
            parts = str(msg.topic).split("/")
            try:
                payload = json.loads(msg.payload)
            except (ValueError, TypeError):
                continue
            if live is not None and isinstance(payload, dict):
                live.mqtt(str(msg.topic), payload)
            m = missions.setdefault(parts[2], {"vehicles": {}, "events": []})
            kind = parts[3]
            if kind == "status":
                m["status"] = payload.get("state")
            elif kind == "coverage":
                m["coverage"] = payload
            elif kind == "events":
                m["events"].append(payload)
            elif kind == "vehicles":
                m["vehicles"][int(parts[4])] = payload
            if time.monotonic() - last > 1.0:
                last = time.monotonic()
                out.write("\x1b[2J\x1b[H" + render(missions) + "\n")
                out.flush()
    return missions

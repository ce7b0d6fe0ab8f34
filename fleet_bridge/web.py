"""The operator's web view: a page with the field, the fleet and J, and fleet-wide commands.

Routes: ``/`` (the page), ``/static/...`` (its script and Plotly, served from the
installed ``plotly`` package: nothing is fetched from the internet), ``/api/state``,
``/api/history``, ``/api/events`` (server-sent events, the page's live stream),
``/api/psi.png`` and ``POST /api/command`` ({"action": "hold" | "rtl" | "land"}),
which needs ``Authorization: Bearer TOKEN``. The token is made at start and
printed on the terminal (or read from a file): never on the command line, never
in the run directory. Listens on loopback unless the user names an address.
"""
from __future__ import annotations

import asyncio
import hmac
import json
import secrets
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
from aiohttp import web

from mission.errors import InputError

from .live import LiveState

ACTIONS = ("hold", "rtl", "land")
STREAM_PERIOD_S = 0.5
Commander = Callable[[str], Awaitable[str]]


def parse_listen(spec: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT`` / ``PORT`` for loopback)."""
    host, _, port = spec.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise InputError(f"--web {spec}: give HOST:PORT, e.g. 127.0.0.1:8080") from None
    if not 0 <= p <= 65535:
        raise InputError(f"--web {spec}: port {p} out of range")
    return host, p


def read_token(path: str | None) -> str:
    """The command token: from a file the user keeps (first line), else a fresh random one."""
    if path is None:
        return secrets.token_urlsafe(24)
    try:
        tok = Path(path).read_text().strip().splitlines()[0].strip()
    except (OSError, IndexError):
        raise InputError(f"--web-token-file {path}: cannot read a token from it") from None
    if len(tok) < 16:
        raise InputError(f"--web-token-file {path}: the token must be at least 16 characters")
    return tok


def psi_png(live: LiveState) -> bytes | None:
    """The importance map as a colour PNG, north (largest y) up, one pixel per cell."""
    if live.psi_image is None:
        return None
    img = np.ascontiguousarray(live.psi_image.T[::-1])       # [ix, iy] -> rows of decreasing y
    ok, buf = cv2.imencode(".png", cv2.applyColorMap(img, cv2.COLORMAP_VIRIDIS))
    return buf.tobytes() if ok else None


def _plotly_js() -> Path:
    import plotly

    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def _command_handler(token: str, commander: Commander | None) -> Callable[[web.Request], Awaitable[web.Response]]:
    """POST /api/command: a read-only view answers 501; else the bearer token, then the action."""

    async def command(req: web.Request) -> web.Response:
        if commander is None:
            return web.json_response({"error": "this view is read-only (watch): command the fleet from the "
                                               "flight's own view (fly/demo --web)"}, status=501)
        auth = req.headers.get("Authorization", "")
        given = auth[7:] if auth.startswith("Bearer ") else ""
        if not hmac.compare_digest(given.encode(), token.encode()):
            return web.json_response({"error": "a valid 'Authorization: Bearer TOKEN' header is required"},
                                     status=401, headers={"WWW-Authenticate": "Bearer"})
        try:
            body = await req.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            return web.json_response({"error": "the body must be JSON: {\"action\": \"hold|rtl|land\"}"}, status=400)
        action = body.get("action") if isinstance(body, dict) else None
        if action not in ACTIONS:
            return web.json_response({"error": f"action must be one of {', '.join(ACTIONS)}"}, status=400)
        result = await commander(action)
        return web.json_response({"action": action, "result": result})

    return command


def make_app(live: LiveState, token: str, commander: Commander | None = None) -> web.Application:
    ui = resources.files("fleet_bridge") / "webui"

    async def index(_req: web.Request) -> web.Response:
        return web.Response(text=(ui / "index.html").read_text(), content_type="text/html")

    async def app_js(_req: web.Request) -> web.Response:
        return web.Response(text=(ui / "app.js").read_text(), content_type="application/javascript")

    async def plotly_js(_req: web.Request) -> web.FileResponse:
        return web.FileResponse(_plotly_js(), headers={"Content-Type": "application/javascript",
                                                       "Cache-Control": "max-age=86400"})

    async def state(_req: web.Request) -> web.Response:
        return web.json_response(live.snapshot())

    async def history(_req: web.Request) -> web.Response:
        return web.json_response(live.history())

    async def psi(_req: web.Request) -> web.Response:
        png = psi_png(live)
        if png is None:
            return web.json_response({"error": "no importance map yet"}, status=404)
        return web.Response(body=png, content_type="image/png", headers={"Cache-Control": "no-store"})

    async def events(req: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store"})
        await resp.prepare(req)
        seen = -1
        try:
            while True:
                if live.version != seen:
                    seen = live.version
                    await resp.write(f"data: {json.dumps(live.snapshot())}\n\n".encode())
                await asyncio.sleep(STREAM_PERIOD_S)
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        return resp

    app = web.Application(client_max_size=4096)
    app.add_routes([web.get("/", index), web.get("/static/app.js", app_js),
                    web.get("/static/plotly.min.js", plotly_js), web.get("/api/state", state),
                    web.get("/api/history", history), web.get("/api/psi.png", psi),
                    web.get("/api/events", events), web.post("/api/command", _command_handler(token, commander))])
    return app


class WebView:
    """The server, started and stopped with the mission."""

    def __init__(self, live: LiveState, host: str, port: int, token: str, commander: Commander | None = None):
        self.live, self.host, self.port, self.token = live, host, port, token
        self.app = make_app(live, token, commander)
        self._runner: web.AppRunner | None = None

    async def start(self) -> str:
        self._runner = web.AppRunner(self.app, handle_signals=False, access_log=None, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as e:
            await self._runner.cleanup()
            raise InputError(f"--web {self.host}:{self.port}: cannot listen: {e.strerror or e}") from None
        self.port = self._runner.addresses[0][1]     # port 0: the one the system chose
        return f"http://{self.host if ':' not in self.host else f'[{self.host}]'}:{self.port}/"

    async def stop(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

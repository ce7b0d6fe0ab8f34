"""What the operator has while `demo` or `fly` runs: the web view, the status line, quiet MAVSDK.

``OperatorConsole`` is entered around a flight: it starts the web server (the
URL and the command token go to the terminal, never to the run directory),
feeds the live state from the manager every half second, and shows the status
line; on exit it stops both.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .live import LiveState
from .status import StatusLine

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from .manager import MissionManager
    from .web import WebView

FEED_S = 0.5


@dataclass
class OperatorOptions:
    web: tuple[str, int] | None = None      # --web HOST:PORT
    token: str | None = None                # from --web-token-file; None: a fresh one
    status: bool = True                     # the terminal status line
    verbose: bool = False                   # MAVSDK's own log lines


def quiet_mavsdk(verbose: bool) -> None:
    """MAVSDK logs every connection step to the terminal; keep that for --verbose."""
    if verbose:
        return
    try:
        from mavsdk import log_subscribe
    except ImportError:
        return
    log_subscribe(lambda level, message, file, line: True)


class OperatorConsole:
    def __init__(self, opts: OperatorOptions, live: LiveState):
        self.opts, self.live = opts, live
        self.manager: Any = None
        self._tasks: list[asyncio.Task] = []
        self._web: WebView | None = None
        self.url: str | None = None

    async def __aenter__(self) -> OperatorConsole:
        quiet_mavsdk(self.opts.verbose)
        if self.opts.web is not None:
            from .web import WebView, read_token

            token = self.opts.token or read_token(None)
            self._web = WebView(self.live, *self.opts.web, token, self._command)
            self.url = await self._web.start()
            log.warning("web view: %s  (command token: %s)", self.url, token)
        if self.opts.status:
            self._tasks.append(asyncio.create_task(StatusLine(self.live).run()))
        return self

    def attach(self, manager: MissionManager) -> None:
        """The manager exists once the vehicles answered (made with this console's ``live``): commands and
        vehicle reports go through it."""
        self.manager = manager
        self._tasks.append(asyncio.create_task(self._feed()))

    async def _feed(self) -> None:
        while True:
            if self.manager is not None:
                self.live.update_vehicles(self.manager.vehicle_reports())
                self.live.update_peers(self.manager.peer_reports())
            await asyncio.sleep(FEED_S)

    async def _command(self, action: str) -> str:
        if self.manager is None:
            return "no vehicles connected yet: nothing to command"
        return await self.manager.operator(action)

    async def __aexit__(self, *exc: object) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        if self.manager is not None:
            self.live.update_vehicles(self.manager.vehicle_reports())
        if self._web is not None:
            await self._web.stop()

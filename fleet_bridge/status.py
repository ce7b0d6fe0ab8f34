"""The terminal status line of `demo` and `fly`: time, J/J0, vehicles airborne, modes, link warnings.

On a terminal the line is rewritten in place once a second; into a file or a
pipe it is a plain line every ``plain_period`` seconds, so logs stay readable.
"""
from __future__ import annotations

import asyncio
import sys
from collections import Counter
from typing import TextIO

from .live import LiveState

STALE_S = 2.0       # a vehicle silent this long is flagged on the line


def status_line(live: LiveState) -> str:
    s = live.snapshot()
    vs = s["vehicles"]
    t = "t -" if s["t"] is None else f"t {s['t']:6.1f} s"
    j = "J/J0 -" if s["J_fraction"] is None else f"J/J0 {100 * s['J_fraction']:5.1f} %"
    up = sum(1 for v in vs if v["armed"] and (v["alt"] or 0.0) > 1.0)
    modes = ", ".join(f"{m} x{k}" if k > 1 else m for m, k in Counter(f"{v['phase']} {v['mode']}" for v in vs
                                                                      ).items()) or "-"
    stale = [f"{v['id']} silent {v['link_age_s']:.0f} s" for v in vs if v["link_age_s"] > STALE_S]
    line = f"{t} | {j} | airborne {up}/{len(vs)} | {modes}"
    if stale:
        line += " | link: " + ", ".join(stale)
    if s["finished"]:
        line += f" | {s['finished']}"
    return line


class StatusLine:
    def __init__(self, live: LiveState, stream: TextIO | None = None, period: float = 1.0,
                 plain_period: float = 10.0):
        self.live = live
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.period = period if self.tty else plain_period
        self._width = 0

    def show(self) -> None:
        line = status_line(self.live)
        if self.tty:
            self.stream.write("\r" + line.ljust(self._width))
            self._width = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    async def run(self) -> None:
        try:
            while True:
                await asyncio.sleep(self.period)
                self.show()
        except asyncio.CancelledError:
            if self.tty and self._width:
                self.stream.write("\n")
                self.stream.flush()
            raise

"""A UDP relay between the bridge and one autopilot that can drop everything for a while: a radio link that
fades out and comes back."""
from __future__ import annotations

import socket
import threading
import time


class LinkRelay:
    """The autopilot sends to ``vehicle_port`` (PX4 SITL instance i: 14540 + i); the bridge listens on
    ``bridge_port`` and its replies go back to wherever the autopilot sent from. ``drop(seconds)`` loses
    every datagram both ways for that long; ``drop(seconds, up=False)`` only the bridge's to the autopilot (a
    ground station's transmitter failing, its receiver not)."""

    def __init__(self, vehicle_port: int, bridge_port: int):
        self.bridge = ("127.0.0.1", bridge_port)
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)       # the autopilot's side
        self.up.bind(("127.0.0.1", vehicle_port))
        self.down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # the bridge's side
        self.down.bind(("127.0.0.1", 0))
        for s in (self.up, self.down):
            s.settimeout(0.05)
        self.vehicle: tuple[str, int] | None = None
        self.dropping_until = 0.0
        self.dropping_up = True          # the autopilot's datagrams to the bridge dropped too
        self.dropped = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._pump, args=(a, b), daemon=True)
                         for a, b in ((self.up, self.down), (self.down, self.up))]

    def drop(self, seconds: float, up: bool = True) -> None:
        self.dropping_until, self.dropping_up = time.monotonic() + seconds, up

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                data, addr = src.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            if src is self.up:
                self.vehicle = addr
            if time.monotonic() < self.dropping_until and (src is self.down or self.dropping_up):
                self.dropped += 1
                continue
            target = self.bridge if src is self.up else self.vehicle
            if target is not None:
                dst.sendto(data, target)

    def __enter__(self) -> LinkRelay:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.up.close()
        self.down.close()

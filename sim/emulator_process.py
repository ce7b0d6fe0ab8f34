"""The emulated fleet in a process of its own, as autopilots are.

In the bridge's process the vehicles share its core and its event loop: 20
vehicles at the demo's 2.5x and the bridge saturated one core, the vehicles
fell behind real time by bursts and were lost or met (measured). Here they run
on the other core, and a stall of the bridge no longer stops their clocks, as it
would not stop PX4's. ``async with EmulatorProcess(n, **EmulatedFleet options)``;
the vehicles stop when the bridge's end of the pipe closes, also when the bridge
dies.
"""
from __future__ import annotations

import asyncio
import multiprocessing
import signal
from multiprocessing.connection import Connection
from typing import Any

from mission.errors import InputError

from .emulator import EmulatedFleet

START_TIMEOUT_S = 60.0       # a cold start imports and loads the compiled kernels from numba's cache


class EmulatorProcess:
    def __init__(self, n: int, **options: Any):
        self.n, self.options = n, options
        self.ports: list[int] = []
        self._conn: Connection | None = None
        self._proc: multiprocessing.process.BaseProcess | None = None

    async def __aenter__(self) -> EmulatorProcess:
        ctx = multiprocessing.get_context("spawn")      # no fork of the bridge's threads and sockets
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(self.n, self.options, child), daemon=True,
                                 name="fleet-bridge-emulator")
        self._proc.start()
        child.close()
        reply = await asyncio.get_running_loop().run_in_executor(None, self._started)
        if isinstance(reply, str):
            await self.__aexit__()
            raise InputError(reply)
        self.ports = reply
        return self

    def _started(self) -> list[int] | str:
        assert self._conn is not None and self._proc is not None
        if not self._conn.poll(START_TIMEOUT_S):
            return f"the emulator process did not start in {START_TIMEOUT_S:.0f} s"
        try:
            return self._conn.recv()
        except EOFError:
            return f"the emulator process exited at start (exit code {self._proc.exitcode})"

    async def __aexit__(self, *exc: object) -> None:
        if self._conn is not None:
            self._conn.close()                           # the vehicles stop on its end of file
        if self._proc is not None:
            proc = self._proc
            await asyncio.get_running_loop().run_in_executor(None, proc.join, 10.0)
            if proc.is_alive():
                proc.kill()
                proc.join()


def _serve(n: int, options: dict, conn: Connection) -> None:
    # Ctrl-C reaches the whole process group, and it is the bridge's: it lands the vehicles, which fly on meanwhile
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    asyncio.run(_fly(n, options, conn))


async def _fly(n: int, options: dict, conn: Connection) -> None:
    try:
        fleet = await EmulatedFleet(n, **options).start()
    except InputError as e:
        conn.send(str(e))
        return
    try:
        conn.send(fleet.ports())
        gone = asyncio.Event()
        asyncio.get_running_loop().add_reader(conn.fileno(), gone.set)
        await gone.wait()
    finally:
        await fleet.stop()

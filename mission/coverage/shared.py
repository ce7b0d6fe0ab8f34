"""One field flown by several bridges: what each has told the others of the exposure its drones added.

With the exact update psi = psi0 exp(-E), E the exposure (delta l dt summed) of every drone that looked at
the cell, so the field's psi is psi0 exp(-(E_own + sum over peers E_peer)) whatever order the reports come
in. A peer sends its exposure as deltas (numbered, within an epoch: one run of its bridge process) and, now
and then, its whole cumulative exposure (a snapshot). A ledger per peer keeps what has been merged into psi
so that nothing is counted twice: a duplicated delta is dropped, a snapshot brings only what the lost
deltas carried, and a peer that resumed after a crash (a new epoch, counting from the exposure it saved)
is merged from the larger of what was known and what it restarted from.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Merge:
    """What one report adds to psi: exposure at cells (none: nothing new)."""

    cells: np.ndarray
    exposure: np.ndarray

    @property
    def empty(self) -> bool:
        return self.cells.size == 0


_NOTHING = Merge(np.zeros(0, np.int64), np.zeros(0))


@dataclass
class PeerLedger:
    """One peer bridge's exposure as merged here."""

    size: int
    epoch: int = -1                     # the peer's current run; older runs' reports are stale
    applied: np.ndarray = field(init=False)    # exposure of this peer merged into psi so far
    floor: np.ndarray = field(init=False)      # what earlier epochs (or this one's start) were known to hold
    snap_seq: int = -1                  # the last snapshot's sequence number in this epoch ...
    snap: np.ndarray = field(init=False)       # ... and the epoch's own exposure up to it
    pending: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)   # deltas after it
    duplicates: int = 0
    stale: int = 0

    def __post_init__(self) -> None:
        self.applied = np.zeros(self.size)
        self.floor = np.zeros(self.size)
        self.snap = np.zeros(self.size)

    def _epoch(self, epoch: int) -> bool:
        """False: a report from an earlier run of the peer. A later run starts from what is known."""
        if epoch < self.epoch:
            self.stale += 1
            return False
        if epoch > self.epoch:
            self.epoch = epoch
            self.floor = self.applied.copy()
            self.snap = np.zeros(self.size)
            self.snap_seq = -1
            self.pending = {}
        return True

    def delta(self, epoch: int, seq: int, cells: np.ndarray, exposure: np.ndarray) -> Merge:
        """A numbered delta: merged once, whatever the order and however often it comes."""
        if not self._epoch(epoch):
            return _NOTHING
        if seq <= self.snap_seq or seq in self.pending:
            self.duplicates += 1
            return _NOTHING
        cells = np.asarray(cells, np.int64)
        exposure = np.asarray(exposure, float)
        self.pending[seq] = (cells, exposure)
        np.add.at(self.applied, cells, exposure)
        return Merge(cells, exposure)

    def snapshot(self, epoch: int, seq: int, base: np.ndarray, cumulative: np.ndarray) -> Merge:
        """The peer's whole exposure: ``base`` (what its run started from) plus ``cumulative`` (what it added
        in this epoch up to delta ``seq``). Adds what the lost deltas held, and no more."""
        if not self._epoch(epoch):
            return _NOTHING
        if seq < self.snap_seq:
            self.stale += 1
            return _NOTHING
        self.floor = np.maximum(self.floor, base)
        self.pending = {k: v for k, v in self.pending.items() if k > seq}
        self.snap, self.snap_seq = np.asarray(cumulative, float).copy(), seq
        total = self.floor + self.snap
        for cells, exposure in self.pending.values():
            np.add.at(total, cells, exposure)
        more = np.maximum(total - self.applied, 0.0)
        cells = np.flatnonzero(more > 0.0)
        self.applied[cells] += more[cells]
        return Merge(cells, more[cells])


@dataclass
class OwnExposure:
    """This bridge's exposure as told to the others: what it sends next, and the snapshot's parts."""

    exposed: np.ndarray                 # the state's own exposure (ImportanceState.track_exposure), live
    base: np.ndarray                    # what this epoch started from (a resumed run's saved exposure)
    sent: np.ndarray = field(init=False)     # what the deltas so far carried (as rounded for the wire)
    seq: int = -1
    threshold: float = 1e-6             # smaller per-cell exposures wait for a later delta or the next snapshot

    def __post_init__(self) -> None:
        self.sent = self.base.copy()

    def delta(self) -> tuple[int, np.ndarray, np.ndarray]:
        """The next delta: its number, cells and exposure (float32 on the wire, so sent adds what was sent)."""
        more = self.exposed - self.sent
        cells = np.flatnonzero(more >= self.threshold)
        values = more[cells].astype(np.float32)
        over = values.astype(float) > more[cells]          # rounded up: down instead, never more than seen
        values[over] = np.nextafter(values[over], np.float32(0))
        self.sent[cells] += values
        self.seq += 1
        return self.seq, cells, values

    def snapshot(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(the last delta's number, base, this epoch's exposure up to now): the deltas up to it and what was
        still too small to send, which later deltas then leave out."""
        self.sent = self.exposed.copy()
        return self.seq, self.base, self.sent - self.base

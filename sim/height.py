"""The height a PX4 SIH vehicle reports, as against the one it flies: the emulator's stand-in for its
estimator."""
from __future__ import annotations

import math

import numpy as np


class HeightEstimate:
    """The error of the height PX4 SIH's estimator reports, measured on 40 m lanes at 5 m/s (README): its
    local z wanders from where the vehicle holds it, smoothly (0.08 m at most between messages 48 ms apart;
    std 0.48 m, correlation 0.46 after 2 s), modelled as an Ornstein-Uhlenbeck error low-passed once, both
    with time constant WANDER_TAU_S, std 0.1 m per m/s of horizontal speed; and GLOBAL_POSITION_INT's
    altitude sits off the local one by an offset that stays put and jumps about 1.2 times a second (std
    0.52 m, within +-1.6 m; jumps of up to 2.6 m). Seeded per vehicle."""

    WANDER_PER_MS, WANDER_TAU_S = 0.1, 1.25
    JUMP_RATE, JUMP_STD, JUMP_MAX = 1.2, 0.55, 1.6

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self._drive = 0.0         # the OU error before the low-pass
        self.local = 0.0          # m the reported local height is above the vehicle's own
        self.global_offset = 0.0  # m the reported global altitude is above the reported local height

    def step(self, dt: float, speed: float) -> None:
        a = math.exp(-dt / self.WANDER_TAU_S)
        # the low-pass halves the OU's variance: its std is sqrt(2) times the wander's
        std = math.sqrt(2.0) * self.WANDER_PER_MS * speed
        self._drive = a * self._drive + std * math.sqrt(1 - a * a) * self.rng.standard_normal()
        self.local += (self._drive - self.local) * (1 - a)
        if self.rng.random() < self.JUMP_RATE * dt:
            self.global_offset = float(np.clip(self.JUMP_STD * self.rng.standard_normal(), -self.JUMP_MAX,
                                               self.JUMP_MAX))

"""Where a PX4 SIH vehicle says it is, as against where it flies: the emulator's stand-in for its estimator."""
from __future__ import annotations

import numpy as np

from mission.vehicle.response import WANDER_PER_MS, WANDER_TAU_S, LowPassedOU


class Estimate:
    """The errors of what PX4 SIH's estimator reports (README, issue 26), seeded per vehicle:

    - its local height wanders from where the vehicle holds it, smoothly (0.08 m at most between messages
      48 ms apart; std 0.48 m, correlation 0.46 after 2 s, on 40 m lanes at 5 m/s): time constant
      HEIGHT_TAU_S, std 0.1 m per m/s of horizontal speed;
    - GLOBAL_POSITION_INT's altitude sits off the local one by an offset that stays put and jumps about 1.2
      times a second (std 0.52 m, within +-1.6 m; jumps of up to 2.6 m);
    - its horizontal position wanders off the integral of the velocity it reports (the orchard's lanes at
      4 m/s: std of the change over 1, 2, 5, 10, 20 and 40 s 0.22, 0.43, 0.90, 1.25, 1.58 and 1.76 m per
      axis): time constant 5 s, std 0.29 m per m/s (1.18 m at 4 m/s) fits all six within 5 %
      (mission.vehicle.response.WANDER_*: flights are planned with it too). Measured on lanes only: hovering it is
      taken to be still, as the height's is.
    """

    HEIGHT_PER_MS, HEIGHT_TAU_S = 0.1, 1.25
    JUMP_RATE, JUMP_STD, JUMP_MAX = 1.2, 0.55, 1.6

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self._height = LowPassedOU(self.HEIGHT_TAU_S, (1,))
        self._horizontal = LowPassedOU(WANDER_TAU_S, (2,))
        self.global_offset = 0.0  # m the reported global altitude is above the reported local height

    @property
    def local(self) -> float:
        """m the reported local height is above the vehicle's own."""
        return float(self._height.value[0])

    @property
    def north_east(self) -> np.ndarray:
        """m the reported position is off the vehicle's own, north and east."""
        return self._horizontal.value

    def step(self, dt: float, speed: float) -> None:
        self._height.step(dt, self.HEIGHT_PER_MS * speed, self.rng.standard_normal(1))
        self._horizontal.step(dt, WANDER_PER_MS * speed, self.rng.standard_normal(2))
        if self.rng.random() < self.JUMP_RATE * dt:
            self.global_offset = float(np.clip(self.JUMP_STD * self.rng.standard_normal(), -self.JUMP_MAX,
                                               self.JUMP_MAX))

"""Where a PX4 SIH vehicle says it is, as against where it flies: the emulator's stand-in for its estimator."""
from __future__ import annotations

import numpy as np

from mission.vehicle.response import WANDER_PER_MS, WANDER_TAU_S, LowPassedOU


class Estimate:
    """The errors of what PX4 SIH reports (README, issue 26), seeded per vehicle:

    - its local height estimate wanders off the vehicle's height, slowly: PX4's ULog ground truth on the
      orchard's lanes at 3-4 m/s gave an estimate-minus-truth std of 0.22-0.34 m, changing by 0.13-0.16 m
      (std) over 2 s: time constant HEIGHT_TAU_S, std HEIGHT_PER_MS per m/s of horizontal speed. (Fitted
      before as 0.48 m and 1.25 s against HOME_POSITION z, which PX4 itself was moving: next item.) PX4's
      position loops hold the estimate, so the vehicle's own height is what wanders;
    - PX4 corrects home's altitude for 120 s after take-off (commander's HomePosition, COM_HOME_EN: GNSS
      against baro), HOME_POSITION's altitude and local z moving together: on SIH every 2 s three times in
      four, to a shift of 0.60 m on average (std 0.46 m, within -0.74..1.68 m; three vehicles). A mission's
      altitudes above home move with it;
    - GLOBAL_POSITION_INT's relative_alt sits off the local height above home by an offset that stays put and
      jumps about 1.2 times a second (std 0.52 m, within +-1.6 m; jumps of up to 2.6 m), as the GNSS altitude
      does (GPS_RAW_INT). Its ``alt`` does not: PX4's global position is its local one moved to the origin
      (alt + LOCAL_POSITION_NED z = GPS_GLOBAL_ORIGIN's altitude within 0.02 m, std 0.002-0.016 m, in six
      SIH tlogs);
    - before its first arming PX4 sets home from the GNSS altitude (HOME_POSITION z 0, its altitude off the
      origin's by -1.09..+0.85 m in those six tlogs); at arming it sets it from the estimate;
    - its horizontal position wanders off the integral of the velocity it reports (the orchard's lanes at
      4 m/s: std of the change over 1, 2, 5, 10, 20 and 40 s 0.22, 0.43, 0.90, 1.25, 1.58 and 1.76 m per
      axis): time constant 5 s, std 0.29 m per m/s (1.18 m at 4 m/s) fits all six within 5 %
      (mission.vehicle.response.WANDER_*: flights are planned with it too). Measured on lanes only: hovering it is
      taken to be still, as the height's is.
    """

    HEIGHT_PER_MS, HEIGHT_TAU_S = 0.075, 3.4
    HOME_WINDOW_S, HOME_PERIOD_S, HOME_CHANCE = 120.0, 2.0, 0.75
    HOME_SHIFT_MEAN, HOME_SHIFT_STD, HOME_SHIFT_MAX = 0.60, 0.46, 1.9
    JUMP_RATE, JUMP_STD, JUMP_MAX = 1.2, 0.55, 1.6

    def __init__(self, sysid: int, seed: int = 0):
        """The errors of vehicle ``sysid``; another ``seed`` is another flight of the same vehicle. The estimate
        makes a chaotic flight differ: on the probe mission six seeds gave J(40) 0.055-0.230 (README)."""
        self.rng = np.random.default_rng(sysid if seed == 0 else [seed, sysid])
        self._height = LowPassedOU(self.HEIGHT_TAU_S, (1,))
        self._horizontal = LowPassedOU(WANDER_TAU_S, (2,))
        self.global_offset = 0.0  # m the GNSS altitude (and relative_alt) is above the reported local height
        self.home_from_gnss = True   # home not yet set from the estimate (before the first arming)
        self.home_shift = 0.0     # m PX4 has moved home's altitude up since it set home
        self._home_due = 0.0      # s after take-off of its next correction

    @property
    def local(self) -> float:
        """m the reported local height is above the vehicle's own."""
        return float(self._height.value[0])

    @property
    def north_east(self) -> np.ndarray:
        """m the reported position is off the vehicle's own, north and east."""
        return self._horizontal.value

    def step(self, dt: float, speed: float, since_takeoff: float | None = None) -> None:
        """One step of ``dt`` at ``speed`` (m/s horizontal); ``since_takeoff``: s since it left the ground
        (None: on the ground, where home's altitude is set afresh at arming)."""
        self._height.step(dt, self.HEIGHT_PER_MS * speed, self.rng.standard_normal(1))
        self._horizontal.step(dt, WANDER_PER_MS * speed, self.rng.standard_normal(2))
        if self.rng.random() < self.JUMP_RATE * dt:
            self.global_offset = float(np.clip(self.JUMP_STD * self.rng.standard_normal(), -self.JUMP_MAX,
                                               self.JUMP_MAX))
        if since_takeoff is None:
            self._home_due = self.HOME_PERIOD_S
        elif since_takeoff >= self._home_due and self._home_due <= self.HOME_WINDOW_S:
            self._home_due += self.HOME_PERIOD_S
            if self.rng.random() < self.HOME_CHANCE:
                self.home_shift = float(np.clip(self.HOME_SHIFT_MEAN + self.HOME_SHIFT_STD * self.rng.standard_normal(),
                                                -self.HOME_SHIFT_MAX, self.HOME_SHIFT_MAX))

    def home_set(self) -> None:
        """PX4 set home afresh (where the vehicle arms, or where it landed): the corrections start from there."""
        self.home_shift = 0.0
        self.home_from_gnss = False

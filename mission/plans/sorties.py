"""How much coverage one battery flies, and into how many sorties a mission splits.

A sortie spends part of its battery on the ground-to-z_c climb and the landing;
the rest, down to the reserve the vehicle must land with, is coverage time.
The fleet flies a sortie as long as its weakest battery allows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

SPOOLUP_S = 5.0     # s from the arm command to climbing (PX4: arming, spool-up, take-off ramp)
SETTLE_S = 5.0      # s at the end of a sortie: the landing detector and disarming, plus a margin


def overhead_s(z_c: float, climb_mps: float, land_mps: float) -> float:
    """Flight time a sortie spends outside coverage: spool-up, the climb to z_c, the landing from it."""
    return SPOOLUP_S + z_c / climb_mps + z_c / land_mps + SETTLE_S


@dataclass(frozen=True)
class SortiePlan:
    coverage_s: float       # coverage still to fly
    endurance_s: float      # flight time of the weakest battery down to the reserve
    overhead_s: float       # take-off and landing, each sortie
    weakest: int            # the vehicle with that battery (system id)

    @property
    def per_sortie_s(self) -> float:
        """Coverage each sortie flies (<= 0: a battery that cannot even take off and land)."""
        return self.endurance_s - self.overhead_s

    @property
    def sorties(self) -> int:
        if self.per_sortie_s <= 0:
            return 0
        return max(1, math.ceil(self.coverage_s / self.per_sortie_s - 1e-9))

    def describe(self) -> str:
        if self.per_sortie_s <= 0:
            return (f"vehicle {self.weakest}'s battery flies {self.endurance_s:.0f} s to the reserve, less than the "
                    f"{self.overhead_s:.0f} s a take-off and landing take")
        return (f"{self.coverage_s:.0f} s of coverage to fly; the weakest battery (vehicle {self.weakest}) flies "
                f"{self.endurance_s:.0f} s to the reserve, {self.overhead_s:.0f} s of it take-off and landing: "
                f"{self.sorties} sortie(s) of up to {self.per_sortie_s:.0f} s of coverage")


def plan(coverage_s: float, endurance_s: dict[int, float], overhead: float) -> SortiePlan | None:
    """The plan for the vehicles' endurances (system id: s to the reserve); None when none is known."""
    if not endurance_s:
        return None
    weakest = min(endurance_s, key=lambda k: endurance_s[k])
    return SortiePlan(coverage_s, endurance_s[weakest], overhead, weakest)

"""The parameter protocol as PX4 answers it: every parameter of mission.vehicle.px4.PARAMS listed, read and set,
integers encoded bytewise in the float field, out-of-range values refused (echoed unchanged)."""
from __future__ import annotations

import math
import struct
from typing import Any

from pymavlink.dialects.v20 import common as mav

from mission.vehicle.px4 import INT, PARAMS, RANGES

from .vehicle import Vehicle


def param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "ignore")
    return raw.split("\x00")[0]


class ParamServer:
    def __init__(self, tx: mav.MAVLink, model: Vehicle):
        self.tx, self.model = tx, model

    def request_list(self, _m: Any) -> None:
        for i, name in enumerate(PARAMS):
            self._value(name, i)

    def read(self, m: Any) -> None:
        names = list(PARAMS)
        wanted = param_name(m.param_id) if m.param_index < 0 else (
            names[m.param_index] if m.param_index < len(names) else None)
        if wanted in PARAMS:
            self._value(wanted, names.index(wanted))

    def set(self, m: Any) -> None:
        name = param_name(m.param_id)
        if name in PARAMS:
            value = m.param_value
            if PARAMS[name][1] == INT:
                value = struct.unpack("<i", struct.pack("<f", value))[0]
            lo, hi = RANGES.get(name, (0.0, math.inf))
            if math.isfinite(value) and lo <= value <= hi:
                self.model.params[name] = value
            self._value(name, list(PARAMS).index(name))

    def _value(self, name: str, index: int) -> None:
        value, kind = self.model.params[name], PARAMS[name][1]
        if kind == INT:     # PX4 encodes integers bytewise in the float field
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            ptype = mav.MAV_PARAM_TYPE_INT32
        else:
            wire, ptype = float(value), mav.MAV_PARAM_TYPE_REAL32
        self.tx.param_value_send(name.encode(), wire, ptype, len(PARAMS), index)

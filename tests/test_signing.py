"""MAVLink 2 signing end to end: the key file, a signed emulator that ignores unsigned commands, and a signed
flight that a spoofer (unsigned, or with another key, even from the vehicle's own address) cannot touch."""
import asyncio
import hashlib

import pytest
from pymavlink.dialects.v20 import common as mav

from fleet_bridge.flight import FlyRequest, fly, make_link, start_homes
from fleet_bridge.mavlink_link import MavlinkLink
from fleet_bridge.signing import read_key, secure
from mission.config import FlightConfig
from mission.errors import InputError
from sim.emulator import EmulatedFleet

from .conftest import free_udp_base
from .test_bridge import Wire, events, small_mission, spoof_vehicle_1

KEY = bytes(range(32))


def test_a_key_file_holds_hex_or_a_passphrase(tmp_path, caplog):
    f = tmp_path / "key"
    f.write_text(KEY.hex() + "\n")
    f.chmod(0o600)
    assert read_key(f) == KEY and not caplog.records
    f.write_text("orchard secret\n")
    f.chmod(0o644)
    assert read_key(f) == hashlib.sha256(b"orchard secret").digest()       # MAVProxy's `signing setup`
    assert "can be read by other users" in caplog.text
    f.write_text("  \n")
    with pytest.raises(InputError, match="empty"):
        read_key(f)
    with pytest.raises(InputError, match="cannot read"):
        read_key(tmp_path / "missing")


def test_mavsdk_says_it_cannot_sign():
    with pytest.raises(InputError, match="MAVSDK has no MAVLink signing"):
        make_link("udpin://0.0.0.0:14540", "mavsdk", None, None, KEY)


async def test_a_signed_vehicle_obeys_only_signed_commands():
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, signing_key=KEY) as fleet:
        v = fleet.vehicles[0]
        plain = Wire(v.port)                               # an unsigned ground station: ARM, twice
        enc = mav.MAVLink(plain, srcSystem=255, srcComponent=190)
        for _ in range(2):
            enc.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            await asyncio.sleep(0.2)
        other = mav.MAVLink(plain, srcSystem=255, srcComponent=190)
        secure(other, hashlib.sha256(b"another key").digest())        # signed, with the wrong key
        other.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        await asyncio.sleep(0.3)
        plain.sock.close()
        assert not v.model.armed and v.stats.unsigned_refused >= 3
        ln = MavlinkLink(f"udpin://0.0.0.0:{base}", signing_key=KEY)   # the bridge, with the key
        await ln.connect()
        try:
            await ln.arm()
            assert v.model.armed and ln.state.gps_ok                 # its telemetry is believed, signed
            await ln.disarm()
        finally:
            await ln.close()


async def test_a_bridge_with_the_key_believes_nothing_unsigned_even_from_the_vehicles_address():
    """The vehicle's own address is pinned, yet a message from it without a valid signature is dropped and
    counted (signing is what protects where an attacker can send from the vehicle's address or port)."""
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, signing_key=KEY):
        ln = MavlinkLink(f"udpin://0.0.0.0:{base}", signing_key=KEY)
        await ln.connect()
        try:
            peer, before, t = ln.peer, ln.untrusted, ln.state.t
            unsigned = mav.MAVLink(None, srcSystem=1, srcComponent=1)
            wrong_key = mav.MAVLink(None, srcSystem=1, srcComponent=1)
            secure(wrong_key, hashlib.sha256(b"another key").digest())
            for enc in (unsigned, wrong_key):     # a far position 10,000 s ahead
                msg = enc.global_position_int_encode(10_000_000, 0, 0, 500_000, 10_000, 0, 0, 0, 0)
                ln.datagram_received(msg.pack(enc), peer)
            assert ln.untrusted == before + 2
            assert ln.state.t is not None and ln.state.t < 1000 and abs(ln.state.t - t) < 5
        finally:
            await ln.close()


async def test_a_signed_flight_completes_while_a_spoofer_sends_unsigned(tmp_path):
    m = small_mission()
    base = free_udp_base(3)
    async with EmulatedFleet(3, base_port=base, homes=start_homes(m), speed_factor=2.0, signing_key=KEY) as fleet:
        task = asyncio.get_running_loop().create_task(spoof_vehicle_1(fleet, base, 40))   # the bridge's port
        s = await fly(FlyRequest(m, [f"udpin://0.0.0.0:{base + i}" for i in range(3)], tmp_path, "pymavlink",
                                 settings=FlightConfig(end_fraction=0.0, time_limit=15.0), signing_key=KEY,
                                 accept_risk=True))
        await task
        assert all(v.model.landed and not v.model.armed for v in fleet.vehicles)
    kinds = [e["event"] for e in events(tmp_path)]
    assert s["outcome"] == "completed" and "untrusted_sender" in kinds and "position_rejected" not in kinds
    assert KEY.hex() not in "".join(p.read_text(errors="ignore") for p in tmp_path.rglob("*") if p.is_file()
                                    and p.suffix in (".toml", ".json", ".jsonl", ".csv"))

"""One field, several bridges: the exposure ledgers under lost, duplicated and reordered reports, the wire
format, and what a receiving bridge refuses."""
import json

import numpy as np
import pytest

from fleet_bridge.share import FieldShare, grid_key, pack, unpack
from mission.config import ShareConfig
from mission.coverage.grid import Grid
from mission.coverage.importance import ImportanceState
from mission.coverage.shared import OwnExposure, PeerLedger

SIZE = 400


def sender(rng, ticks=60):
    """A peer's exposure growing tick by tick, and the deltas and snapshots it sends (numbered)."""
    own = OwnExposure(np.zeros(SIZE), np.zeros(SIZE))
    msgs = []
    for k in range(ticks):
        cells = rng.choice(SIZE, 30, replace=False)
        np.add.at(own.exposed, cells, rng.exponential(1e-2, 30))
        own.exposed[rng.integers(SIZE)] += 1e-8           # too small to send at once: left for the snapshot
        seq, c, v = own.delta()
        msgs.append(("delta", seq, c, v.astype(float)))
        if k % 10 == 9:
            seq, base, cum = own.snapshot()
            msgs.append(("snapshot", seq, base.copy(), cum.copy()))
    return own, msgs


def feed(led, msgs, epoch=1):
    got = np.zeros(SIZE)
    for m in msgs:
        r = led.delta(epoch, m[1], m[2], m[3]) if m[0] == "delta" else led.snapshot(epoch, m[1], m[2], m[3])
        np.add.at(got, r.cells, r.exposure)
    return got


def test_lost_duplicated_and_reordered_reports_merge_to_exactly_what_was_seen(rng):
    own, msgs = sender(rng)
    ugly = [m for m in msgs if m[0] == "snapshot" or rng.random() > 0.3]      # 30 % of the deltas lost
    ugly += [ugly[i] for i in rng.integers(0, len(ugly), 40)]                  # duplicates
    order = rng.permutation(len(ugly))
    # reordered, but the last snapshot is the last message (what a retained snapshot gives a late reader)
    last = max(i for i, m in enumerate(ugly) if m[0] == "snapshot")
    order = np.r_[order[order != last], last]
    led = PeerLedger(SIZE)
    got = feed(led, [ugly[i] for i in order])
    assert np.allclose(got, own.exposed, rtol=1e-6, atol=1e-12)    # nothing lost, nothing counted twice
    assert np.allclose(led.applied, got)
    assert led.duplicates > 0


def test_deltas_alone_carry_everything_above_the_threshold(rng):
    own, msgs = sender(rng)
    got = feed(PeerLedger(SIZE), [m for m in msgs if m[0] == "delta"])
    assert np.all(got <= own.exposed + 1e-9)
    assert np.abs(got - own.exposed).max() < 1e-6 * 10     # only the sub-threshold crumbs wait for a snapshot


def test_a_resumed_peer_is_merged_from_the_most_that_was_known(rng):
    own, msgs = sender(rng)
    led = PeerLedger(SIZE)
    feed(led, msgs)                                   # epoch 1 up to its crash
    before = led.applied.copy()
    saved = own.exposed.copy() * 0.9                  # the run directory's older state
    resumed = OwnExposure(saved.copy(), saved.copy())
    cells = np.arange(10)
    resumed.exposed[cells] += 0.5
    seq, c, v = resumed.delta()
    r1 = led.delta(2, seq, c, v)
    seq, base, cum = resumed.snapshot()
    r2 = led.snapshot(2, seq, base, cum)
    total = np.zeros(SIZE)
    for r in (r1, r2):
        np.add.at(total, r.cells, r.exposure)
    # what epoch 2 added is merged; what it restarted from (less than known) is not merged again
    assert np.allclose(total[cells], 0.5, rtol=1e-6)
    assert np.allclose(led.applied, before + np.where(np.isin(np.arange(SIZE), cells), 0.5, 0.0), rtol=1e-6)
    # epoch 1 speaking again (a late message) is stale
    assert led.delta(1, 999, np.array([3]), np.array([1.0])).empty and led.stale == 1


def test_wire_format_round_trips_and_refuses_what_does_not_fit_the_grid():
    cells, values = np.array([5, 2, 399]), np.array([0.25, 1.5, 1e-3])
    c, v = unpack(pack(cells, values, np.float64), SIZE)
    assert list(c) == [2, 5, 399] and np.allclose(v, [1.5, 0.25, 1e-3])
    with pytest.raises(ValueError, match="outside"):
        unpack(pack(np.array([400]), np.array([1.0])), SIZE)
    with pytest.raises(ValueError, match="negative"):
        unpack(pack(np.array([1]), np.array([-1.0])), SIZE)
    bad = pack(cells, values)
    bad["n"] = 2
    with pytest.raises(ValueError, match="bytes"):
        unpack(bad, SIZE)


def _share(bridge="a"):
    grid = Grid(0.0, 0.0, 1.0, 1.0, 20, 20)
    state = ImportanceState(grid, np.ones(grid.size), 5.0)
    cfg = ShareConfig(broker="127.0.0.1", mission_id="f1", bridge=bridge)
    from fleet_bridge.mqtt import BrokerSettings
    return FieldShare(cfg, BrokerSettings("127.0.0.1"), state, grid), state, grid


def test_a_receiver_refuses_a_sender_that_lies_and_merges_the_rest():
    share, state, grid = _share()
    head = {"v": 1, "bridge": "b", "epoch": 7, "grid": grid_key(grid)}
    tick = {**head, "tick": 0, "t": 1.0, "vehicles": [{"sysid": 1, "x": 3.0, "y": 4.0, "vx": 1.0, "vy": 0.0, "z": 10.0,
                                                        "observing": True, "airborne": True}],
            "exposure": {"seq": 0, **pack(np.array([0, 1]), np.array([0.5, 1.0]))}}
    topic = "fleet-bridge/v1/share/f1/b/tick"
    share.receive("fleet-bridge/v1/share/f1/c/tick", json.dumps(tick).encode())        # not who it says it is
    share.receive(topic, json.dumps({**tick, "grid": "0" * 16}).encode())               # another field's grid
    share.receive(topic, json.dumps({**tick, "vehicles": [{"sysid": 1}]}).encode())     # schema
    share.receive(topic, b"\xff not json")
    share.receive(topic, json.dumps({**tick, "exposure": {"seq": 1, **pack(np.array([999]), np.array([1.0]))}}).encode())
    share.receive("fleet-bridge/v1/share/f1/a/tick", json.dumps({**tick, "bridge": "a"}).encode())   # our echo
    assert share.stats.invalid == 4 and len(share.inbox) == 1
    share.receive(topic, json.dumps(tick).encode())
    share.receive(topic, json.dumps(tick).encode())                                   # duplicated
    events = share.merge()
    kinds = [k for k, _ in events]
    assert kinds.count("share_peer_joined") == 1 and "share_invalid" in kinds        # the cells off the grid
    assert np.isclose(state.psi[0], np.exp(-0.5)) and np.isclose(state.psi[1], np.exp(-1.0))
    assert np.isclose(state.J, state.psi.sum())
    live, silent = share.neighbours()
    assert [v.name for v in live] == ["b:1"] and not silent
    assert share.peers["b"].ledger.duplicates == 1


def test_a_peer_that_falls_silent_is_reported_lost_and_kept_clear_of():
    share, _, grid = _share()
    tick = {"v": 1, "bridge": "b", "epoch": 7, "grid": grid_key(grid), "tick": 0, "t": 1.0,
            "vehicles": [{"sysid": 2, "x": 3.0, "y": 4.0, "vx": 0.0, "vy": 0.0, "z": 10.0, "observing": True,
                          "airborne": True}]}
    share.receive("fleet-bridge/v1/share/f1/b/tick", json.dumps(tick).encode())
    share.merge()
    share.receive("fleet-bridge/v1/share/f1/b/status", json.dumps(
        {"v": 1, "bridge": "b", "epoch": 7, "grid": grid_key(grid), "state": "offline"}).encode())   # its last will
    events = dict(share.merge())
    assert events["share_peer_lost"]["vehicles"] == ["b:2"]
    live, silent = share.neighbours()
    assert not live and [v.name for v, _ in silent] == ["b:2"]
    share.receive("fleet-bridge/v1/share/f1/b/tick", json.dumps({**tick, "tick": 1}).encode())
    assert "share_peer_back" in dict(share.merge())


def test_a_peer_resumed_in_a_new_epoch_is_back_at_its_first_tick():
    """A bridge killed at its tick 140 and resumed counts its ticks afresh in a new epoch: its first report
    (carrying exposure, so its ledger takes the new epoch first) is heard at once, not dropped until its tick
    passes the old one (CI: the other bridge ended 5.7 s after the resume, never seeing it back)."""
    share, _, grid = _share()
    vehicle = {"sysid": 2, "x": 3.0, "y": 4.0, "vx": 0.0, "vy": 0.0, "z": 10.0, "observing": True, "airborne": True}
    old = {"v": 1, "bridge": "b", "epoch": 7, "grid": grid_key(grid), "tick": 140, "t": 7.0, "vehicles": [vehicle]}
    share.receive("fleet-bridge/v1/share/f1/b/tick", json.dumps(old).encode())
    share.merge()
    share.receive("fleet-bridge/v1/share/f1/b/status", json.dumps(
        {"v": 1, "bridge": "b", "epoch": 7, "grid": grid_key(grid), "state": "offline"}).encode())
    assert "share_peer_lost" in dict(share.merge())
    new = {**old, "epoch": 9, "tick": 0, "t": 7.04, "vehicles": [{**vehicle, "x": 5.0}],
           "exposure": {"seq": 0, **pack(np.array([3]), np.array([0.5]))}}
    share.receive("fleet-bridge/v1/share/f1/b/tick", json.dumps(new).encode())
    assert "share_peer_back" in dict(share.merge())
    live, _ = share.neighbours()
    assert [(v.name, v.p[0]) for v in live] == [("b:2", 5.0)]


def test_watch_web_shows_every_bridge_of_a_shared_field_apart():
    """Two bridges whose vehicles both have system ids 1-3, watched together: six vehicles, each named."""
    from fleet_bridge.live import LiveState

    live = LiveState()
    for bridge in ("field.a", "field.b"):
        for sysid in (1, 2, 3):
            live.mqtt(f"fleet-bridge/v1/{bridge}/vehicles/{sysid}/state",
                      {"t": 1.0, "sysid": sysid, "x": float(sysid), "y": 2.0, "phase": "in_coverage"})
        live.mqtt(f"fleet-bridge/v1/{bridge}/coverage", {"t": 1.0, "J": 50.0, "J_fraction": 0.5})
    snap = live.snapshot()
    assert sorted(v["id"] for v in snap["vehicles"]) == [1, 2, 3, 101, 102, 103]
    assert {v["name"] for v in snap["vehicles"] if v["id"] > 100} == {"field.b:1", "field.b:2", "field.b:3"}
    assert snap["mission"] == "field.a + field.b" and snap["J_fraction"] == 0.5


def test_a_bridge_resumed_from_its_run_directory_merges_nothing_twice(tmp_path, rng):
    """b saves its ledgers with psi, crashes, resumes from them; a's deltas and snapshots of the same run go on
    arriving, some of them lost: b's psi ends as psi0 exp(-(all of a's exposure)), not more."""
    from fleet_bridge.mqtt import BrokerSettings

    a, _, grid = _share("a")
    b, state_b, _ = _share("b")
    a.connected = True

    def send(to, lose=0.0):
        while not a.outbox.empty():
            topic, body, _, _ = a.outbox.get_nowait()
            if rng.random() >= lose or topic.endswith("snapshot"):
                to.receive(topic, body.encode())
        to.merge()

    def expose(k):
        cells = rng.choice(grid.size, 40, replace=False)
        np.add.at(a.own.exposed, cells, rng.exponential(0.05, 40))
        a.tick([], float(k), now=float(k) * 0.2)       # a delta every tick, a snapshot every 10
    for k in range(25):
        expose(k)
        send(b, lose=0.3)
    b.save(tmp_path / "share.npz")
    psi_saved = state_b.psi.copy()
    for k in range(25, 28):                             # merged by b, then lost in its crash
        expose(k)
        send(b)
    state_r = ImportanceState(grid, np.ones(grid.size), 5.0)
    state_r.restore(psi_saved)
    with np.load(tmp_path / "share.npz") as d:
        base = d["exposed"].copy()
    cfg = ShareConfig(broker="127.0.0.1", mission_id="f1", bridge="b")
    resumed = FieldShare(cfg, BrokerSettings("127.0.0.1"), state_r, grid, bridge="b", base=base)
    resumed.restore(tmp_path / "share.npz")
    for k in range(28, 60):
        expose(k)
        send(resumed, lose=0.3)
    a.snapshot()
    send(resumed)
    assert np.allclose(state_r.psi, np.exp(-a.own.exposed), rtol=1e-5)
    assert np.isclose(state_r.J, state_r.psi.sum())


def test_a_bridge_that_joins_late_catches_up_from_the_retained_snapshot(rng):
    """b starts when a has flown a while: the broker hands it a's last retained snapshot (older deltas are
    gone), then a's deltas from then on, some lost, some twice."""
    a, _, grid = _share("a")
    b, state_b, _ = _share("b")
    a.connected = True
    retained, live = None, []
    for k in range(40):
        cells = rng.choice(grid.size, 40, replace=False)
        np.add.at(a.own.exposed, cells, rng.exponential(0.05, 40))
        a.tick([], float(k), now=float(k) * 0.2)
        while not a.outbox.empty():
            topic, body, _, _ = a.outbox.get_nowait()
            if topic.endswith("snapshot"):
                retained = (topic, body)
            elif k >= 25:                      # b is up from tick 25 on
                live.append((topic, body))
    b.receive(retained[0], retained[1].encode())
    for topic, body in live + live[::3]:
        if rng.random() > 0.1:
            b.receive(topic, body.encode())
    b.merge()
    # all that a's deltas since the snapshot held (above the send threshold), nothing twice
    assert np.all(state_b.psi >= np.exp(-a.own.exposed) * (1 - 1e-6))
    a.snapshot()
    topic, body, _, _ = a.outbox.get_nowait()
    b.receive(topic, body.encode())
    b.merge()
    assert np.allclose(state_b.psi, np.exp(-a.own.exposed), rtol=1e-6)


async def test_a_shared_run_resumed_without_share_is_refused(tmp_path):
    """Resumed alone, a bridge would cover the other crews' part of the field as its own."""
    from fleet_bridge.flight import FlyRequest, fly
    from mission.errors import InputError
    from tests.conftest import small_mission

    out = tmp_path / "run"
    (out / "psi").mkdir(parents=True)
    m = small_mission()
    from mission.sources import scenario_for
    np.save(out / "psi" / "latest.npy", scenario_for(m, None).state.psi0.copy())
    (out / "psi" / "latest.json").write_text(json.dumps({"t": 5.0, "J": 1.0}))
    (out / "share.npz").write_bytes(b"")
    with pytest.raises(InputError, match="--share"):
        await fly(FlyRequest(m, [], out, resume=True), links=[])
    with pytest.raises(InputError, match="lane plan"):
        await fly(FlyRequest(small_mission(plan={"planner": "survey"}), [], tmp_path / "new",
                             share=ShareConfig(broker="127.0.0.1", mission_id="f1")), links=[])


def test_two_bridges_steer_their_drones_as_one_bridge_of_all_of_them():
    """Each bridge's share of the field, for the centroid input as for the coverage terms, is its drones'
    Voronoi cells among every bridge's drones: bridge a's three drones get the commands the one bridge of six
    gives them (the drones 12 m apart, so no collision row binds; the centroid input, which reaches over the
    whole field)."""
    from mission.config import load_mission
    from mission.sources import scenario_for

    starts = [[6.0 + 12.0 * i, 8.0 + 10.0 * (i % 2)] for i in range(6)]
    m = load_mission(preset="ifac2022", overrides={"field": {"x": [0.0, 72.0], "y": [0.0, 60.0]},
                                                   "fleet": {"start": starts},
                                                   "controller": {"nominal": "centroid", "nominal_max": 2.0}})
    p = np.array(starts)
    one = scenario_for(m).step()(0.0, 0.05, p, np.zeros_like(p))
    for mine, theirs in ((slice(0, 3), slice(3, 6)), (slice(3, 6), slice(0, 3))):
        mm = m.model_copy(update={"fleet": m.fleet.model_copy(update={"start": starts[mine]})})
        rec = scenario_for(mm).step()(0.0, 0.05, p[mine], np.zeros((3, 2)), others=p[theirs])
        np.testing.assert_allclose(rec.cmd.u_nom, one.cmd.u_nom[mine], atol=1e-9)
        np.testing.assert_allclose(rec.cmd.u, one.cmd.u[mine], atol=1e-6)
        assert np.abs(rec.cmd.u_nom).max() > 0.1                          # the centroid input does steer

"""The PARAM protocol with a stock ground station: pymavlink's mavutil on the simulator's PTY."""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from armbridge.firmware_sim import SimConfig, Simulator
from armbridge.firmware_sim.params import ParamTable, ParamError
from armbridge.firmware_sim.rig import PLAIN


@pytest.fixture
def gcs():
    sim = Simulator(SimConfig(lockstep=False))
    dev = sim.start()
    # The common dialect: PARAM_* are common messages; the armlink ones are unknown to it (tolerated).
    m = mavutil.mavlink_connection(dev, baud=921600, source_system=255, source_component=190, dialect="common")
    try:
        yield sim, m
    finally:
        m.close()
        sim.stop()


def _param_value(m, name=None, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is not None and (name is None or msg.param_id == name):
            return msg
    return None


def test_list_get_set_round_trip(gcs):
    """PARAM_REQUEST_LIST returns every parameter (count and indices consistent, REAL32, names <= 16);
    PARAM_REQUEST_READ by name and by index return the value; PARAM_SET changes it, answers the new value
    and the controller uses it; an out-of-range set is refused and answered with the unchanged value."""
    sim, m = gcs
    m.target_system, m.target_component = 1, 1
    m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=5)
    assert hb is not None and hb.get_srcSystem() == 1
    m.param_fetch_all()
    got = {}
    count = None
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and (count is None or len(got) < count):
        pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if pv is not None:
            count = pv.param_count
            got[pv.param_index] = (pv.param_id, pv.param_value, pv.param_type)
    table = ParamTable(calibration=PLAIN.joints)  # the simulator reports its rig's ENC_* too
    assert count == len(table) and sorted(got) == list(range(count))
    assert {v[0] for v in got.values()} == set(table.names())
    assert all(v[2] == mavutil.mavlink.MAV_PARAM_TYPE_REAL32 and len(v[0]) <= 16 for v in got.values())
    assert dict((v[0], v[1]) for v in got.values())["KP_S1"] == pytest.approx(table["KP_S1"])
    for name in ("WD_TIMEOUT_MS", "STREAM_HZ", "FLT_DROP", "FLT_GARBAGE", "TMAX_S2", "VMAX_E", "PMIN_W",
                 "ENC_SIGN_S2", "ENC_ZERO_S4"):
        assert name in table.names()

    m.param_fetch_one("TMAX_S1")
    pv = _param_value(m, "TMAX_S1")
    assert pv is not None and pv.param_value == pytest.approx(table["TMAX_S1"])
    m.mav.param_request_read_send(1, 1, b"", table.index("WD_TIMEOUT_MS"))
    pv = _param_value(m, "WD_TIMEOUT_MS")
    assert pv is not None and pv.param_value == 50.0

    m.param_set_send("KP_S1", 55.5)
    pv = _param_value(m, "KP_S1")
    assert pv is not None and pv.param_value == pytest.approx(55.5)
    assert sim.controller.gains()["KP"][0] == pytest.approx(55.5)

    m.param_set_send("WD_TIMEOUT_MS", -5.0)  # below its minimum
    pv = _param_value(m, "WD_TIMEOUT_MS")
    assert pv is not None and pv.param_value == 50.0
    assert sim.params.rejected == 1


def test_param_table_rejects_bad_values():
    """Unknown names, NaN and out-of-range values raise ParamError and are counted."""
    t = ParamTable()
    for name, v in (("NOPE", 1.0), ("KP_S1", float("nan")), ("FLT_DROP", 2.0), ("STREAM_HZ", "x")):
        with pytest.raises(ParamError):
            t.set(name, v)
    assert t.rejected == 4
    assert t.set("FLT_DROP", 0.5) == 0.5


def test_a_stock_ground_station_targets_the_controller_without_being_told():
    """pymavlink's mavutil (and MAVProxy, QGroundControl: the same rule) takes as its vehicle only a
    HEARTBEAT whose autopilot is not MAV_AUTOPILOT_INVALID: the controller (1, 1) must be one, the
    transducer board (1, 158) must not, so `param show/set` work with no --target flags."""
    sim = Simulator(SimConfig(lockstep=False))
    dev = sim.start()
    m = mavutil.mavlink_connection(dev, baud=921600, source_system=255, source_component=190, dialect="common")
    try:
        seen = {}
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and len(seen) < 2:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None:
                seen[(hb.get_srcSystem(), hb.get_srcComponent())] = m.probably_vehicle_heartbeat(hb)
        assert seen == {(1, 1): True, (1, 158): False}
        assert m.sysid == 1  # mavutil locked onto the controller's system
    finally:
        m.close()
        sim.stop()


def _doc_rows(text: str, first_cell: str):
    """Cells of the markdown table rows of docs/simulator.md whose first cell matches."""
    import re
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and re.fullmatch(first_cell, cells[0]):
            yield cells


def test_the_documented_parameter_defaults_are_the_firmware_defaults():
    """docs/simulator.md's parameter tables state the defaults firmware_sim/params.py has (the hard stops
    once read ±1.5 where the firmware has ±1.65)."""
    from pathlib import Path

    from armbridge.firmware_sim.params import SLOTS, default_params

    doc = (Path(__file__).resolve().parents[1] / "docs" / "simulator.md").read_text()
    params = {p.name: p for p in default_params()}
    per_slot = {c[0]: c[1:] for c in _doc_rows(doc, "|".join(SLOTS))}
    assert sorted(per_slot) == sorted(SLOTS)
    for slot, cells in per_slot.items():
        for prefix, cell in zip(("KP", "KI", "TMAX", "VMAX", "AMAX", "PMIN", "PMAX"), cells, strict=True):
            assert float(cell) == pytest.approx(params[f"{prefix}_{slot}"].value), f"{prefix}_{slot}"
    checked = 0
    for name_cell, default, *_ in _doc_rows(doc, r"`[A-Z_0-9]+`( / `[A-Z_0-9]+`)?"):
        names = [n.strip("` ") for n in name_cell.split("/")]
        values = [v.strip() for v in default.split("/")]
        for n, v in zip(names, values, strict=True):
            if n in params and not n.startswith("ENC_"):
                assert float(v) == pytest.approx(params[n].value), n
                checked += 1
    assert checked >= 20

"""The armlink dialect: regenerates bit for bit, ids never collide, messages round-trip, budget holds."""

import glob
import os
import re

import pytest

from armbridge.drivers import armlink, dialect


def test_generated_code_matches_xml():
    """drivers/armlink.py is exactly what mavgen (wire 2.0) makes of drivers/armlink.xml today."""
    committed = dialect.GENERATED_PATH.read_text(encoding="utf-8")
    assert dialect.regenerated_text() == committed, (
        "drivers/armlink.py differs from mavgen's output: run 'python -m armbridge.drivers.dialect regenerate'"
    )


def test_generated_code_is_wire_protocol_2():
    assert armlink.WIRE_PROTOCOL_VERSION == "2.0"


def test_ids_do_not_collide_with_any_bundled_dialect():
    """Our 44000-range ids are used by no dialect that pymavlink ships (common.xml included)."""
    import pymavlink.dialects.v20 as v20

    ours = set(dialect.ARMLINK_MSG_IDS.values())
    assert all(44000 <= i < 44100 for i in ours)
    for xml in glob.glob(os.path.join(os.path.dirname(v20.__file__), "*.xml")):
        text = open(xml, encoding="utf-8").read()
        ids = {int(m) for m in re.findall(r'<message id="(\d+)"', text)}
        assert not (ours & ids), f"{os.path.basename(xml)} uses {sorted(ours & ids)}"


def test_common_messages_are_standard():
    """HEARTBEAT, COMMAND_LONG, PARAM_* and TIMESYNC keep their common.xml ids and CRC extras."""
    from pymavlink.dialects.v20 import common

    for name in ("HEARTBEAT", "STATUSTEXT", "PARAM_VALUE", "PARAM_SET", "COMMAND_LONG", "TIMESYNC"):
        mid = getattr(common, f"MAVLINK_MSG_ID_{name}")
        assert getattr(armlink, f"MAVLINK_MSG_ID_{name}") == mid
        assert armlink.mavlink_map[mid].crc_extra == common.mavlink_map[mid].crc_extra


@pytest.mark.parametrize("name", sorted(dialect.ARMLINK_MSG_IDS))
def test_frame_size_matches_an_encoded_frame(name):
    """frame_size() equals the length of a real frame whose fields are all non-zero (no truncation)."""
    mav = armlink.MAVLink(None, srcSystem=1, srcComponent=1)
    cls = armlink.mavlink_map[dialect.armlink_id(name)]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    kwargs = {}
    for field in cls.fieldnames:
        v = 1.5 if types[field] in ("float", "double") else 1
        kwargs[field] = [v] * lengths[field] if lengths[field] else v
    buf = cls(**kwargs).pack(mav)
    assert len(buf) == dialect.frame_size(name)


def test_budget_fits_the_required_rates():
    """At 1 kHz on 2 Mbaud and 500 Hz on 921600 baud, both directions fit under 80 % (unsigned)."""
    b1k = dialect.link_budget(1000, 2_000_000)
    b500 = dialect.link_budget(500, 921_600)
    assert b1k.fits and b500.fits
    assert 0.5 < b1k.up_utilisation < 0.8
    # and signing at 1 kHz on 2 Mbaud still fits
    assert dialect.link_budget(1000, 2_000_000, signed=True).fits


def test_budget_flags_an_overloaded_link():
    assert not dialect.link_budget(1000, 115_200).fits


def test_dialect_hash_is_stable_and_hex():
    h = dialect.dialect_hash()
    assert h == dialect.dialect_hash() and re.fullmatch(r"[0-9a-f]{64}", h)


def test_the_host_states_of_the_dialect_are_the_supervisors():
    """ARM_HOST_STATE (the daemon's HEARTBEAT custom_mode) names exactly the supervisor's states, and a
    HEARTBEAT of each reads back as that state (armed exactly in ACTIVE)."""
    from armbridge.daemon.operator import host_heartbeat, host_state
    from armbridge.daemon.safety import State

    for st in State:
        hb = host_heartbeat(st.value)
        assert host_state(hb) == st.value
        assert bool(hb.base_mode & armlink.MAV_MODE_FLAG_SAFETY_ARMED) == (st is State.ACTIVE)
    names = {k for k in vars(armlink) if k.startswith("ARM_HOST_STATE_") and k != "ARM_HOST_STATE_ENUM_END"}
    assert names == {f"ARM_HOST_STATE_{st.value}" for st in State}

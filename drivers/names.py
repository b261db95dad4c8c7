"""The protocol's names, each defined here once: who is who on the armlink network, and what the
patient's selector chooses.

Both are part of the protocol (docs/interfaces.md: "System and component ids", ARM_SELECTOR), used by the
host and the firmware simulator alike, so they live beside the dialect and import nothing: the recorder's
process, the offline tools and the simulator import this module without pulling in the generated codec
or numba. tests/test_names.py checks them against the dialect (MAV_COMP_ID_*, ARM_SELECTOR_*) and that no
other module spells one of them out again.

    from armbridge.drivers.names import HOST, MOTOR_CONTROLLER, MovementType
    open_link(url, source_system=HOST.sysid, source_component=HOST.compid)
    if (msg.get_srcSystem(), msg.get_srcComponent()) == MOTOR_CONTROLLER: ...
"""

from __future__ import annotations

import enum
from typing import NamedTuple


class ComponentId(NamedTuple):
    """A MAVLink component's address. A tuple: equal to (and hashed like) the plain (sysid, compid) pair
    a message header gives, so it compares with `(m.get_srcSystem(), m.get_srcComponent())` and keys
    dicts of peers as is."""

    sysid: int
    compid: int

    def __repr__(self) -> str:  # "(1, 158)", as log lines and help texts have always shown it
        return f"({self.sysid}, {self.compid})"


#: The motor controller (firmware / simulator regulator level): MAV_COMP_ID_AUTOPILOT1.
MOTOR_CONTROLLER = ComponentId(1, 1)
#: The transducer board (the patient's signals and buttons): MAV_COMP_ID_PERIPHERAL.
TRANSDUCER_BOARD = ComponentId(1, 158)
#: The host: the daemon and every host tool that talks to the rig (calibrate, selftest, replay's target):
#: MAV_COMP_ID_ONBOARD_COMPUTER.
HOST = ComponentId(1, 191)
#: A ground station (MAVProxy, QGroundControl): MAV_COMP_ID_MISSIONPLANNER.
GROUND_STATION = ComponentId(255, 190)
#: `armbridge arm` / `armbridge disarm`: MAV_COMP_ID_USER1, so the daemon tells it from a ground station.
CLI = ComponentId(255, 25)

#: Every component above by name.
COMPONENTS: dict[str, ComponentId] = {
    "MOTOR_CONTROLLER": MOTOR_CONTROLLER,
    "TRANSDUCER_BOARD": TRANSDUCER_BOARD,
    "HOST": HOST,
    "GROUND_STATION": GROUND_STATION,
    "CLI": CLI,
}


class MovementType(enum.IntEnum):
    """The movement types of the artificial synergy level (bridge/synergy/switching.py says what each
    does); the values are ARM_SELECTOR's, the names are what /synergy/status and /patient/signals record.
    armbridge.synergy exports it as its own."""

    STOP = 0
    TANGENTIAL = 1
    TRANSLATORY = 2
    FIXED_HAND = 3

"""The transducer-board driver: ARM_TRANSDUCER frames -> TransducerSample (raw ADC counts, buttons,
selector). Scaling to the patient's signals u1..u3 belongs to the bridge's calibration, not here."""

from __future__ import annotations

from dataclasses import dataclass

from armbridge.drivers import armlink
from armbridge.drivers.link import Link
from armbridge.drivers.names import TRANSDUCER_BOARD


@dataclass(frozen=True)
class TransducerSample:
    """One raw sample. channels: uint16 ADC counts (0 = u1 intensity, 1 = u2 phi, 2 = u3 theta, 3 spare);
    buttons: ARM_BUTTONS bits; selector: ARM_SELECTOR; time_ns: device time."""

    channels: tuple[int, ...]
    buttons: int
    selector: int
    seq: int
    time_ns: int

    @property
    def arm_requested(self) -> bool:
        return bool(self.buttons & armlink.ARM_BUTTONS_ARM)

    @property
    def stop_pressed(self) -> bool:
        return bool(self.buttons & armlink.ARM_BUTTONS_STOP)


def decode_transducer(msg: armlink.MAVLink_message) -> TransducerSample:
    """ARM_TRANSDUCER -> TransducerSample. Raises ValueError on another message type."""
    if msg.get_msgId() != armlink.MAVLINK_MSG_ID_ARM_TRANSDUCER:
        raise ValueError(f"expected ARM_TRANSDUCER, got {msg.get_type()}")
    return TransducerSample(channels=tuple(int(c) for c in msg.channels), buttons=msg.buttons,
                            selector=msg.selector, seq=msg.seq, time_ns=msg.time_usec * 1000)


class TransducerBoard:
    """The transducer board at `source` (sysid, compid), heard over `link`."""

    def __init__(self, link: Link, source: tuple[int, int] = TRANSDUCER_BOARD) -> None:
        self.link = link
        self.source = (int(source[0]), int(source[1]))

    def is_mine(self, msg: armlink.MAVLink_message) -> bool:
        h = msg.get_header()
        return (h.srcSystem, h.srcComponent) == self.source

    def decode_sample(self, msg: armlink.MAVLink_message) -> TransducerSample:
        return decode_transducer(msg)

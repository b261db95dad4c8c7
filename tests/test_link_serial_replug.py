"""Serial unplug/replug: a "device path" that is a symlink to a real PTY slave vanishes and comes back.

The link must count one link-down event, keep returning None without raising while the device is gone,
reopen the path by itself once it is back (one reconnect), and leak no descriptors or threads.
"""

from __future__ import annotations

import os
import time

from armbridge.drivers import armlink
from armbridge.drivers.link import open_link
from tests.link_helpers import FdPeer, Packer, live_threads, open_fds, open_pty


def heartbeat():
    return armlink.MAVLink_heartbeat_message(armlink.MAV_TYPE_GENERIC, armlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             armlink.MAV_STATE_STANDBY, 3)


def state(seq: int):
    return armlink.MAVLink_arm_joint_state_message(seq * 1000, 0, [seq] * 6, [0.0] * 6, seq, 0, [1] * 6)


def receive_while_writing(link, peer: FdPeer, fw: Packer, msg_factory, timeout: float = 10.0):
    """Write a frame every 20 ms until the link receives one (data written before the link reopened
    the device is flushed by the open, so one write is not enough)."""
    deadline = time.monotonic() + timeout
    n = 0
    while time.monotonic() < deadline:
        try:
            peer.write(fw.pack(msg_factory(n)))
        except OSError:
            pass  # master not yet readable by a slave: the link has not reopened
        n += 1
        rx = link.recv(timeout=0.02)
        if rx is not None:
            return rx
    return None


def test_device_vanishes_and_comes_back(tmp_path):
    """Unplug (symlink removed, PTY master closed) is one link-down event; recv() returns None without
    raising; replug (new PTY, symlink re-pointed) is picked up by recv() itself: one reconnect."""
    fds, threads = open_fds(), live_threads()
    dev = tmp_path / "ttyARM0"
    master, slave_path = open_pty()
    os.symlink(slave_path, dev)
    link = open_link(f"serial://{dev}?baud=921600", heartbeat=False, source_component=191).open()
    fw = Packer(1, 1)
    peer = FdPeer(master)
    assert link.low_latency is False and "ASYNC_LOW_LATENCY" in link.low_latency_reason
    rx = receive_while_writing(link, peer, fw, state)
    assert rx is not None and rx.msg.get_type() == "ARM_JOINT_STATE"
    assert link.stats.link_down_events == 0

    os.unlink(dev)                 # unplug: the path goes, then the device
    peer.close()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        assert link.recv(timeout=0.05) is None
    s = link.stats
    assert (s.link_down_events, s.reconnects, s.connected) == (1, 0, False)
    link.send(state(0))            # no exception while down, just a dropped frame
    assert link.stats.tx_dropped == 1

    master2, slave_path2 = open_pty()  # replug: maybe a different pts number, same symlink
    os.symlink(slave_path2, dev)
    peer2 = FdPeer(master2)
    rx = receive_while_writing(link, peer2, fw, state)
    assert rx is not None and rx.msg.get_type() == "ARM_JOINT_STATE"
    s = link.stats
    assert (s.link_down_events, s.reconnects, s.connected) == (1, 1, True)
    # and the way back works too
    sent = link.send(heartbeat())
    assert sent.written and peer2.read_until(len(sent.raw)) == sent.raw

    link.close()
    peer2.close()
    os.unlink(dev)
    assert open_fds() == fds
    assert live_threads() <= threads


def test_reopen_prefers_the_by_id_path(tmp_path):
    """After a replug under a different name, the link finds the device again through by_id."""
    fds = open_fds()
    by_id = tmp_path / "usb-ARM_Controller-if00"
    master, slave_path = open_pty()
    os.symlink(slave_path, by_id)
    link = open_link(f"serial://{tmp_path / 'ttyUSB0'}?by_id={by_id}", heartbeat=False).open()
    assert link.device_path == str(by_id)
    fw = Packer(1, 1)
    peer = FdPeer(master)
    assert receive_while_writing(link, peer, fw, state) is not None
    os.unlink(by_id)
    peer.close()
    for _ in range(10):
        assert link.recv(timeout=0.03) is None
    master2, slave_path2 = open_pty()
    os.symlink(slave_path2, by_id)
    peer2 = FdPeer(master2)
    assert receive_while_writing(link, peer2, fw, state) is not None
    assert (link.stats.link_down_events, link.stats.reconnects) == (1, 1)
    link.close()
    peer2.close()
    assert open_fds() == fds


def test_missing_device_at_open_is_an_initialization_error(tmp_path):
    """Opening a path that does not exist fails at open() with LinkInitializationError naming it."""
    from armbridge.drivers.link import LinkInitializationError
    import pytest
    with pytest.raises(LinkInitializationError, match="ttyNONE"):
        open_link(str(tmp_path / "ttyNONE")).open()


def test_full_output_buffer_drops_frames_without_link_down():
    """A device that stops reading: send() blocks at most briefly, then drops the frame (tx_dropped);
    that is not a link-down event, and sending works again once the device reads."""
    master, path = open_pty()
    link = open_link(path, heartbeat=False).open()
    peer = FdPeer(master)
    try:
        msg = state(1)
        results = []
        for _ in range(2000):
            results.append(link.send(msg))
            if not results[-1].written:
                break
        assert not results[-1].written and all(r.written for r in results[:-1])
        s = link.stats
        assert (s.tx_dropped, s.link_down_events, s.connected) == (1, 0, True)
        os.set_blocking(master, False)
        while True:
            try:
                if not os.read(master, 65536):
                    break
            except BlockingIOError:
                break
        os.set_blocking(master, True)
        assert link.send(msg).written
    finally:
        link.close()
        peer.close()

"""The running daemon (`armbridge run`): one tick per joint-state frame, with the safety state.

    from armbridge.daemon import Daemon

    loop.py        class Daemon: opens the links, wires devices, synergy level, supervisor and recorder;
                   the loop (read -> supervise -> step -> set-point -> record) and its handlers
    cli.py         `armbridge run`: arguments, --check-config, signals, the exit summary
    summary.py     DaemonSummary, LatencyHistogram: what a run did
    safety.py      the safety state machine (stop wins, no automatic resume)
    monitor.py     judging what comes in: freshness by content, plausibility, the drive guard
    authority.py   who may command the daemon
    inputs.py      decoded frames -> the synergy level's inputs (shared with replay)
    clock.py       the one clock: monotonic deadlines, wall time only as a label
    systemd.py     sd_notify: READY, STATUS, STOPPING, the service watchdog
    scheduling.py  the control thread's scheduling: SCHED_FIFO, GIL switch interval, frozen GC
    operator.py    `armbridge arm` / `armbridge disarm`: the client of the daemon's operator link
"""

from __future__ import annotations

__all__ = ["Daemon", "DaemonSummary"]


def __getattr__(name: str):
    # lazy: importing one of the small modules above (replay uses inputs and monitor) does not load the
    # whole daemon with its drivers
    if name == "Daemon":
        from armbridge.daemon.loop import Daemon
        return Daemon
    if name == "DaemonSummary":
        from armbridge.daemon.summary import DaemonSummary
        return DaemonSummary
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""The running daemon (`armbridge run`): one tick per joint-state frame, with the safety state.

    from bridge.daemon import Daemon

    loop.py        class Daemon: opens the links, wires devices, synergy level, supervisor and recorder;
                   the loop (read -> supervise -> step -> set-point -> record) and its handlers; the
                   `armbridge run` command line
    safety.py      the safety state machine (stop wins, no automatic resume)
    monitor.py     judging what comes in: freshness by content, plausibility, the drive guard
    authority.py   who may command the daemon
    inputs.py      decoded frames -> the synergy level's inputs (shared with replay)
    clock.py       the one clock: monotonic deadlines, wall time only as a label
    operator.py    `armbridge arm` / `armbridge disarm`: the client of the daemon's operator link
"""

from __future__ import annotations

__all__ = ["Daemon", "DaemonSummary"]


def __getattr__(name: str):
    # lazy: importing one of the small modules above (replay uses inputs and monitor) does not load the
    # whole daemon with its drivers
    if name in __all__:
        from bridge.daemon import loop
        return getattr(loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""Scheduling of the daemon's control thread: what keeps another process, thread or the garbage collector
from holding a tick off.

    quiet_interpreter()       # short GIL switch interval; start-up objects out of the collector's sight
    realtime(priority)        # SCHED_FIFO for the calling thread ([daemon] realtime_priority)

docs/daemon.md "Scheduling" has the figures. The recorder process picks its own policy
(`[recording] process_priority`, bridge.recorder.process).
"""

from __future__ import annotations

import gc
import logging
import os
import sys

log = logging.getLogger("armbridge.daemon")


def quiet_interpreter() -> None:
    """Call once, after start-up work and before the loop."""
    # other threads (the recorder's status reader, the live view) may want the GIL: a short switch
    # interval bounds how long they can hold the loop off (5 ms by default)
    sys.setswitchinterval(0.0005)
    # everything alive now (modules, config, compiled kernel) never becomes garbage: move it out of
    # the collector's sight so the collections that do run during the loop stay short
    gc.collect()
    gc.freeze()


def realtime(priority: int) -> None:
    """Run this (the control) thread under SCHED_FIFO at `priority`, as ros2_control's update loop
    does: a frame that arrives while another process holds the CPU is then served at once instead of
    after that process's time slice. SCHED_RESET_ON_FORK: threads and processes started from here
    (the recorder's, the live view's) get normal scheduling. The loop sleeps between frames, and the
    kernel's RT throttling (sched_rt_runtime_us) still bounds it if it ever spun."""
    if priority <= 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0),
                              os.sched_param(priority))
    except (OSError, AttributeError) as err:
        log.warning("[daemon] realtime_priority = %d: cannot switch the control loop to SCHED_FIFO (%s); "
                    "running with normal scheduling (needs root or CAP_SYS_NICE, e.g. systemd's "
                    "CPUSchedulingPolicy=fifo or AmbientCapabilities=CAP_SYS_NICE)", priority, err)
        return
    log.info("control loop runs SCHED_FIFO, priority %d", priority)

"""Scheduling of the control thread: what keeps another process, the kernel's pager or the garbage
collector from holding a tick off.

    quiet_interpreter()                         # short GIL switch interval; start-up objects out of the GC's sight
    applied = realtime(priority, lock_memory=True, cpus=())   # SCHED_FIFO, mlockall, CPU affinity
    ...
    restore(applied)                            # the thread and process as they were (the loop ended)

`realtime` asks for each where it is permitted and says in one log line what it got (INFO) and, when
anything was refused, in one WARNING line what was refused, why, and what would permit it. It also reads
the kernel's preemption model (`kernel_preemption`): on a kernel that does not preempt its own code
(`none`, `voluntary`), a kernel thread holds its CPU for milliseconds whatever the loop's priority, and
one WARNING line says so and what to boot instead. Nothing here raises: a daemon without the privileges
runs with normal scheduling. docs/daemon.md "Scheduling" has the
figures. The recorder process picks its own policy (`[recording] process_priority`, armbridge.recorder.process).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import gzip
import logging
import os
import re
import resource
import sys
from dataclasses import dataclass, field

log = logging.getLogger("armbridge.daemon")

# <sys/mman.h>
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


@dataclass
class Applied:
    """What `realtime` got: the SCHED_FIFO priority (0: normal scheduling), whether memory is locked, the
    CPUs the thread may run on (None: not pinned), and one entry per refused request."""

    priority: int = 0
    memory_locked: bool = False
    # the kernel's preemption model ("none", "voluntary", "full", "lazy", "rt" or "unknown") and where it was read
    kernel_preemption: tuple[str, str] = ("unknown", "")
    cpus: tuple[int, ...] | None = None
    refused: list[str] = field(default_factory=list)
    # what to put back (restore): the policy and priority, the affinity before
    previous: tuple | None = None


def quiet_interpreter() -> None:
    """Call once, after start-up work and before the loop."""
    # other threads (the recorder's status reader, the live view) may want the GIL: a short switch
    # interval bounds how long they can hold the loop off (5 ms by default)
    sys.setswitchinterval(0.0005)
    # everything alive now (modules, config, compiled kernel) never becomes garbage: move it out of
    # the collector's sight so the collections that do run during the loop stay short
    gc.collect()
    gc.freeze()


def realtime(priority: int, *, lock_memory: bool = True, cpus=()) -> Applied:
    """For the calling (control) thread: SCHED_FIFO at `priority` (0: leave it alone), the process's
    memory locked (`lock_memory`), the thread pinned to `cpus` (empty: not pinned). Logs what it got."""
    got = Applied()
    try:
        got.previous = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                        os.sched_getaffinity(0) if cpus else None)
    except (OSError, AttributeError):
        got.previous = None
    if priority > 0:
        try:
            # SCHED_RESET_ON_FORK: threads and processes started from here get normal scheduling
            os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0),
                                  os.sched_param(priority))
            got.priority = priority
        except (OSError, AttributeError) as err:
            got.refused.append(f"SCHED_FIFO priority {priority} ({_why(err)}; needs root, CAP_SYS_NICE or "
                               f"an RLIMIT_RTPRIO of {priority}: systemd's LimitRTPRIO={priority})")
    if lock_memory:
        why = _lock_memory()
        if why:
            got.refused.append(f"locked memory ({why})")
        else:
            got.memory_locked = True
    if cpus:
        want = tuple(sorted({int(c) for c in cpus}))
        try:
            os.sched_setaffinity(0, want)
            got.cpus = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, ValueError, AttributeError) as err:
            got.refused.append(f"CPU affinity {list(want)} ({_why(err)}; the CPUs this process may use: "
                               f"{sorted(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'})")
    got.kernel_preemption = kernel_preemption()
    parts = [f"SCHED_FIFO priority {got.priority}" if got.priority else "normal scheduling"]
    if got.memory_locked:
        parts.append("memory locked")
    if got.cpus is not None:
        parts.append(f"CPUs {list(got.cpus)}")
    model, source = got.kernel_preemption
    parts.append(f"kernel preemption {model}" + (f" ({source})" if source else ""))
    log.info("control loop: %s", ", ".join(parts))
    if got.refused:
        log.warning("control loop: not permitted: %s; a busy machine can then hold ticks off (docs/daemon.md "
                    "\"Scheduling\")", "; ".join(got.refused))
    if priority > 0 and model in NON_PREEMPTIBLE:
        log.warning("control loop: the kernel preempts none of its own code (preemption model %r, from %s): a "
                    "kernel thread (a memory monitor such as kdamond, writeback) keeps its CPU for milliseconds "
                    "whatever the loop's priority, and the worker that delivers the serial port's bytes waits "
                    "behind it; boot with preempt=full%s, or a PREEMPT_RT kernel (docs/daemon.md \"Scheduling\")",
                    model, source, "" if "dynamic" in source else " (a PREEMPT_DYNAMIC kernel)")
    return got


#: preemption models in which kernel code runs until it yields (the loop's priority cannot cut it short)
NON_PREEMPTIBLE = ("none", "voluntary")
_CONFIG_MODELS = (("CONFIG_PREEMPT_RT", "rt"), ("CONFIG_PREEMPT_LAZY", "lazy"), ("CONFIG_PREEMPT", "full"),
                  ("CONFIG_PREEMPT_VOLUNTARY", "voluntary"), ("CONFIG_PREEMPT_NONE", "none"))


def preemption_model(*, debugfs: str | None = None, cmdline: str = "", version: str = "",
                     config: str | None = None) -> tuple[str, str]:
    """The kernel's preemption model and where it was read, from what the kernel says of itself. Pure.

    debugfs: /sys/kernel/debug/sched/preempt ("none voluntary (full) lazy": the one in force, on a
    PREEMPT_DYNAMIC kernel); cmdline: /proc/cmdline (`preempt=` picks the model of a PREEMPT_DYNAMIC kernel at
    boot); version: `uname -v` ("PREEMPT_RT", or "PREEMPT" of a kernel built fully preemptible); config: the
    kernel's build configuration (its PREEMPT choice is a dynamic kernel's default)."""
    if debugfs:
        m = re.search(r"\((\w+)\)", debugfs)
        if m:
            return m.group(1), "sched/preempt"
    words = version.split()
    if "PREEMPT_RT" in words:
        return "rt", "uname -v"
    built: str | None = None
    if config:
        on = {m.group(1) for m in re.finditer(r"^(CONFIG_PREEMPT\w*)=y\s*$", config, re.M)}
        built = next((model for key, model in _CONFIG_MODELS if key in on), None)
        dynamic = "CONFIG_PREEMPT_DYNAMIC" in on
    else:
        dynamic = "PREEMPT_DYNAMIC" in words
    m = re.search(r"(?:^|\s)preempt=(none|voluntary|full|lazy)(?:\s|$)", cmdline)
    if m and dynamic:
        return m.group(1), "preempt= on the kernel command line"
    if built:
        return built, "kernel config" + (", dynamic default" if dynamic else "")
    if "PREEMPT" in words and not dynamic:
        return "full", "uname -v"
    return "unknown", ""


def kernel_preemption() -> tuple[str, str]:
    """`preemption_model` of the running kernel (what of it is readable here). Never raises."""
    def read(path: str, opener=open) -> str | None:
        try:
            with opener(path, "rt") as fh:
                return fh.read()
        except (OSError, EOFError, ValueError):
            return None

    release = os.uname().release
    config = read("/proc/config.gz", gzip.open) or read(f"/boot/config-{release}")
    return preemption_model(debugfs=read("/sys/kernel/debug/sched/preempt"), cmdline=read("/proc/cmdline") or "",
                            version=os.uname().version, config=config)


def other_cpus(got: Applied) -> tuple[int, ...]:
    """The CPUs the process could use before `realtime` pinned the control thread, less the loop's own
    (all of them when that leaves none): where the loop's helpers (the recorder process) should run."""
    before = set(got.previous[2]) if got.previous and got.previous[2] else set(os.sched_getaffinity(0))
    rest = before - set(got.cpus or ())
    return tuple(sorted(rest or before))


def restore(got: Applied) -> None:
    """Undo `realtime` (the daemon's loop ended; in a test process the thread lives on). Never raises."""
    try:
        if got.memory_locked:
            ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True).munlockall()
            got.memory_locked = False
        if got.previous is not None:
            policy, prio, affinity = got.previous
            if got.priority:
                os.sched_setscheduler(0, policy, os.sched_param(prio))  # lowering is always permitted
                got.priority = 0
            if got.cpus is not None and affinity is not None:
                os.sched_setaffinity(0, affinity)
                got.cpus = None
    except (OSError, AttributeError) as err:
        log.warning("control loop: cannot restore the scheduling it started with: %s", err)


def _lock_memory() -> str:
    """mlockall the process (pages locked as they are touched); "" on success, else why not."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
        # with a finite limit, MCL_FUTURE would make every allocation past it fail (MemoryError)
        return (f"RLIMIT_MEMLOCK is {soft} bytes, not unlimited: systemd's LimitMEMLOCK=infinity, or run as "
                "root")
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.mlockall
    except (OSError, AttributeError) as err:
        return f"no mlockall: {err}"
    # MCL_ONFAULT (Linux 4.4): lock pages as they are touched, instead of faulting in every mapping now
    for flags in (MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT, MCL_CURRENT | MCL_FUTURE):
        if fn(flags) == 0:
            return ""
        e = ctypes.get_errno()
        if e != errno.EINVAL:
            break
    return f"mlockall: {os.strerror(e)}"


def _why(err: BaseException) -> str:
    return err.strerror if isinstance(err, OSError) and err.strerror else str(err)

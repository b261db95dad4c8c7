"""The control thread's scheduling (armbridge.daemon.scheduling): what it asks for, the one line when the OS refuses,
and that it puts the thread back as it found it."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from armbridge.daemon import scheduling
from armbridge.config import ConfigError, from_mapping, load_config

REPO = Path(__file__).resolve().parents[1]


def test_not_permitted_is_one_warning_naming_what_would_permit_it(monkeypatch, caplog):
    """An unprivileged user (no CAP_SYS_NICE, RLIMIT_RTPRIO 0, a finite RLIMIT_MEMLOCK): normal scheduling,
    memory not locked, one INFO line saying so and one WARNING line with each refusal and its remedy."""
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    monkeypatch.setattr(scheduling.resource, "getrlimit", lambda _: (8 << 20, 8 << 20))
    monkeypatch.setattr(scheduling, "kernel_preemption", lambda: ("full", "kernel config"))
    before = os.sched_getscheduler(0)
    with caplog.at_level(logging.INFO, logger="armbridge.daemon"):
        got = scheduling.realtime(50, lock_memory=True)
    assert (got.priority, got.memory_locked, got.cpus) == (0, False, None)
    assert os.sched_getscheduler(0) == before
    lines = [(r.levelno, r.getMessage()) for r in caplog.records]
    assert lines[0] == (logging.INFO, "control loop: normal scheduling, kernel preemption full (kernel config)")
    warnings = [m for lvl, m in lines if lvl == logging.WARNING]
    assert len(warnings) == 1 and len(lines) == 2
    assert "SCHED_FIFO priority 50 (Operation not permitted; needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO " \
           "of 50: systemd's LimitRTPRIO=50)" in warnings[0]
    assert "locked memory (RLIMIT_MEMLOCK is 8388608 bytes, not unlimited: systemd's LimitMEMLOCK=infinity" \
           in warnings[0]


CONFIG_NONE_DYNAMIC = "CONFIG_PREEMPT_BUILD=y\nCONFIG_PREEMPT_NONE=y\n# CONFIG_PREEMPT is not set\n" \
                      "CONFIG_PREEMPT_COUNT=y\nCONFIG_PREEMPTION=y\nCONFIG_PREEMPT_DYNAMIC=y\n"


@pytest.mark.parametrize("said, model, source", [
    ({"debugfs": "none voluntary (full) lazy\n", "config": CONFIG_NONE_DYNAMIC}, "full", "sched/preempt"),
    ({"version": "#1 SMP PREEMPT_RT Thu Jan 1 00:00:00 UTC 2026"}, "rt", "uname -v"),
    ({"config": CONFIG_NONE_DYNAMIC, "cmdline": "quiet preempt=full ro"}, "full", "preempt= on the kernel command line"),
    ({"config": CONFIG_NONE_DYNAMIC, "cmdline": "quiet"}, "none", "kernel config, dynamic default"),
    ({"config": "CONFIG_PREEMPT_VOLUNTARY=y\n", "cmdline": "preempt=full"}, "voluntary", "kernel config"),
    ({"config": "CONFIG_PREEMPT=y\nCONFIG_PREEMPTION=y\n"}, "full", "kernel config"),
    ({"config": "CONFIG_PREEMPT_LAZY=y\nCONFIG_PREEMPT_DYNAMIC=y\n"}, "lazy", "kernel config, dynamic default"),
    ({"version": "#1 SMP PREEMPT Mon Jan 5 2026"}, "full", "uname -v"),
    ({"version": "#1 SMP PREEMPT_DYNAMIC @0", "cmdline": "preempt=voluntary"}, "voluntary",
     "preempt= on the kernel command line"),
    ({"version": "#1 SMP PREEMPT_DYNAMIC @0"}, "unknown", ""),
    ({}, "unknown", ""),
])
def test_the_kernels_preemption_model_is_read_from_what_it_says_of_itself(said, model, source):
    """The model in force (debugfs) beats the boot choice (preempt= on a dynamic kernel, ignored on a static
    one), which beats the build configuration; a kernel that says nothing readable is "unknown"."""
    assert scheduling.preemption_model(**said) == (model, source)


@pytest.mark.parametrize("model, priority, warned", [("none", 50, True), ("voluntary", 50, True),
                                                      ("full", 50, False), ("rt", 50, False),
                                                      ("unknown", 50, False), ("none", 0, False)])
def test_a_kernel_that_does_not_preempt_its_own_code_is_one_warning_with_the_remedy(monkeypatch, caplog, model,
                                                                                    priority, warned):
    """A real-time loop on a kernel that runs its own code to the end (here kdamond held the PTY's delivery
    worker 1-4 ms every 512 ms, whatever the loop's priority) is told so, with what to boot instead; a loop
    that asked for no real-time priority, or a preemptible kernel, is not."""
    monkeypatch.setattr(os, "sched_setscheduler", lambda *_: None)
    monkeypatch.setattr(scheduling, "kernel_preemption", lambda: (model, "kernel config, dynamic default"))
    with caplog.at_level(logging.INFO, logger="armbridge.daemon"):
        got = scheduling.realtime(priority, lock_memory=False)
    assert got.kernel_preemption == (model, "kernel config, dynamic default")
    assert f"kernel preemption {model} (kernel config, dynamic default)" in caplog.records[0].getMessage()
    kernel = [r.getMessage() for r in caplog.records
              if r.levelno == logging.WARNING and "preempts none of its own code" in r.getMessage()]
    assert len(kernel) == (1 if warned else 0)
    if warned:
        assert f"preemption model '{model}'" in kernel[0] and "boot with preempt=full" in kernel[0] \
            and "PREEMPT_RT" in kernel[0]


def test_the_running_kernels_model_is_read_without_raising():
    """On this machine, whatever it is: one of the models, and a source whenever it is known."""
    model, source = scheduling.kernel_preemption()
    assert model in ("none", "voluntary", "full", "lazy", "rt", "unknown")
    assert (model == "unknown") == (source == "")


def test_a_cpu_that_does_not_exist_is_refused_with_the_cpus_there_are(caplog):
    n = os.cpu_count() or 1
    before = os.sched_getaffinity(0)
    with caplog.at_level(logging.WARNING, logger="armbridge.daemon"):
        got = scheduling.realtime(0, lock_memory=False, cpus=(n + 7,))
    assert got.cpus is None and got.priority == 0
    assert f"CPU affinity [{n + 7}]" in caplog.text and "the CPUs this process may use" in caplog.text
    assert os.sched_getaffinity(0) == before


_PERMITTED = """
import os, sys
sys.path.insert(0, sys.argv[1])
from armbridge.daemon import scheduling
def locked_kb():
    return int([l for l in open("/proc/self/status") if l.startswith("VmLck:")][0].split()[1])
cpus0 = os.sched_getaffinity(0)
got = scheduling.realtime(7, lock_memory=True, cpus=(0,))
bytearray(1 << 20)  # touched after mlockall(MCL_FUTURE): locked too
print(got.priority, got.memory_locked, got.cpus, got.refused)
print(os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO,
      os.sched_getparam(0).sched_priority, locked_kb() > 1024, os.sched_getaffinity(0) == {0})
scheduling.restore(got)
print(os.sched_getscheduler(0) == os.SCHED_OTHER, locked_kb() == 0, os.sched_getaffinity(0) == cpus0)
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO and mlockall need root here")
def test_permitted_fifo_locked_pinned_then_restored():
    """Where permitted (root): SCHED_FIFO at the priority asked, memory locked (VmLck), the thread on the
    CPUs asked; restore() puts back normal scheduling, unlocked memory and the old affinity."""
    out = subprocess.run([sys.executable, "-c", _PERMITTED, str(REPO)], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    assert out == ["7 True (0,) []", "True 7 True True", "True True True"]


def test_config_keys_and_their_checks(tmp_path):
    d = load_config(None).daemon
    assert (d.realtime_priority, d.lock_memory, d.cpus) == (50, True, ())
    assert from_mapping({"daemon": {"cpus": [1], "lock_memory": False}}).daemon.cpus == (1,)
    with pytest.raises(ConfigError, match=r"\[daemon\] cpus: CPU numbers are integers"):
        from_mapping({"daemon": {"cpus": [1.5]}}, source="rig.toml")
    with pytest.raises(ConfigError, match=r"cpus\[0\]"):
        from_mapping({"daemon": {"cpus": [-1]}}, source="rig.toml")


def test_the_daemon_asks_for_it_and_gives_the_thread_back(caplog, monkeypatch):
    """Daemon.run applies [daemon] realtime_priority / lock_memory / cpus to its thread once the links are
    open (one "control loop:" line) and restores the thread's scheduling when the loop ends."""
    from armbridge.daemon import Daemon
    cfg = from_mapping({"daemon": {"realtime_priority": 3, "lock_memory": False}})
    d = Daemon(cfg, ["loop://sched-test"], record=False)
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    seen = []
    real = scheduling.realtime

    def spy(*a, **k):
        got = real(*a, **k)
        seen.append((a, k, os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)))
        return got
    monkeypatch.setattr(scheduling, "realtime", spy)
    with caplog.at_level(logging.INFO, logger="armbridge.daemon"):
        d.run(duration_s=0.1)
    assert seen and seen[0][:2] == ((3,), {"lock_memory": False, "cpus": ()})
    assert [r.getMessage() for r in caplog.records if r.getMessage().startswith("control loop:")]
    if os.geteuid() == 0:
        assert seen[0][2] == os.SCHED_FIFO
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


@pytest.mark.parametrize("priority", [0, 3])
def test_recorder_priority_auto_follows_the_loop(tmp_path, monkeypatch, priority):
    """[recording] process_priority = "auto" (the default): the recorder process runs normal scheduling
    when the control loop got SCHED_FIFO (it cannot hold a tick off, and under a CPU load it must keep
    up: SCHED_IDLE gets no CPU on a busy machine), SCHED_IDLE when the loop runs normal scheduling."""
    from armbridge.daemon import Daemon
    from armbridge.recorder import ProcessRecorder
    cfg = from_mapping({"daemon": {"realtime_priority": priority, "lock_memory": False},
                        "recording": {"min_free_bytes": 0}})
    assert cfg.recording.process_priority == "auto"
    d = Daemon(cfg, [f"loop://rec-prio-{priority}"], out_dir=tmp_path, prefix="p")
    policies = []
    start = ProcessRecorder.start

    def spy(self):
        r = start(self)  # returns once the child has set its policy and created the file
        policies.append(os.sched_getscheduler(self.pid))
        return r
    monkeypatch.setattr(ProcessRecorder, "start", spy)
    d.run(duration_s=0.1)
    fifo = priority > 0 and os.geteuid() == 0
    assert policies == [os.SCHED_OTHER if fifo else os.SCHED_IDLE]


def _cpus_allowed(pid: int) -> set[int]:
    return set(os.sched_getaffinity(pid))


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to keep the recorder off the loop's")
def test_the_recorder_process_runs_off_the_cpus_the_loop_is_pinned_to(tmp_path, monkeypatch):
    """[daemon] cpus pins the control thread; the recorder process, started from that thread, would inherit
    its CPUs and compress its chunks beside the loop (measured: a ~1 ms pass every 0.5 s that held the
    kernel's delivery of one state in two hundred). It runs on the CPUs the loop is not pinned to."""
    from armbridge.daemon import Daemon
    from armbridge.recorder import ProcessRecorder
    mine = sorted(os.sched_getaffinity(0))
    loop_cpu = mine[0]
    cfg = from_mapping({"daemon": {"realtime_priority": 0, "lock_memory": False, "cpus": [loop_cpu]},
                        "recording": {"min_free_bytes": 0}})
    d = Daemon(cfg, ["loop://rec-cpus"], out_dir=tmp_path, prefix="c")
    seen = []
    start = ProcessRecorder.start

    def spy(self):
        r = start(self)  # returns once the child has applied its config and created the file
        seen.append((_cpus_allowed(self.pid), _cpus_allowed(threading.get_native_id())))
        return r
    monkeypatch.setattr(ProcessRecorder, "start", spy)
    d.run(duration_s=0.1)
    recorder, control = seen[0]
    assert control == {loop_cpu}
    assert recorder == set(mine) - {loop_cpu}
    assert os.sched_getaffinity(0) == set(mine)  # the thread got its CPUs back


def test_other_cpus_are_the_ones_before_less_the_loops_or_all_when_none_is_left():
    before = {0, 1, 2, 3}
    assert scheduling.other_cpus(scheduling.Applied(cpus=(1,), previous=(0, 0, before))) == (0, 2, 3)
    assert scheduling.other_cpus(scheduling.Applied(cpus=(0, 1, 2, 3), previous=(0, 0, before))) == (0, 1, 2, 3)


def test_a_recorder_config_with_cpus_that_are_not_cpu_numbers_is_refused(tmp_path):
    from armbridge.recorder.sink import RecorderConfig
    with pytest.raises(ValueError, match="cpus must be CPU numbers"):
        RecorderConfig(out_dir=tmp_path, cpus=(0, -1))
    assert RecorderConfig(out_dir=tmp_path, cpus=[1, 0]).cpus == (1, 0)

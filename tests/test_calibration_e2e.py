"""Calibration both ways (issue 11 item 7), end to end: `armbridge sim` with a rig profile and
`armbridge run` as real processes over a real PTY, the verdicts read back from the recording.

The closed-loop runs on both profiles (arming succeeds, the wrist moves the commanded way) are in
tests/test_daemon_e2e.py (`profile_demo`, test_the_bench_rig_moves_the_wrist_the_commanded_way).

On 8161f93: test_a_controller_for_another_rig_is_refused[plain sim, rig.toml encoders] fails because the
daemon arms (ACTIVE) and drives S2 against its calibration; every other test here fails there because
the simulator has no --rig-profile / --flash / --no-enc-params (it exits 2 before the daemon starts) or
the daemon no [daemon] check_calibration key (a config error, exit 2)."""

from __future__ import annotations

import signal
import time

import pytest

from tests.e2e import (RELAXED_CONFIG, DaemonProcess, SimulatorProcess, encoder_tables, read_recording,
                       recordings, run_session, wait_for, write_config)

SIM_RELAXED = ["--param", "WD_TIMEOUT_MS=400"]


def _refused_never_armed(rec, words):
    """Arming was requested and refused with `words` in the reason; nothing armed, every set-point zero."""
    states = rec.states()
    refused = [s["reason"] for s in states if s["event"] == "arm_refused"]
    assert refused and all(words in r for r in refused), states
    assert not any(s["state"] == "ACTIVE" for s in states), states
    sp = rec.topics["/arm/setpoint"]
    assert len(sp) > 100 and all(d["zero"] and not any(d["velocity"]) for _, d in sp)
    return refused


@pytest.mark.parametrize("sim_extra, config_extra, words", [
    # the bench rig's controller, a host configured for the plain rig (the defaults)
    (["--rig-profile", "bench-rig"], "",
     "controller calibration mismatch: S2 encoder sign: controller -1, host config +1 (and 9 more)"),
    # a plain controller, a host configured for the bench rig (rig.toml's encoders): arms on 8161f93
    pytest.param([], encoder_tables(),
                 "controller calibration mismatch: S2 encoder sign: controller +1, host config -1 (and 9 more)",
                 marks=pytest.mark.slow),
    # the bench rig with a controller flashed for S2 mounted +1 (its encoder is mounted -1)
    pytest.param(["--rig-profile", "bench-rig", "--flash", "ENC_SIGN_S2=1"], encoder_tables(),
                 "controller calibration mismatch: S2 encoder sign: controller +1, host config -1",
                 marks=pytest.mark.slow),
    # ... flashed for E on a 100:1 gear (it has 160:1)
    (["--rig-profile", "bench-rig", "--flash", "ENC_GEAR_E=100"], encoder_tables(),
     "controller calibration mismatch: E encoder gear ratio: controller 100, host config 160"),
], ids=["bench-sim_plain-host", "plain-sim_rig-host", "misflashed-sign", "misflashed-gear"])
def test_a_controller_for_another_rig_is_refused(tmp_path, sim_extra, config_extra, words):
    """The patient presses ARM at neutral (reach scenario, t = 1 s): the daemon has read the
    controller's ENC_* parameters by then, and refuses, naming the joint and the field."""
    rec, d, rc = run_session(tmp_path, scenario="reach", duration=3.5, sim_extra=sim_extra,
                             config_extra=config_extra)
    assert rc == 0, d.log[-2000:]
    refused = _refused_never_armed(rec, words)
    assert words in d.log  # logged as soon as it was known, not only on the arm request
    assert refused[0].startswith("arm request (button) refused: controller calibration mismatch")


@pytest.mark.parametrize("check", [pytest.param(True, marks=pytest.mark.slow), False])
def test_a_controller_without_enc_parameters(tmp_path, check):
    """Firmware that predates ENC_*: with the check on, arming waits for them and is refused; with
    `[daemon] check_calibration = false` the operator has chosen to drive it anyway: it arms, and the
    daemon said at start-up that the calibration is not checked."""
    base = RELAXED_CONFIG if check else RELAXED_CONFIG.replace("[daemon]\n", "[daemon]\ncheck_calibration = false\n")
    rec, d, rc = run_session(tmp_path, scenario="reach", duration=3.5, sim_extra=["--no-enc-params"],
                             config_base=base)
    assert rc == 0, d.log[-2000:]
    if check:
        _refused_never_armed(rec, "controller calibration not confirmed: waiting for ENC_* parameters")
    else:
        assert any(s["state"] == "ACTIVE" for s in rec.states()), rec.states()
        assert "check_calibration = false" in d.log and "NOT checked" in d.log


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_a_controller_replaced_behind_the_link_is_checked_again(tmp_path):
    """The bench rig's controller arms; it goes away and a plain controller appears behind the same
    device path (a reboot into other firmware, a swapped board): the daemon faults on the lost link,
    reads the new controller's ENC_* again, and refuses the patient's next ARM naming S2's sign."""
    link = tmp_path / "arm-tty"
    out = tmp_path / "logs"
    cfg = write_config(tmp_path, encoder_tables())
    common = dict(scenario="reach", rate_hz=250, baud=921600, seed=1)
    d = None
    try:
        with SimulatorProcess(**common, extra=SIM_RELAXED + ["--link-path", str(link), "--rig-profile",
                                                             "bench-rig"]):
            d = DaemonProcess(str(link), out, cfg, ["--duration", "30"]).start()
            assert wait_for(lambda: "armed by button" in d.log, 30), d.log[-2000:]
        assert wait_for(lambda: "FAULT" in d.log, 10), d.log[-2000:]
        with SimulatorProcess(**common, extra=SIM_RELAXED + ["--link-path", str(link)]):
            assert wait_for(lambda: "refused: controller calibration mismatch" in d.log, 30), d.log[-3000:]
            time.sleep(0.3)
            d.signal(signal.SIGTERM)
            assert d.wait(30) == 0, d.log[-2000:]
    finally:
        if d is not None:
            d.kill()
    states = read_recording(recordings(out)[0]).states()
    i_active = next(i for i, s in enumerate(states) if s["state"] == "ACTIVE")
    i_fault = next(i for i, s in enumerate(states) if s["event"] == "fault")
    assert i_active < i_fault
    later = states[i_fault + 1:]
    assert any(s["event"] == "arm_refused" and "S2 encoder sign: controller +1, host config -1" in s["reason"]
               for s in later), later
    assert not any(s["state"] == "ACTIVE" for s in later), later

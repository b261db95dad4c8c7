"""Loopback firmware simulator: the motor controller (regulator level) and the transducer board.

It shares only the dialect (armbridge.drivers.armlink) with the host, never bridge/, so a bug on one side cannot
hide the same bug on the other.

    from armbridge.firmware_sim import Simulator, SimConfig
    with Simulator(SimConfig(lockstep=True, seed=1)) as sim:
        print(sim.device_path)
"""

from armbridge.firmware_sim.scenarios import Scenario, ScenarioError, scenario_names
from armbridge.firmware_sim.simulator import DEFAULT_POSE, SimConfig, Simulator

__all__ = ["Simulator", "SimConfig", "Scenario", "ScenarioError", "scenario_names", "DEFAULT_POSE"]

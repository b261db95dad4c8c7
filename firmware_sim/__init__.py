"""Loopback firmware simulator: the motor controller (regulator level) and the transducer board.

It shares only the dialect (drivers.armlink) with the host, never bridge/, so a bug on one side cannot
hide the same bug on the other.

    from firmware_sim import Simulator, SimConfig
    with Simulator(SimConfig(lockstep=True, seed=1)) as sim:
        print(sim.device_path)
"""

from firmware_sim.scenarios import Scenario, ScenarioError, scenario_names
from firmware_sim.simulator import DEFAULT_POSE, SimConfig, Simulator

__all__ = ["Simulator", "SimConfig", "Scenario", "ScenarioError", "scenario_names", "DEFAULT_POSE"]

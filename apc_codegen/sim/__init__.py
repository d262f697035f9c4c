"""Closed loops on the linear model: the named scenarios and the simulation over them."""

from apc_codegen.sim.closed_loop import SimResult, simulate
from apc_codegen.sim.scenarios import SCENARIOS, Scenario, scenario

__all__ = ["SCENARIOS", "Scenario", "SimResult", "scenario", "simulate"]

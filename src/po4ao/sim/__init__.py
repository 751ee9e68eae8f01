"""The embedded fast AO simulator (torch): atmosphere, DM, Shack-Hartmann, delay, calibration."""

from .scenarios import SCENARIOS, Scenario, get_scenario
from .system import AOSystem

__all__ = ["AOSystem", "Scenario", "SCENARIOS", "get_scenario"]

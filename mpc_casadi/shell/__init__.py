"""Controller shell: what every controller shares (acceptance, fallback ladder, step records)."""

from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.shell.records import StepCounters, StepRecord

__all__ = ["FallbackSettings", "StepCounters", "StepRecord"]

"""Controller shell: what every controller shares (screening, gate, fallback ladder, records)."""

from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.shell.records import StepCounters, StepRecord

__all__ = ["FallbackSettings", "StepCounters", "StepRecord"]

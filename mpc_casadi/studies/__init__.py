"""Parameter studies at scale: sweep tunings, plants, noise and scenarios on Dask, to Parquet.

Entry points: :class:`Study` (what to sweep, from keyword arguments or a TOML file; the cases of
any model and controller come from a :class:`CaseFactory`, the Delphin2 tank test by default),
:func:`run_study` (run it serially, on Dask's local schedulers, a ``LocalCluster`` or a remote
cluster; rows streamed to Parquet, resumable), and the command ``mpc-casadi sweep STUDY.toml``.
"""

from mpc_casadi.studies.factory import CaseFactory, CaseSetup, FactorySpecError
from mpc_casadi.studies.spec import Distribution, Scenario, Study, StudySpecError
from mpc_casadi.studies.study_run import StudyResult, run_study

__all__ = [
    "CaseFactory",
    "CaseSetup",
    "Distribution",
    "FactorySpecError",
    "Scenario",
    "Study",
    "StudyResult",
    "StudySpecError",
    "run_study",
]

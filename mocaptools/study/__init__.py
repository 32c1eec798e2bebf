"""Robustness studies: sweeps over layouts, solvers, noise, actors, takes and seeds.

The sweep's parts and keys are in :mod:`.schema`, its inputs are loaded by
:mod:`.inputs`; ``load_config`` reads and checks a TOML sweep (:mod:`.config`), ``run_study``
runs or resumes it into a results folder (:mod:`.run`), ``write_report``
turns the cells into ``report.md``, ``results.csv`` and plots (:mod:`.report`).
The command line is ``mocaptools study CONFIG.toml -o RESULTS_DIR``.
"""

from .config import load_config
from .schema import Cell, LayoutSpec, NoiseCondition, SolverSpec, StudyConfig, stable_hash
from .run import StudyRun, run_study

__all__ = ["Cell", "LayoutSpec", "NoiseCondition", "SolverSpec", "StudyConfig", "StudyRun", "load_config",
           "run_study", "stable_hash"]

"""Robustness studies: sweeps over layouts, solvers, noise, actors, takes and seeds.

``load_config`` reads and checks a TOML sweep (:mod:`.config`), ``run_study``
runs or resumes it into a results folder (:mod:`.run`), ``write_report``
turns the cells into ``report.md``, ``results.csv`` and plots (:mod:`.report`).
The command line is ``mocaptools study CONFIG.toml -o RESULTS_DIR``.
"""

from .config import Cell, LayoutSpec, NoiseCondition, SolverSpec, StudyConfig, load_config, stable_hash
from .run import StudyRun, run_study

__all__ = ["Cell", "LayoutSpec", "NoiseCondition", "SolverSpec", "StudyConfig", "StudyRun", "load_config",
           "run_study", "stable_hash"]

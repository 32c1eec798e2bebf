"""Marker positions → blendshape weights (paper §3.1), and trained models on disk.

Solvers are scikit-learn estimators registered in the ``mocaptools.solvers``
entry-point group: ``sogp`` (:class:`SOGPRegressor`, the paper's), ``gp``,
``ridge`` (learned on a ROM) and ``lsq``, ``prior`` (rig-aware). A
:class:`Model` ties one to a layout, the ROM normalisation and provenance.

Modules: ``sogp`` (the paper's solver), ``learned`` (exact GP, ridge),
``rigaware`` (bounded LSQ, prior), ``kernels`` (shared by the GP solvers),
``estimator`` (tags and saved state), ``model`` (a trained model on disk).
"""

from .learned import ExactGPSolver, RidgeSolver
from .model import Model, load_model, save_model, train_model
from .pairs import Normaliser, flatten_markers, training_pairs, unflatten_markers
from .params import SolverParameterError
from .qp import box_qp, smooth_box_qp
from .rigaware import BoundedLSQSolver, PriorLSQSolver, RigSolveResult, estimate_noise, estimate_noise_marginal
from .sogp import SOGPRegressor

__all__ = [
    "BoundedLSQSolver", "ExactGPSolver", "Model", "Normaliser", "PriorLSQSolver", "RidgeSolver", "RigSolveResult",
    "SOGPRegressor", "SolverParameterError", "box_qp", "estimate_noise", "estimate_noise_marginal", "flatten_markers", "load_model",
    "save_model", "smooth_box_qp", "train_model", "training_pairs", "unflatten_markers",
]

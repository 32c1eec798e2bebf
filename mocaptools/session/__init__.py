"""Session: converting a take with a trained model (C3D session → curves), and calibration.

- :func:`convert` / :func:`solve_take` — the streaming session (:mod:`.stream`);
- :mod:`.model` — the trained model as the session sees it; :mod:`.steps` — head poses, fills, smoothing;
- :mod:`.report` — the session's per-frame flags and report; :mod:`.calibrate` — the actor's layout from a neutral.
"""

from .stream import (ASSIGN_GATE_M, FILLED_FROM_RIG, FLAG_NAMES, HIGH_RESIDUAL, NO_DATA, NO_POSE, FastPredict,
                      PoseBasis, Predict, Session, SessionModel, SessionOptions, assign_markers, convert,
                      load_session_model, model_rig_path, neutral_offsets, refine_poses, solve_take)

__all__ = ["ASSIGN_GATE_M", "FILLED_FROM_RIG", "FLAG_NAMES", "FastPredict", "HIGH_RESIDUAL", "NO_DATA", "NO_POSE",
           "PoseBasis", "Predict", "Session", "SessionModel", "SessionOptions", "assign_markers", "convert",
           "load_session_model", "model_rig_path", "neutral_offsets", "refine_poses", "solve_take"]

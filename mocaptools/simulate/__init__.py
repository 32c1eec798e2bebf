"""Simulate: making takes from a rig, a layout and curves (before any solve).

- :func:`simulate` — rig + layout + curves → noisy :class:`~mocaptools.MarkerTake` and its :class:`Truth`;
- :mod:`.noise` — the capture-noise models (entry points in ``mocaptools.noise``);
- :func:`foreign_capture` — another studio's take of another actor (:mod:`.foreign`), to test the default path on.
"""

from .foreign import ForeignSettings, ForeignTruth, foreign_capture
from .noise import Context, Drift, Dropout, Gaps, HeadMotion, Jitter, LabelSwap, Misplacement, NoiseModel, from_settings
from .take import Truth, model_rng, simulate

__all__ = [
    "Context", "Drift", "Dropout", "ForeignSettings", "ForeignTruth", "Gaps", "HeadMotion", "Jitter", "LabelSwap",
    "Misplacement", "NoiseModel", "Truth", "foreign_capture", "from_settings", "model_rng", "simulate",
]

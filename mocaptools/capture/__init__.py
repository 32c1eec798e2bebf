"""Capture: simulate sessions, stabilise the head, fill gaps.

- :func:`simulate` — rig + layout + curves → noisy :class:`~mocaptools.MarkerTake` and its truth;
- :mod:`.noise` — the noise models (entry points in ``mocaptools.noise``);
- :func:`stabilise` — robust per-frame rigid fit that removes head motion;
- :func:`fill_gaps` — spline and rigid-body gap filling;
- :class:`RigidMotion` — per-frame head poses (written as BVH by :mod:`mocaptools.io.bvh`).
"""

from .gaps import Filled, fill_gaps
from .noise import Context, Drift, Dropout, Gaps, HeadMotion, Jitter, LabelSwap, Misplacement, NoiseModel, from_settings
from ..pose import RigidMotion, weighted_kabsch
from .simulate import Truth, simulate
from .stabilise import Stabilised, stabilise

__all__ = [
    "Context", "Drift", "Dropout", "Filled", "Gaps", "HeadMotion", "Jitter", "LabelSwap", "Misplacement",
    "NoiseModel", "RigidMotion", "Stabilised", "Truth", "fill_gaps", "from_settings", "simulate", "stabilise",
    "weighted_kabsch",
]

"""Capture: cleaning marker tracks (no model): labels, gaps, head stabilisation.

- :func:`stabilise` — robust per-frame rigid fit that removes head motion;
- :func:`fill_gaps` — spline and rigid-body gap filling;
- :mod:`.labels` — matching a vendor's labels to the layout's, or assigning unlabelled markers;
- :class:`RigidMotion` — per-frame head poses (written as BVH by :mod:`mocaptools.io.bvh`).

Making takes is :mod:`mocaptools.simulate`; converting them with a model is :mod:`mocaptools.session`.
"""

from .gaps import Filled, fill_gaps
from ..pose import RigidMotion, weighted_kabsch
from .stabilise import Stabilised, stabilise

__all__ = ["Filled", "RigidMotion", "Stabilised", "fill_gaps", "stabilise", "weighted_kabsch"]

"""Example mocaptools plugin: farthest-point-sampling marker layouts (entry point ``fps``)."""

from .layout import FPSLayout

__all__ = ["FPSLayout"]
__version__ = "0.1.0"

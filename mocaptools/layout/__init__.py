"""Marker layouts: where to glue the markers (paper §5–6 and beyond).

``Layout``/``Marker`` (core) load without heavy imports; the methods load on
first use: ``KMeansLayout`` (paper §6.1), ``GreedyLayout``, ``QRLayout`` and
``RobustLayout`` (error-driven), ``place_empirical`` (STAR/MAN sets from the 68 landmarks) and
``write_template`` (placement sheets).
"""

from importlib import import_module
from typing import Any

from .core import EXPRESSION, STABILISATION, Layout, Marker, vertex_markers, vertex_triangles

_LAZY = {
    "KMeansLayout": ("kmeans", "KMeansLayout"),
    "GreedyLayout": ("greedy", "GreedyLayout"),
    "QRLayout": ("greedy", "QRLayout"),
    "RobustLayout": ("robust", "RobustLayout"),
    "place_empirical": ("empirical", "place"),
    "empirical_names": ("empirical", "names"),
    "write_template": ("template", "write_template"),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(import_module(f".{module}", __name__), attr)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["EXPRESSION", "STABILISATION", "Layout", "Marker", "vertex_markers", "vertex_triangles", *_LAZY]

"""A marker layout: named points on the skin, with mirror partners and roles.

A marker is a triangle of the rig plus barycentric coordinates (a marker on a
vertex is a one-hot barycentric), so it follows the skin exactly under any
expression and transfers to every actor with the same topology. On disk a
layout is JSON a technician can read and edit; it records how it was made.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LayoutError, ReadError
from ..files import atomic_path, check_format, json_default, read_json

EXPRESSION = "expression"
STABILISATION = "stabilisation"
FORMAT_TAG = "mocaptools.layout"
FORMAT_VERSION = 1


@dataclass
class Marker:
    """One marker glued on the skin.

    ``triangle`` and ``bary`` place it on the rig surface; ``vertex`` is the
    nearest vertex (informative, and the placement of vertex-based methods).
    """

    name: str
    triangle: int
    bary: tuple[float, float, float]
    vertex: int | None = None
    mirror: str | None = None
    role: str = EXPRESSION
    note: str = ""

    def __post_init__(self) -> None:
        self.triangle = int(self.triangle)
        self.bary = tuple(float(b) for b in self.bary)  # type: ignore[assignment]
        if self.vertex is not None:
            self.vertex = int(self.vertex)
        if self.role not in (EXPRESSION, STABILISATION):
            raise LayoutError(f"marker {self.name!r}: role must be {EXPRESSION!r} or {STABILISATION!r}, got {self.role!r}")


@dataclass
class Layout:
    """An ordered set of markers plus provenance (method, K, seed, rig, ROM files...)."""

    markers: list[Marker]
    name: str = ""
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [m.name for m in self.markers]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise LayoutError(f"layout {self.name!r}: duplicate marker names {dup}")

    def __len__(self) -> int:
        return len(self.markers)

    @property
    def labels(self) -> list[str]:
        return [m.name for m in self.markers]

    @property
    def triangles(self) -> np.ndarray:
        return np.array([m.triangle for m in self.markers], dtype=np.int64)

    @property
    def barycentric(self) -> np.ndarray:
        return np.array([m.bary for m in self.markers], dtype=np.float64).reshape(-1, 3)

    @property
    def stabilisation(self) -> np.ndarray:
        """Boolean mask of head-stabilisation markers."""
        return np.array([m.role == STABILISATION for m in self.markers], dtype=bool)

    def check(self, rig) -> None:
        """Raise :class:`LayoutError` unless every marker lies on a triangle of ``rig``."""
        bad = [m.name for m in self.markers if not 0 <= m.triangle < rig.n_triangles]
        if bad:
            raise LayoutError(
                f"layout {self.name!r} does not fit rig {rig.name!r}: markers {bad[:5]} "
                f"refer to triangles beyond its {rig.n_triangles}"
            )

    def point_rig(self, rig) -> tuple[np.ndarray, np.ndarray]:
        """Neutral marker positions (K, 3) and marker deltas (L, K, 3) on ``rig``."""
        self.check(rig)
        return rig.at_points(self.triangles, self.barycentric)

    def positions(self, rig) -> np.ndarray:
        """Neutral marker positions on ``rig``, metres (K, 3)."""
        return self.point_rig(rig)[0]

    def tracks(self, rig, weights: np.ndarray) -> np.ndarray:
        """Virtual marker trajectories (N, K, 3) for weights (N, L): noise-free capture."""
        x0, D = self.point_rig(rig)
        W = np.asarray(weights, dtype=np.float64)
        K = x0.shape[0]
        return (W @ D.reshape(D.shape[0], -1)).reshape(-1, K, 3) + x0

    def subset(self, names: list[str]) -> "Layout":
        by = {m.name: m for m in self.markers}
        return Layout([by[n] for n in names], self.name, dict(self.provenance))

    # -- JSON ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT_TAG,
            "version": FORMAT_VERSION,
            "name": self.name,
            "provenance": self.provenance,
            "markers": [{k: v for k, v in asdict(m).items() if v not in (None, "")} | {"bary": list(m.bary)} for m in self.markers],
        }

    def save(self, path: str | Path, *, extra: dict[str, Any] | None = None,
             inputs: tuple[str | Path, ...] = ()) -> Path:
        """Write the layout as JSON (atomically, never over one of ``inputs``); ``extra`` adds top-level keys."""
        path = Path(path)
        data = self.to_dict() | (extra or {})
        with atomic_path(path, inputs=inputs) as tmp:
            tmp.write_text(json.dumps(data, indent=1, default=json_default) + "\n", encoding="utf-8")
        return path

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "layout") -> "Layout":
        check_format(data, FORMAT_TAG, FORMAT_VERSION, source, "layout")
        entries, provenance = data.get("markers"), data.get("provenance", {})
        if not isinstance(entries, list) or not entries or not all(isinstance(m, dict) for m in entries):
            raise ReadError(f"{source}: 'markers' must be a non-empty list of marker objects")
        if not isinstance(provenance, dict):
            raise ReadError(f"{source}: 'provenance' must be an object")
        try:
            markers = [
                Marker(
                    name=str(m["name"]), triangle=int(m["triangle"]), bary=tuple(m["bary"]),
                    vertex=m.get("vertex"), mirror=m.get("mirror"),
                    role=m.get("role", EXPRESSION), note=m.get("note", ""),
                )
                for m in entries
            ]
            for m in markers:
                if len(m.bary) != 3 or not abs(sum(m.bary) - 1) <= 1e-6 or not min(m.bary) >= -1e-9:
                    raise ReadError(f"{source}: marker {m.name!r} has barycentric coordinates {m.bary} that do not sum to 1")
            return cls(markers, str(data.get("name", "")), dict(provenance))
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise ReadError(f"{source}: bad marker entry ({type(exc).__name__}: {exc})") from None
        except LayoutError as exc:
            raise ReadError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> "Layout":
        path = Path(path)
        return cls.from_dict(read_json(path, "layout file"), source=str(path))




def vertex_markers(rig, vertices: np.ndarray, *, prefix: str = "M", **provenance: Any) -> Layout:
    """A layout with one marker on each given vertex (any triangle holding it, one-hot barycentric)."""
    vertices = np.asarray(vertices, dtype=np.int64)
    tri_of, corner_of = vertex_triangles(rig)
    missing = vertices[tri_of[vertices] < 0]
    if missing.size:
        raise LayoutError(f"rig {rig.name!r}: vertices {missing[:5].tolist()} belong to no triangle")
    markers = []
    for i, v in enumerate(vertices):
        bary = [0.0, 0.0, 0.0]
        bary[corner_of[v]] = 1.0
        markers.append(Marker(f"{prefix}{i + 1:02d}", int(tri_of[v]), tuple(bary), int(v)))
    return Layout(markers, provenance.pop("name", ""), provenance)


def vertex_triangles(rig) -> tuple[np.ndarray, np.ndarray]:
    """For every vertex, one triangle holding it and its corner index (−1 if none)."""
    tri_of = -np.ones(rig.n_vertices, dtype=np.int64)
    corner_of = np.zeros(rig.n_vertices, dtype=np.int64)
    T = rig.triangles
    for c in (2, 1, 0):
        tri_of[T[:, c]] = np.arange(T.shape[0])
        corner_of[T[:, c]] = c
    return tri_of, corner_of

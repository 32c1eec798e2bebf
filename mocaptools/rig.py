"""The face rig: a neutral mesh plus L blendshape deltas (paper eq. 1).

``B_i = B_0 + sum_l w_i^l B^l``. Everything downstream (virtual markers,
ground-truth meshes, the rig-aware solver, the error measures) is a linear
map of the weights, so the rig keeps its deltas as one ``(L, P*3)`` matrix
and evaluates a whole sequence with one matrix product per chunk.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MocapError

#: Frames evaluated per matrix product: bounds the temporary memory of long takes.
DEFAULT_CHUNK = 256


@dataclass(eq=False)
class Rig:
    """A blendshape face rig.

    Parameters
    ----------
    neutral : array of shape (n_vertices, 3)
        Neutral pose in metres (float64).
    triangles : int array of shape (n_triangles, 3)
    deltas : array of shape (n_shapes, n_vertices, 3)
        Blendshape offsets from the neutral, metres. Stored as float32: this is
        the precision glTF carries, and it halves the memory and time of
        :meth:`evaluate` (errors stay below 1e-5 mm on a face).
    shape_names : list of str
    landmarks : dict of str to int array
        Named landmark sets, e.g. ``{"multipie68": ids}`` (68 vertex ids).
    regions : dict of str to int array
        Named vertex sets, e.g. ``{"face": ids}``.
    name : str
    meta : dict
        Free-form provenance (source file, actor...).
    """

    neutral: np.ndarray
    triangles: np.ndarray
    deltas: np.ndarray
    shape_names: list[str]
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    regions: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.neutral = np.ascontiguousarray(self.neutral, dtype=np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int64)
        self.deltas = np.ascontiguousarray(self.deltas, dtype=np.float32)
        self.shape_names = [str(s) for s in self.shape_names]
        self.landmarks = {k: np.asarray(v, dtype=np.int64) for k, v in self.landmarks.items()}
        self.regions = {k: np.asarray(v, dtype=np.int64) for k, v in self.regions.items()}
        P = self.neutral.shape[0]
        if self.neutral.ndim != 2 or self.neutral.shape[1] != 3:
            raise MocapError(f"rig {self.name!r}: neutral must be (n_vertices, 3), got {self.neutral.shape}")
        if self.deltas.ndim != 3 or self.deltas.shape[1:] != (P, 3):
            raise MocapError(f"rig {self.name!r}: deltas must be (n_shapes, {P}, 3), got {self.deltas.shape}")
        if len(self.shape_names) != self.deltas.shape[0]:
            raise MocapError(
                f"rig {self.name!r}: {len(self.shape_names)} shape names for {self.deltas.shape[0]} shapes"
            )
        if len(set(self.shape_names)) != len(self.shape_names):
            raise MocapError(f"rig {self.name!r}: duplicate shape names")
        if self.triangles.size and (self.triangles.min() < 0 or self.triangles.max() >= P):
            raise MocapError(f"rig {self.name!r}: triangle indices outside [0, {P})")
        for kind, sets in (("landmark", self.landmarks), ("region", self.regions)):
            for k, ids in sets.items():
                if ids.size and (ids.min() < 0 or ids.max() >= P):
                    raise MocapError(f"rig {self.name!r}: {kind} set {k!r} has vertex ids outside [0, {P})")
        self._flat = self.deltas.reshape(self.deltas.shape[0], -1)

    # -- sizes -------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    @property
    def n_shapes(self) -> int:
        return self.deltas.shape[0]

    @property
    def n_triangles(self) -> int:
        return self.triangles.shape[0]

    # -- evaluation --------------------------------------------------------
    def _check_weights(self, weights: np.ndarray) -> np.ndarray:
        W = np.asarray(weights, dtype=np.float64)
        if W.ndim == 1:
            W = W[None]
        if W.ndim != 2 or W.shape[1] != self.n_shapes:
            raise MocapError(f"rig {self.name!r}: weights must be (n_frames, {self.n_shapes}), got {W.shape}")
        return W

    def _product(self, weights: np.ndarray, dtype: type, chunk: int, offset: np.ndarray | None) -> np.ndarray:
        W = self._check_weights(weights)
        out = np.empty((W.shape[0], self._flat.shape[1]), dtype=dtype)
        D = self._flat if dtype == np.float32 else self._flat.astype(dtype)
        for s in range(0, W.shape[0], chunk):
            block = out[s : s + chunk]
            np.matmul(W[s : s + chunk].astype(dtype), D, out=block)
            if offset is not None:
                block += offset  # while the chunk is still in cache
        return out.reshape(W.shape[0], self.n_vertices, 3)

    def displacements(
        self, weights: np.ndarray, *, dtype: type = np.float32, chunk: int = DEFAULT_CHUNK
    ) -> np.ndarray:
        """Vertex offsets from the neutral, shape (n_frames, n_vertices, 3).

        One BLAS matrix product per ``chunk`` frames. Use this rather than
        differencing two :meth:`evaluate` results: it avoids cancelling the
        neutral's large coordinates.
        """
        return self._product(weights, dtype, chunk, None)

    def evaluate(
        self, weights: np.ndarray, *, dtype: type = np.float32, chunk: int = DEFAULT_CHUNK
    ) -> np.ndarray:
        """Meshes for a weight sequence (paper eq. 1), shape (n_frames, n_vertices, 3).

        float32 by default (3,000 ICT frames take 0.4 GB instead of 0.8 GB);
        pass ``dtype=np.float64`` for a double-precision result.
        """
        return self._product(weights, dtype, chunk, self.neutral.reshape(-1).astype(dtype))

    def at_points(self, triangles: np.ndarray, barycentric: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Neutral (K, 3) and deltas (L, K, 3) of K surface points.

        A point is a triangle index and barycentric coordinates; a point on a
        vertex is any triangle holding it with a one-hot barycentric. The
        result is itself a tiny linear rig: virtual markers follow the skin
        exactly.
        """
        tri = np.asarray(triangles, dtype=np.int64)
        bary = np.asarray(barycentric, dtype=np.float64)
        corners = self.triangles[tri]  # (K, 3)
        neutral = np.einsum("kc,kcx->kx", bary, self.neutral[corners])
        deltas = np.einsum("kc,lkcx->lkx", bary, self.deltas[:, corners].astype(np.float64))
        return neutral, deltas

    # -- geometry ----------------------------------------------------------
    def motion_range(self) -> np.ndarray:
        """Largest displacement of each vertex under any single shape, metres (P,)."""
        return np.sqrt((self.deltas.astype(np.float64) ** 2).sum(-1)).max(0) if self.n_shapes else np.zeros(self.n_vertices)

    def moving_vertices(self, threshold: float = 1e-3) -> np.ndarray:
        """Ids of vertices that some shape moves by more than ``threshold`` metres."""
        return np.flatnonzero(self.motion_range() > threshold)

    def bounds(self) -> np.ndarray:
        """Axis-aligned bounding box of the neutral, ``[[min xyz], [max xyz]]`` metres."""
        return np.stack([self.neutral.min(0), self.neutral.max(0)])

    def landmark_positions(self, name: str = "multipie68") -> np.ndarray:
        """Neutral positions of a landmark set, (n_landmarks, 3)."""
        if name not in self.landmarks:
            raise MocapError(f"rig {self.name!r} has no landmark set {name!r} (it has: {sorted(self.landmarks) or 'none'})")
        return self.neutral[self.landmarks[name]]

    def trimesh(self, weights: np.ndarray | None = None):
        """The neutral (or the pose at one weight vector) as a :class:`trimesh.Trimesh`."""
        import trimesh

        verts = self.neutral if weights is None else self.evaluate(weights, dtype=np.float64)[0]
        return trimesh.Trimesh(verts, self.triangles, process=False)

    def subset_vertices(self, ids: Sequence[int] | np.ndarray) -> "Rig":
        """The rig restricted to some vertices; triangles not fully inside are dropped."""
        ids = np.asarray(ids, dtype=np.int64)
        remap = -np.ones(self.n_vertices, dtype=np.int64)
        remap[ids] = np.arange(ids.size)
        tri = remap[self.triangles]
        tri = tri[(tri >= 0).all(1)]

        def keep(sets: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            out = {}
            for k, v in sets.items():
                r = remap[v]
                if (r >= 0).all():
                    out[k] = r
            return out

        return Rig(
            self.neutral[ids], tri, self.deltas[:, ids], list(self.shape_names),
            keep(self.landmarks), keep(self.regions), self.name, dict(self.meta),
        )

    def shape_index(self, names: Sequence[str]) -> np.ndarray:
        """Indices of shapes by exact name."""
        lookup = {n: i for i, n in enumerate(self.shape_names)}
        missing = [n for n in names if n not in lookup]
        if missing:
            raise MocapError(f"rig {self.name!r} has no shapes {missing}")
        return np.array([lookup[n] for n in names], dtype=np.int64)

"""A trained marker → weight model: layout, ROM normalisation, solver state, provenance.

On disk a model is one ``.npz`` file read with ``allow_pickle=False``: a
JSON header (format tag, version, solver name and settings, the layout,
rig name, shape names, provenance) stored as UTF-8 bytes under ``header``,
and plain float arrays (``normaliser/…``, ``solver/…``, ``neutral``).
Loading never executes code from the file.

Missing markers (NaN samples) at prediction time:

- rig-aware solvers (``lsq``, ``prior``) drop the missing coordinates frame
  by frame (a frame with no marker at all gets the prior or, with
  smoothing, is bridged by its neighbours);
- learned solvers (``sogp``, ``gp``, ``ridge``) refuse with a
  :class:`~mocaptools.errors.SolveError` unless ``missing="neutral"``,
  which fills a missing marker with its neutral position (the model then
  reads that marker as "not moving").
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..linalg import finite_points
from .. import __version__, registry
from ..curves import Curves
from ..errors import ConfigError, MocapError, ReadError, SolveError, WriteError
from ..files import check_format
from ..io import atomic_path, json_default
from ..io.npzfmt import load_arrays, write_arrays
from ..layout import Layout
from ..markers import MarkerTake, jitter
from .pairs import Normaliser, flatten_markers
from .params import TYPICAL_NOISE_MM

FORMAT_TAG = "mocaptools.model"
FORMAT_VERSION = 1
GROUP = "mocaptools.solvers"
#: The solver ``train`` uses unless told otherwise: the most accurate on noisy captures
#: (docs/measurements.md); the paper's SOGP is ``--solver sogp``.
DEFAULT_SOLVER = "prior"
#: Markers further than this (metres, median) from the model's neutral are not in the rig's frame.
MAX_MEDIAN_OFFSET = 0.5


#: Marker spacings this many times the layout's (or less than its inverse) mean wrong units.
UNITS_RATIO = 3.0


def check_spacing(X: np.ndarray, neutral: np.ndarray, source: str, declared: str) -> None:
    """Raise :class:`ReadError` when the markers' spacing is far from the layout's: wrong units, or no real markers.

    ``X`` (N, K, 3) in the model's marker order, NaN where missing; the
    frame with the most markers seen is compared with ``neutral`` (K, 3).
    Markers all at one point (spacing 0) fail as well as millimetres read as metres.
    """
    seen = np.isfinite(X[..., 0])
    rows = np.flatnonzero(seen.sum(1) >= 3)
    if rows.size == 0:
        return
    f = rows[np.argmax(seen[rows].sum(1))]
    cols = np.flatnonzero(seen[f])
    P = X[f, cols]
    Q = neutral[cols]
    d_take = np.linalg.norm(P[:, None] - P[None], axis=-1)
    d_lay = np.linalg.norm(Q[:, None] - Q[None], axis=-1)
    iu = np.triu_indices(cols.size, 1)
    ratio = float(np.median(d_take[iu]) / max(np.median(d_lay[iu]), 1e-12))
    if not 1 / UNITS_RATIO <= ratio <= UNITS_RATIO:
        raise ReadError(
            f"{source}: markers are {ratio:.3g} times as far apart as on the model's layout "
            f"(the file says its units are {declared!r}): wrong units? pass units mm, cm or m"
        )


def solver_class(name: str):
    """The solver class registered as ``name`` in ``mocaptools.solvers``."""
    return registry.get(GROUP, name)


def is_rig_aware(solver: Any) -> bool:
    """True for solvers that read metric marker positions (``input_space = "metric"``)."""
    return getattr(solver, "input_space", "normalised") == "metric"


@dataclass
class Model:
    """A solver trained for one rig and one layout.

    Parameters
    ----------
    layout : Layout
    normaliser : Normaliser
        ROM statistics of the marker inputs (paper §4.3).
    solver : estimator
        Fitted; learned solvers see normalised inputs, rig-aware ones metres.
    solver_name : str
        Its name in the ``mocaptools.solvers`` registry.
    rig_name : str
    shape_names : list of str
    neutral : array of shape (n_markers, 3)
        Neutral marker positions on the training rig, metres.
    provenance : dict
        ROM files, jitter, seed, mocaptools version...
    """

    layout: Layout
    normaliser: Normaliser
    solver: Any
    solver_name: str
    rig_name: str
    shape_names: list[str]
    neutral: np.ndarray
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        return self.layout.labels

    @property
    def n_markers(self) -> int:
        return len(self.layout)

    @property
    def rig_path(self) -> str | None:
        """The rig file the model was trained on, when training recorded it."""
        return self.provenance.get("rig_file")

    def rig_source(self, model_path: str | Path | None = None, rig_path: str | Path | None = None,
                   mesh: str | None = None, *, why: str = "the marker fit and gap prediction need it") -> tuple[str, str | None]:
        """The rig file to read with this model, and its face mesh: ``rig_path`` if given, else the one training
        recorded (``rig_file``; a relative one is looked for beside ``model_path`` too) and its ``rig_mesh``.

        Raises :class:`ReadError` (one line, ``why`` the rig is needed) when there is none.
        """
        where = model_path if model_path is not None else "model"
        if rig_path is not None:
            return str(rig_path), mesh
        path = self.rig_path
        if not path:
            raise ReadError(f"{where}: the model records no rig file and none was given ({why}): pass --rig RIG")
        if not Path(path).exists():
            beside = Path(model_path).parent / path if model_path is not None else None
            if Path(path).is_absolute() or beside is None or not beside.exists():
                raise ReadError(f"{where}: the model's rig file {path} does not exist: pass --rig RIG")
            path = str(beside)
        return str(path), mesh if mesh is not None else self.provenance.get("rig_mesh")

    def check_rig(self, rig) -> None:
        """Raise :class:`SolveError` unless ``rig`` has this model's shapes."""
        if list(rig.shape_names) != list(self.shape_names):
            extra = sorted(set(rig.shape_names) - set(self.shape_names))[:3]
            lacking = sorted(set(self.shape_names) - set(rig.shape_names))[:3]
            raise SolveError(
                f"model was trained for rig {self.rig_name!r} with {len(self.shape_names)} shapes; rig {rig.name!r} has "
                f"{rig.n_shapes} with different names or order (only in rig: {extra}, only in model: {lacking})"
            )

    def marker_array(self, markers: MarkerTake | np.ndarray, *, source: str = "markers") -> np.ndarray:
        """Marker positions (N, K, 3) in this model's label order; raises on another layout."""
        if isinstance(markers, MarkerTake):
            missing = [l for l in self.labels if l not in markers.labels]
            if missing:
                raise SolveError(
                    f"{source}: no markers labelled {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                    f"({len(missing)} of the model's {self.n_markers}): the model was trained for layout "
                    f"{self.layout.name!r}, these markers come from another layout"
                )
            P = markers.select(self.labels).positions
        else:
            P = np.asarray(markers, dtype=np.float64)
            if P.ndim == 2 and P.shape[1] == 3 * self.n_markers:
                P = P.reshape(P.shape[0], -1, 3)
            if P.ndim != 3 or P.shape[1:] != (self.n_markers, 3):
                raise SolveError(
                    f"{source}: expected (n_frames, {self.n_markers}, 3) marker positions for this model, got {P.shape}"
                )
        finite = finite_points(P)
        if np.isinf(P).any():
            raise SolveError(f"{source}: marker positions contain infinite values")
        if finite.any():
            offset = float(np.median(np.linalg.norm(P[finite] - np.broadcast_to(self.neutral, P.shape)[finite], axis=-1)))
            if offset > MAX_MEDIAN_OFFSET:
                raise SolveError(
                    f"{source}: markers are a median {offset:.3g} m from the model's neutral markers: not in the rig's "
                    "frame or not in metres (stabilise and align the take first)"
                )
        return P

    def inputs(self, markers: MarkerTake | np.ndarray, *, missing: str = "error", source: str = "markers") -> np.ndarray:
        """The solver's input matrix for a take (normalised unless the solver is rig-aware)."""
        P = self.marker_array(markers, source=source)
        gone = np.isnan(P).any(-1)
        if gone.any() and not is_rig_aware(self.solver):
            if missing == "neutral":
                P = np.where(gone[..., None], self.neutral[None], P)
            elif missing == "error":
                frames = np.flatnonzero(gone.any(1))
                which = [self.labels[k] for k in np.flatnonzero(gone.any(0))][:5]
                raise SolveError(
                    f"{source}: {int(gone.sum())} marker samples are missing (frames {frames[0]}–{frames[-1]}, markers "
                    f"{which}); solver {self.solver_name!r} needs every marker: fill gaps first, pass missing='neutral', "
                    "or use a rig-aware solver ('lsq', 'prior')"
                )
            else:
                raise SolveError(f"missing must be 'error' or 'neutral', got {missing!r}")
        return self.transform(P)

    def transform(self, P: np.ndarray) -> np.ndarray:
        """The solver's inputs (N, 3K) of marker positions ``P`` (N, K, 3) in this model's order, metres, rig frame.

        No checks: :meth:`inputs` makes them for a take given by a user, a
        session once per take (it stabilised the markers into the rig's frame).
        Normalised by the ROM statistics unless the solver is rig-aware.
        """
        X = flatten_markers(P)
        return X if is_rig_aware(self.solver) else self.normaliser.transform(X)

    def predict_inputs(self, X: np.ndarray, *, source: str = "markers") -> np.ndarray:
        """Weights (N, L) of solver inputs ``X`` (:meth:`transform`), clipped to [0, 1] (the range of every rig weight)."""
        if X.shape[0] == 0:
            return np.zeros((0, len(self.shape_names)))
        W = np.asarray(self.solver.predict(X), dtype=np.float64).reshape(X.shape[0], -1)
        if not np.isfinite(W).all():
            raise SolveError(f"{source}: solver {self.solver_name!r} returned non-finite weights")
        return np.clip(W, 0.0, 1.0)

    def predict(self, markers: MarkerTake | np.ndarray, *, missing: str = "error", source: str = "markers") -> np.ndarray:
        """Weights (N, L), clipped to [0, 1] (the range of every rig weight)."""
        return self.predict_inputs(self.inputs(markers, missing=missing, source=source), source=source)

    def predict_curves(self, take: MarkerTake, *, missing: str = "error", source: str = "markers") -> Curves:
        """Weight curves at the take's rate."""
        W = self.predict(take, missing=missing, source=source)
        meta = {"source": source, "solver": self.solver_name, "rig": self.rig_name, "layout": self.layout.name}
        return Curves(W, list(self.shape_names), take.rate, meta=meta)


def _rom_weights(rig, roms: Sequence[Curves]) -> np.ndarray:
    if not roms:
        raise SolveError("training needs at least one ROM curve file")
    parts = []
    for c in roms:
        src = str(c.meta.get("source", "ROM curves"))
        parts.append(c.conform(rig.shape_names, source=src).weights)
    W = np.vstack(parts)
    if W.shape[0] < 2:
        raise SolveError(f"ROM has {W.shape[0]} frame(s); training needs at least 2")
    return W


def train_model(
    rig,
    layout: Layout,
    roms: Curves | Sequence[Curves],
    *,
    solver: str = DEFAULT_SOLVER,
    params: dict[str, Any] | None = None,
    jitter_mm: float | None = None,
    seed: int = 0,
    rom_files: Sequence[str] = (),
    rig_path: str | None = None,
) -> Model:
    """Train a model on virtual markers of ``layout`` on ``rig`` driven by ROM curves.

    ``jitter_mm`` adds seeded Gaussian noise (per axis, millimetres) to the
    training markers of learned solvers, which otherwise learn a map that
    amplifies any capture noise (trained noise-free, SOGP and ridge are ~10×
    worse than a plain rig fit at 0.1 mm of jitter). None =
    :data:`~mocaptools.solve.params.TYPICAL_NOISE_MM` for learned solvers;
    rig-aware ones estimate the noise from each take instead. Rig-aware solvers take the marker basis from the rig
    itself (``from_basis``) and, when they have one, their prior from the ROM.
    ``rom_files`` and ``rig_path`` are recorded in the provenance.
    """
    roms = [roms] if isinstance(roms, Curves) else list(roms)
    W = _rom_weights(rig, roms)
    x0, deltas = layout.point_rig(rig)
    X = flatten_markers(layout.tracks(rig, W))
    cls = solver_class(solver)
    metric = getattr(cls, "input_space", "normalised") == "metric"
    if jitter_mm is None:
        jitter_mm = 0.0 if metric else TYPICAL_NOISE_MM
    if jitter_mm < 0 or not np.isfinite(jitter_mm):
        raise SolveError(f"jitter must be a number of millimetres >= 0, got {jitter_mm}")
    if jitter_mm > 0:
        X = jitter(X, jitter_mm, np.random.default_rng(seed))
    norm = Normaliser.fit(X)
    params = dict(params or {})
    try:
        if metric and hasattr(cls, "from_basis"):
            extra = {"weights": W} if "weights" in inspect.signature(cls.from_basis).parameters else {}
            est = cls.from_basis(x0, deltas, **extra, **params)
        else:
            est = cls(**params).fit(norm.transform(X), W)
    except MocapError:
        raise  # a parameter out of range: scikit-learn's message names it
    except TypeError as exc:
        raise SolveError(f"solver {solver!r}: bad parameters {sorted(params)} ({exc})") from None
    provenance = {
        "rom_files": [str(f) for f in rom_files],
        "rig_file": None if rig_path is None else str(rig_path),
        "rom_frames": int(W.shape[0]),
        "jitter_mm": float(jitter_mm),
        "seed": int(seed),
        "mocaptools": __version__,
        "params": params,
    }
    return Model(layout, norm, est, solver, rig.name, list(rig.shape_names), x0, provenance)


# -- files -------------------------------------------------------------------------------


def save_model(model: Model, path: str | Path, *, inputs: Sequence[str | Path] = ()) -> Path:
    """Write ``model`` as one ``.npz`` (atomically; never over one of ``inputs``)."""
    path = Path(path)
    to_state = getattr(model.solver, "to_state", None)
    if to_state is None:
        raise WriteError(f"{path}: solver {model.solver_name!r} has no to_state(), so it cannot be saved without pickle")
    meta, arrays = to_state()
    header = {
        "format": FORMAT_TAG,
        "version": FORMAT_VERSION,
        "solver": model.solver_name,
        "solver_meta": meta,
        "layout": model.layout.to_dict(),
        "rig_name": model.rig_name,
        "shape_names": list(model.shape_names),
        "n_markers": model.n_markers,
        "labels": model.labels,
        "provenance": model.provenance,
    }
    try:
        blob = json.dumps(header, default=json_default).encode("utf-8")
    except TypeError as exc:
        raise WriteError(f"{path}: model settings are not JSON-serialisable ({exc})") from None
    data = {"header": np.frombuffer(blob, dtype=np.uint8), "neutral": model.neutral}
    data |= {f"normaliser/{k}": v for k, v in model.normaliser.to_arrays().items()}
    for k, v in arrays.items():
        v = np.asarray(v)
        if v.dtype == object:
            raise WriteError(f"{path}: solver array {k!r} is not numeric")
        data[f"solver/{k}"] = v
    with atomic_path(path, inputs=tuple(inputs)) as tmp:
        with open(tmp, "wb") as fh:
            write_arrays(fh, data)
    return path


#: Shapes of the arrays a model file holds: K markers, D = 3K coordinates, L shapes, T basis or training points.
#: Arrays a plugin solver adds are checked as numbers only; its ``from_state`` and one prediction check the rest.
ARRAY_SCHEMA: dict[str, tuple[str | int, ...]] = {
    "neutral": ("K", 3), "normaliser/mean": ("D",), "normaliser/scale": ("D",),
    "solver/basis": ("T", "D"), "solver/alpha": ("T", "L"), "solver/C": ("T", "T"), "solver/Q": ("T", "T"),
    "solver/gram": ("T", "T"), "solver/y_mean": ("L",), "solver/lin_x_mean": ("D",), "solver/lin_y_mean": ("L",),
    "solver/lin_coef": ("D", "L"), "solver/X_train_": ("T", "D"), "solver/dual_coef_": ("T", "L"),
    "solver/chol_": ("T", "T"), "solver/y_mean_": ("L",), "solver/x0_": ("D",), "solver/A_": ("D", "L"),
    "solver/prior_mean_": ("L",), "solver/prior_cov_": ("L", "L"),
}


def check_arrays(path: Path, files: dict[str, np.ndarray], n_markers: int, n_shapes: int) -> None:
    """Raise :class:`ReadError` unless every array is finite numbers of the shape :data:`ARRAY_SCHEMA` gives it."""
    dims: dict[str | int, int] = {"K": n_markers, "D": 3 * n_markers, "L": n_shapes, 3: 3}
    for name, arr in files.items():
        if name == "header":
            continue
        if arr.dtype.kind not in "fiub":
            raise ReadError(f"{path}: damaged model file (array {name!r} holds {arr.dtype}, not numbers)")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise ReadError(f"{path}: damaged model file (array {name!r} holds non-finite values)")
        spec = ARRAY_SCHEMA.get(name)
        if spec is None:
            continue
        if len(spec) == arr.ndim:
            for sym, size in zip(spec, arr.shape):
                dims.setdefault(sym, size)  # T: the first array that has it sets it
        expected = tuple(dims.get(sym, -1) for sym in spec)
        if arr.shape != expected:
            want = "×".join(str(dims.get(sym, sym)) for sym in spec)
            raise ReadError(f"{path}: damaged model file (array {name!r} is {'×'.join(map(str, arr.shape)) or 'a scalar'}, "
                            f"expected {want} for {n_markers} markers and {n_shapes} shapes)")


def _header(path: Path, files: dict[str, np.ndarray]) -> dict[str, Any]:
    """The JSON header, its fields of the right types."""
    from ..untrusted import parse_json

    if "header" not in files:
        raise ReadError(f"{path}: not a mocaptools model file (no header)")
    try:
        header = parse_json(files["header"].tobytes())
    except ValueError as exc:  # not UTF-8, not JSON, too deep, numbers out of range
        raise ReadError(f"{path}: model header is not valid JSON ({exc})") from None
    check_format(header, FORMAT_TAG, FORMAT_VERSION, path, "model")
    kinds = {"layout": dict, "solver": str, "solver_meta": dict, "rig_name": str, "shape_names": list}
    for key, kind in kinds.items():
        if not isinstance(header.get(key), kind):
            raise ReadError(f"{path}: damaged model file (header {key!r} is not a {kind.__name__})")
    if not all(isinstance(n, str) for n in header["shape_names"]) or not header["shape_names"]:
        raise ReadError(f"{path}: damaged model file (header 'shape_names' is not a list of names)")
    if not isinstance(header.get("provenance", {}), dict):
        raise ReadError(f"{path}: damaged model file (header 'provenance' is not an object)")
    return header


def load_model(path: str | Path) -> Model:
    """Read a model written by :func:`save_model` (no pickle: arrays and JSON only).

    The arrays are checked against :data:`ARRAY_SCHEMA` (shapes, numbers,
    finite) and the model predicts its own neutral before it is returned, so
    a damaged file is one :class:`ReadError` line here, never a traceback later.
    """
    path = Path(path)
    if not path.exists():
        raise ReadError(f"{path}: no such file")
    files = load_arrays(path, "a mocaptools model file")
    header = _header(path, files)
    try:
        layout = Layout.from_dict(header["layout"], source=str(path))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ReadError(f"{path}: damaged model file ({type(exc).__name__}: {exc})") from None
    check_arrays(path, files, len(layout), len(header["shape_names"]))
    try:
        norm = Normaliser.from_arrays({k.split("/", 1)[1]: v for k, v in files.items() if k.startswith("normaliser/")})
        arrays = {k.split("/", 1)[1]: v for k, v in files.items() if k.startswith("solver/")}
        cls = solver_class(header["solver"])
        solver = cls.from_state(header["solver_meta"], arrays)
        model = Model(layout, norm, solver, header["solver"], header["rig_name"], list(header["shape_names"]),
                      np.asarray(files["neutral"], dtype=np.float64), dict(header.get("provenance", {})))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise ReadError(f"{path}: damaged model file ({type(exc).__name__}: {exc})") from None
    except (SolveError, ConfigError) as exc:
        raise ReadError(f"{path}: {exc}") from None
    if model.neutral.shape != (model.n_markers, 3):
        raise ReadError(f"{path}: damaged model file (neutral markers {model.neutral.shape} for {model.n_markers} markers)")
    try:  # the solver's own state (meta numbers, plugin arrays) must give weights for the neutral face
        W = model.predict(model.neutral[None], missing="neutral", source=str(path))
    except (SolveError, TypeError, ValueError, IndexError, KeyError, AttributeError, ZeroDivisionError,
            np.linalg.LinAlgError) as exc:
        raise ReadError(f"{path}: damaged model file (cannot predict: {type(exc).__name__}: {exc})") from None
    if W.shape != (1, len(model.shape_names)):
        raise ReadError(f"{path}: damaged model file (predicts {W.shape[1]} weights for {len(model.shape_names)} shapes)")
    return model



"""Capture noise models: what an optical system and a marker technician do to clean tracks.

Each model is a small dataclass with ``apply(positions, rng, context) ->
positions`` (metres, (n_frames, n_markers, 3), NaN = missing); they are
registered as entry points in ``mocaptools.noise`` so a plugin adds its own
the same way. Models write what they did into ``context.truth`` (the head
poses, gap masks, swapped labels...), which :func:`~mocaptools.simulate.simulate`
returns as ground truth.

Magnitudes follow ``CAPTURE.md``: jitter σ 0.025–0.2 mm per axis (typical),
a low-frequency drift on top, misplacement 1–3 mm along the skin (larger
on cheeks and jaw than on eye and mouth corners).

Models run in stage order, whatever the list order: on the skin
(misplacement), then rigid head motion, then sensor noise (jitter, drift),
then visibility (gaps, dropouts), then labelling (swaps).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..errors import ConfigError
from ..params import NON_NEGATIVE, NON_NEGATIVE_INT, POSITIVE, InvalidParameterError, validate
from ..layout.geometry import DEFAULT_REGION_SCALE, region_scales
from ..markers import jitter
from ..pose import RigidMotion, euler_to_matrix

SKIN, RIGID, SENSOR, VISIBILITY, LABELLING = 0, 1, 2, 3, 4



@dataclass
class Context:
    """What a noise model may look at: the rig, the layout, the rate, the weights, and the truth so far."""

    rate: float
    labels: list[str]
    rig: Any = None
    layout: Any = None
    weights: np.ndarray | None = None
    truth: dict[str, Any] = field(default_factory=dict)


class NoiseParameterError(ConfigError, InvalidParameterError):
    """A noise model's parameter is out of range: a :class:`ConfigError` and scikit-learn's ``InvalidParameterError``."""


class NoiseModel(ABC):
    """Base of the built-in models: settings for the record, parameter checks, stage."""

    name: ClassVar[str] = ""
    stage: ClassVar[int] = SENSOR

    def settings(self) -> dict[str, Any]:
        """The model as recorded in a take's ``meta["simulation"]`` (rebuild with :func:`from_settings`)."""
        return {"name": self.name, **asdict(self)}

    #: scikit-learn's ``Interval``/``StrOptions`` per field, checked when the model is made.
    _parameter_constraints: ClassVar[dict[str, list]] = {}

    def __post_init__(self) -> None:
        validate(self, NoiseParameterError)
        self._check()

    def _check(self) -> None:
        """Checks beyond the constraints table (a model overrides it)."""

    @abstractmethod
    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        """Noisy copy of ``positions`` (n_frames, n_markers, 3), metres; may record ground truth in ``context``."""


def from_settings(settings: dict[str, Any]) -> NoiseModel:
    """A noise model from its recorded settings (``{"name": "jitter", "sigma_mm": 0.1}``)."""
    from .. import registry

    params = dict(settings)
    name = params.pop("name", None)
    if not name:
        raise ConfigError(f"noise settings {settings!r} have no 'name'")
    cls = registry.get("mocaptools.noise", name)
    try:
        return cls(**params)
    except TypeError as exc:
        raise ConfigError(f"noise {name!r}: {exc}") from None


def band_limited(rng: np.random.Generator, n: int, rate: float, cutoff_hz: float, shape: tuple[int, ...] = (),
                 order: int = 2) -> np.ndarray:
    """Zero-mean Gaussian noise with unit variance, low-passed at ``cutoff_hz`` (Butterworth magnitude).

    Filtered in the frequency domain, so any length works; scaled by the
    filter's theoretical gain, so the variance is 1 in expectation (not
    forced per sample path). Shape ``(n, *shape)``.
    """
    white = rng.standard_normal((n, *shape))
    if n < 2:
        return white
    f = np.fft.rfftfreq(n, d=1.0 / rate)
    gain = 1.0 / np.sqrt(1.0 + (f / max(cutoff_hz, 1e-12)) ** (2 * order))
    expect = np.sqrt(np.mean(np.concatenate([gain, gain[1 : (n + 1) // 2]]) ** 2))
    spec = np.fft.rfft(white, axis=0) * gain.reshape(-1, *([1] * len(shape)))
    return np.fft.irfft(spec, n=n, axis=0) / expect


@dataclass
class Jitter(NoiseModel):
    """White Gaussian noise per axis, ``sigma_mm`` (typical 0.025–0.2 mm)."""

    sigma_mm: float = 0.1
    name: ClassVar[str] = "jitter"
    stage: ClassVar[int] = SENSOR
    _parameter_constraints: ClassVar[dict[str, list]] = {"sigma_mm": [NON_NEGATIVE]}


    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        return jitter(positions, self.sigma_mm, rng)


@dataclass
class Drift(NoiseModel):
    """Low-frequency noise per marker and axis: σ ``sigma_mm``, spectrum below ``cutoff_hz``."""

    sigma_mm: float = 0.2
    cutoff_hz: float = 0.5
    name: ClassVar[str] = "drift"
    stage: ClassVar[int] = SENSOR
    _parameter_constraints: ClassVar[dict[str, list]] = {"sigma_mm": [NON_NEGATIVE], "cutoff_hz": [POSITIVE]}

    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        n = positions.shape[0]
        return positions + band_limited(rng, n, context.rate, self.cutoff_hz, positions.shape[1:]) * (self.sigma_mm * 1e-3)


@dataclass
class Misplacement(NoiseModel):
    """Markers glued a little off their layout position: a tangent offset along the skin.

    Each marker's surface point moves by a random tangent offset (σ
    ``sigma_mm`` per tangent axis, times the scale of its rig region), is
    snapped back onto the skin, and its whole track is re-evaluated on the
    rig: the error follows the expressions, as a misplaced marker does.
    """

    sigma_mm: float = 1.5
    region_scale: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_REGION_SCALE))
    name: ClassVar[str] = "misplacement"
    stage: ClassVar[int] = SKIN
    _parameter_constraints: ClassVar[dict[str, list]] = {"sigma_mm": [NON_NEGATIVE], "region_scale": [dict]}

    def _check(self) -> None:
        for k, v in self.region_scale.items():
            if not NON_NEGATIVE.is_satisfied_by(v):
                raise NoiseParameterError(f"The 'region_scale[{k!r}]' parameter of Misplacement must be {NON_NEGATIVE}. "
                                          f"Got {v!r} instead.")

    def scales(self, rig: Any, layout: Any) -> np.ndarray:
        """Per-marker offset scale from the regions of its nearest triangle corner.

        A marker in several regions takes the smallest scale (an eye or mouth
        corner is easy to find again even on the cheek's edge); in none, 1.
        """
        corner = rig.triangles[layout.triangles, np.argmax(layout.barycentric, axis=1)]
        return region_scales(rig, corner, self.region_scale)

    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        rig, layout, W = context.rig, context.layout, context.weights
        if rig is None or layout is None or W is None:
            raise ConfigError("misplacement noise needs the rig, the layout and the weights (use simulate())")
        from ..layout.core import Layout, Marker
        from ..layout.geometry import snap

        V = rig.neutral[rig.triangles[layout.triangles]]  # (K, 3 corners, 3)
        e1 = V[:, 1] - V[:, 0]
        nrm = np.cross(e1, V[:, 2] - V[:, 0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(nrm, e1)
        amp = self.sigma_mm * 1e-3 * self.scales(rig, layout)
        ab = rng.standard_normal((len(layout), 2)) * amp[:, None]
        x0 = layout.positions(rig)
        target = x0 + ab[:, :1] * e1 + ab[:, 1:] * e2
        tri, bary, placed = snap(rig, target)
        moved = Layout([Marker(m.name, int(t), tuple(b), m.vertex, m.mirror, m.role, m.note)
                        for m, t, b in zip(layout.markers, tri, bary)], layout.name, dict(layout.provenance))
        delta = moved.tracks(rig, W) - layout.tracks(rig, W)
        context.truth["misplacement_mm"] = (placed - x0) * 1e3
        context.truth["placed_layout"] = moved
        return positions + delta


@dataclass
class HeadMotion(NoiseModel):
    """Smooth rigid head motion: peak rotation ``rotation_deg`` and translation ``translation_mm`` per axis.

    Yaw, pitch, roll and the three translations are band-limited noise
    (below ``cutoff_hz``) scaled so the largest excursion equals the
    amplitude. The head turns about ``pivot`` (metres; default the centre of
    the rig's bounding box). The poses go into ``context.truth["head"]``.
    """

    rotation_deg: float = 5.0
    translation_mm: float = 10.0
    cutoff_hz: float = 0.3
    pivot: tuple[float, float, float] | None = None
    name: ClassVar[str] = "head"
    stage: ClassVar[int] = RIGID
    _parameter_constraints: ClassVar[dict[str, list]] = {
        "rotation_deg": [NON_NEGATIVE], "translation_mm": [NON_NEGATIVE], "cutoff_hz": [POSITIVE],
        "pivot": [tuple, list, np.ndarray, None]}

    def _check(self) -> None:
        if self.pivot is not None:
            self.pivot = tuple(float(v) for v in self.pivot)  # type: ignore[assignment]
            if len(self.pivot) != 3:
                raise ConfigError(f"The 'pivot' parameter of HeadMotion must be 3 numbers. Got {self.pivot!r} instead.")

    def motion(self, n: int, rate: float, rng: np.random.Generator, pivot: np.ndarray) -> RigidMotion:
        """The head poses this model draws for ``n`` frames."""
        sig = band_limited(rng, n, rate, self.cutoff_hz, (6,))
        peak = np.abs(sig).max(0)
        sig = sig / np.where(peak > 0, peak, 1.0)
        angles = sig[:, :3] * self.rotation_deg  # yaw (Y), pitch (X), roll (Z) as intrinsic YXZ
        R = euler_to_matrix(angles, "YXZ")
        t = sig[:, 3:] * (self.translation_mm * 1e-3) + pivot - np.einsum("nij,j->ni", R, pivot)
        return RigidMotion(R, t, rate, {"model": self.settings(), "pivot": pivot.tolist()})

    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        if self.pivot is not None:
            pivot = np.asarray(self.pivot)
        elif context.rig is not None:
            pivot = context.rig.bounds().mean(0)
        else:
            pivot = np.nanmean(positions.reshape(-1, 3), axis=0)
        m = self.motion(positions.shape[0], context.rate, rng, pivot)
        prev = context.truth.get("head")
        if prev is not None:
            m = RigidMotion(m.rotations @ prev.rotations, np.einsum("nij,nj->ni", m.rotations, prev.translations) + m.translations,
                            m.rate, m.meta)
        context.truth["head"] = m
        return m.apply(positions)


def _missing_into(context: Context, mask: np.ndarray, key: str) -> None:
    prev = context.truth.get(key)
    context.truth[key] = mask if prev is None else (prev | mask)


@dataclass
class Gaps(NoiseModel):
    """Occlusions: ``count`` runs of missing frames on random markers, lengths exponential with mean ``mean_length_frames``."""

    count: int = 10
    mean_length_frames: float = 20.0
    name: ClassVar[str] = "gaps"
    stage: ClassVar[int] = VISIBILITY

    _parameter_constraints: ClassVar[dict[str, list]] = {"count": [NON_NEGATIVE_INT], "mean_length_frames": [NON_NEGATIVE]}

    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        n, K, _ = positions.shape
        mask = np.zeros((n, K), dtype=bool)
        for _ in range(int(self.count)):
            k = int(rng.integers(K))
            length = int(min(n, max(1, round(rng.exponential(self.mean_length_frames)))))
            a = int(rng.integers(0, n - length + 1))
            mask[a : a + length, k] = True
        out = positions.copy()
        out[mask] = np.nan
        _missing_into(context, mask, "gaps")
        return out


@dataclass
class Dropout(NoiseModel):
    """``count`` whole markers never seen (fell off, or hidden all take long)."""

    count: int = 1
    name: ClassVar[str] = "dropout"
    stage: ClassVar[int] = VISIBILITY

    _parameter_constraints: ClassVar[dict[str, list]] = {"count": [NON_NEGATIVE_INT]}

    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        K = positions.shape[1]
        if self.count > K:
            raise ConfigError(f"dropout of {self.count} markers, the layout has {K}")
        ids = np.sort(rng.choice(K, size=int(self.count), replace=False))
        out = positions.copy()
        out[:, ids] = np.nan
        context.truth.setdefault("dropout", []).extend(context.labels[i] for i in ids)
        return out


@dataclass
class LabelSwap(NoiseModel):
    """``count`` label swaps: two nearby markers trade labels over a run of frames.

    The pair is a random marker and its nearest neighbour (at most
    ``max_distance_mm`` apart, each where it is first seen); the run
    lasts ``mean_length_frames`` on average (exponential).
    """

    count: int = 1
    mean_length_frames: float = 30.0
    max_distance_mm: float = 25.0
    name: ClassVar[str] = "swap"
    stage: ClassVar[int] = LABELLING

    _parameter_constraints: ClassVar[dict[str, list]] = {
        "count": [NON_NEGATIVE_INT], "mean_length_frames": [NON_NEGATIVE], "max_distance_mm": [NON_NEGATIVE]}

    def apply(self, positions: np.ndarray, rng: np.random.Generator, context: Context) -> np.ndarray:
        n, K, _ = positions.shape
        out = positions.copy()
        if K < 2:
            return out
        seen = np.isfinite(positions[..., 0])
        first = np.argmax(seen, axis=0)
        ref = np.where(seen.any(0)[:, None], positions[first, np.arange(K)], np.nan)
        D = np.linalg.norm(ref[:, None] - ref[None], axis=-1)
        D[np.arange(K), np.arange(K)] = np.inf
        D[~np.isfinite(D)] = np.inf
        swaps = context.truth.setdefault("swaps", [])
        for _ in range(int(self.count)):
            a = int(rng.integers(K))
            b = int(np.argmin(D[a]))
            length = int(min(n, max(1, round(rng.exponential(self.mean_length_frames)))))
            s = int(rng.integers(0, n - length + 1))
            if not D[a, b] <= self.max_distance_mm * 1e-3:
                continue
            out[s : s + length, [a, b]] = out[s : s + length, [b, a]]
            swaps.append({"labels": [context.labels[a], context.labels[b]], "frames": [s, s + length]})
        return out


#: Built-in models by entry-point name (the registry loads the same classes).
MODELS = {cls.name: cls for cls in (Jitter, Drift, Misplacement, HeadMotion, Gaps, Dropout, LabelSwap)}

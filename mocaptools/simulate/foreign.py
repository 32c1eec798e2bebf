"""A foreign capture session: another studio's take of another actor, to test the default path on.

A real session is not the project's own simulated take. This generator
makes one the way another studio would deliver it:

- the actor is another rig than the one solved with (another ICT actor, or
  another seed of the sample rig), scaled by ``actor_scale``;
- a face layout (a bundled empirical set) misplaced along the skin by
  ``misplacement_mm``, plus a *cap* of ``cap_markers`` rigid markers on the
  scalp, ``cap_mm`` off the skin (within 3 mm), named without any hint;
- the capture frame is z up, millimetres, the face towards −y, the actor
  standing away from the origin, with smooth head motion;
- a neutral hold of ``neutral_seconds`` in the middle of the take (not at
  its start), jitter ``jitter_mm`` per axis, occlusion gaps, and one ghost
  marker (``Unlabeled 1001``, off the face) seen in ``ghost_fraction`` of
  the frames;
- variants: ``labelled`` (vendor labels with a subject prefix), ``stripped``
  (every trajectory fragment between gaps its own ``Unlabeled N`` column,
  columns shuffled), ``corrupted`` (a fraction of the face-marker samples
  swapped with a neighbour's or displaced by ``corrupt_mm``).

The truth is kept for scoring: the curves, the head poses in the capture
frame, the hold, and for every column and frame which physical marker it
shows (−1: none; the ghost is ``n_markers``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..curves import Curves
from ..errors import ConfigError
from ..markers import MarkerTake, jitter
from .noise import HeadMotion, Misplacement
from ..pose import RigidMotion
from .take import model_rng, simulate

VARIANTS = ("labelled", "stripped", "corrupted")
#: Rig frame (y up, face +z) → capture frame (z up, face −y): x stays, y → z, z → −y.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
GHOST_LABEL = "Unlabeled 1001"


@dataclass(frozen=True)
class ForeignSettings:
    """How the foreign take is made (defaults: the issue's OptiTrack session)."""

    seconds: float = 20.0
    rate: float = 60.0
    layout: str = "man30-like"
    actor_scale: float = 0.87
    cap_markers: int = 6
    cap_mm: float = 2.0
    misplacement_mm: float = 1.0
    jitter_mm: float = 0.1
    neutral_seconds: float = 2.0
    ghost_fraction: float = 0.03
    ghost_off_mm: float = 30.0
    gaps_per_second: float = 0.5
    gap_frames: float = 12.0
    head_deg: float = 10.0
    head_mm: float = 20.0
    origin_mm: tuple[float, float, float] = (310.0, -220.0, 1650.0)
    prefix: str = "Actor1:"
    corrupt_fraction: float = 0.10
    corrupt_mm: float = 10.0

    def check(self) -> None:
        for name in ("seconds", "rate", "actor_scale", "neutral_seconds", "gap_frames"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"foreign capture: {name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.cap_mm <= 3.0:
            raise ConfigError(f"foreign capture: cap_mm must be 0..3 (a cap on the scalp), got {self.cap_mm}")
        if not 0 < self.ghost_fraction < 0.5 or not 0 <= self.corrupt_fraction < 0.5:
            raise ConfigError("foreign capture: ghost_fraction must be in (0, 0.5) and corrupt_fraction in [0, 0.5)")
        if self.neutral_seconds * 2 > self.seconds:
            raise ConfigError(f"foreign capture: a {self.neutral_seconds} s hold needs a take of at least twice that")


@dataclass(eq=False)
class ForeignTruth:
    """What made a foreign take.

    Attributes
    ----------
    curves : Curves
        Weights at the take's rate (the actor's shape names).
    head : RigidMotion
        ``x_capture = scale R @ x_actor + t`` (metres; ``head.meta["scale"]`` is the actor's scale).
    hold : (int, int)
        First and last + 1 frame of the neutral hold.
    identity : int array (n_frames, n_columns)
        Physical marker each column shows per frame (−1: nothing; ``n_physical``: the ghost).
    physical : list of str
        The physical markers (face layout, then the cap).
    cap : list of str
        The cap markers' labels in the labelled variant.
    """

    curves: Curves
    head: RigidMotion
    hold: tuple[int, int]
    identity: np.ndarray
    physical: list[str]
    cap: list[str]
    settings: dict[str, Any]

    def save(self, path: str | Path) -> Path:
        """The truth as an ``.npz`` (curves apart: write them with :func:`mocaptools.io.write_curves`)."""
        path = Path(path)
        np.savez_compressed(path, rotations=self.head.rotations, translations=self.head.translations,
                            hold=np.array(self.hold), identity=self.identity, physical=np.array(self.physical),
                            cap=np.array(self.cap), rate=self.head.rate)
        return path


def hold_curves(curves: Curves, start: int, stop: int, ramp: int) -> Curves:
    """``curves`` with every weight brought smoothly to 0 over frames ``start:stop`` (ramps of ``ramp`` frames)."""
    n = curves.n_frames
    f = np.arange(n)
    up = np.clip((start - f) / max(ramp, 1), 0, 1)
    down = np.clip((f - (stop - 1)) / max(ramp, 1), 0, 1)
    g = np.maximum(up, down)
    g = g * g * (3 - 2 * g)  # smoothstep
    return Curves(curves.weights * g[:, None], list(curves.shape_names), curves.fps, None, {}, dict(curves.meta))


def cap_points(actor, count: int, height_mm: float, rng: np.random.Generator) -> np.ndarray:
    """``count`` well-spread points ``height_mm`` above the scalp (top 50 mm of the head, off the face)."""
    from ..layout.geometry import vertex_normals

    V = actor.neutral
    N = vertex_normals(actor)
    top = V[:, 1] >= V[:, 1].max() - 0.05
    cand = top & (N[:, 1] > 0.4)
    face = actor.regions.get("face")
    if face is not None:
        cand[np.asarray(face)] = False
    ids = np.flatnonzero(cand)
    if ids.size < count:
        raise ConfigError(f"foreign capture: rig {actor.name!r} has only {ids.size} scalp vertices for a cap")
    chosen = [int(ids[rng.integers(ids.size)])]
    d = np.linalg.norm(V[ids] - V[chosen[0]], axis=1)
    for _ in range(count - 1):  # farthest-point sampling: a cap spreads its markers
        k = int(ids[np.argmax(d)])
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(V[ids] - V[k], axis=1))
    return V[chosen] + height_mm * 1e-3 * N[chosen]


def foreign_capture(actor, curves: Curves, *, variant: str = "labelled", settings: ForeignSettings | None = None,
                    seed: int = 0) -> tuple[MarkerTake, ForeignTruth]:
    """A foreign capture of ``actor`` performing ``curves`` (see the module docstring).

    Every variant of one seed shows the same performance, head motion and
    noise; only the labelling differs.
    """
    from ..layout.empirical import place

    s = settings or ForeignSettings()
    s.check()
    if variant not in VARIANTS:
        raise ConfigError(f"foreign capture: variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    rate = float(s.rate)
    n = int(round(s.seconds * rate))
    curves = curves.conform(actor.shape_names, source=str(curves.meta.get("source", "curves")))
    curves = curves.resample(rate)
    if curves.n_frames < n:
        raise ConfigError(f"foreign capture: the curves last {curves.n_frames / rate:.1f} s, {s.seconds} s needed")
    curves = Curves(curves.weights[:n], list(curves.shape_names), rate, None, {}, dict(curves.meta))
    h = int(round(s.neutral_seconds * rate))
    start = int(round(0.55 * n - h / 2))
    curves = hold_curves(curves, start, start + h, int(round(0.25 * rate)))

    layout = place(s.layout, actor)
    face_take, _ = simulate(actor, layout, curves, noise=[Misplacement(s.misplacement_mm)], rate=rate, seed=seed)
    face = face_take.positions
    cap = cap_points(actor, s.cap_markers, s.cap_mm, model_rng(seed, "foreign-cap", 0))
    centre = actor.bounds().mean(0)
    chin = actor.neutral[int(actor.landmarks["multipie68"][8])] if "multipie68" in actor.landmarks else centre
    ghost = chin + np.array([0.0, -0.01, s.ghost_off_mm * 1e-3])  # in front of the chin, off the face
    P = np.concatenate([face, np.broadcast_to(cap, (n, *cap.shape)), np.broadcast_to(ghost, (n, 1, 3))], axis=1)
    P = centre + s.actor_scale * (P - centre)
    pivot = centre + s.actor_scale * (np.array([0.0, -0.09, -0.02]))  # about the neck
    head = HeadMotion(s.head_deg, s.head_mm).motion(n, rate, model_rng(seed, "foreign-head", 0), pivot)
    P = head.apply(P)
    origin = np.asarray(s.origin_mm) * 1e-3
    P = P @ Y_UP_TO_Z_UP.T + origin
    P = jitter(P, s.jitter_mm, model_rng(seed, "foreign-jitter", 0))
    K = face.shape[1] + len(cap)
    seen = _visibility(n, K, face.shape[1], s, model_rng(seed, "foreign-gaps", 0))
    P[:, :K][~seen] = np.nan
    P[:, K][~_ghost_frames(n, s.ghost_fraction, model_rng(seed, "foreign-ghost", 0))] = np.nan
    # the truth pose maps the actor's own frame (before its scale) to the capture
    R = np.einsum("ij,njk->nik", Y_UP_TO_Z_UP, head.rotations)
    t = (head.translations + (1 - s.actor_scale) * head.rotations @ centre) @ Y_UP_TO_Z_UP.T + origin
    head_truth = RigidMotion(R, t, rate, {"scale": s.actor_scale})  # x_capture = scale R x_actor + t
    cap_labels = [f"Cap{i + 1}" for i in range(len(cap))]
    physical = list(layout.labels) + cap_labels
    labels = [s.prefix + l for l in physical] + [GHOST_LABEL]
    identity = np.where(np.isfinite(P[..., 0]), np.arange(K + 1)[None], -1)
    rng = model_rng(seed, f"foreign-{variant}", 0)
    if variant == "stripped":
        P, identity, labels = _strip(P, identity, rng)
    elif variant == "corrupted":
        P, identity = _corrupt(P, identity, face.shape[1], s, rng)
    meta = {"source": f"foreign-{variant}", "units": "mm", "layout": s.layout,
            "simulation": {"generator": "mocaptools.simulate.foreign", "seed": int(seed), "variant": variant,
                           "actor": actor.name, **{k: v for k, v in asdict(s).items()}}}
    take = MarkerTake(P, labels, rate, meta)
    truth = ForeignTruth(curves, head_truth, (start, start + h), identity, physical, [s.prefix + c for c in cap_labels],
                         dict(meta["simulation"]))
    return take, truth


def _visibility(n: int, K: int, n_face: int, s: ForeignSettings, rng: np.random.Generator) -> np.ndarray:
    """Seen mask (n, K): exponential-length occlusion gaps, on face markers mostly (a cap is rarely hidden)."""
    seen = np.ones((n, K), dtype=bool)
    count = int(round(s.gaps_per_second * n / s.rate))
    for _ in range(count):
        k = int(rng.integers(K)) if rng.random() < 0.1 else int(rng.integers(n_face))
        length = int(min(n // 4, max(1, round(rng.exponential(s.gap_frames)))))
        a = int(rng.integers(0, n - length + 1))
        seen[a : a + length, k] = False
    return seen


def _ghost_frames(n: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Runs of 5–15 frames, ``fraction`` of the take in all."""
    mask = np.zeros(n, dtype=bool)
    while mask.sum() < fraction * n:
        length = int(rng.integers(5, 16))
        a = int(rng.integers(0, n - length))
        mask[a : a + length] = True
    return mask


def _strip(P: np.ndarray, identity: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Every run of seen frames of every point its own column, columns shuffled, labels ``Unlabeled N``."""
    from ..capture.gaps import runs

    cols, ids = [], []
    n = P.shape[0]
    for k in range(P.shape[1]):
        for a, b in runs(np.isfinite(P[:, k, 0])):
            c = np.full((n, 3), np.nan)
            c[a:b] = P[a:b, k]
            i = np.full(n, -1)
            i[a:b] = identity[a:b, k]
            cols.append(c)
            ids.append(i)
    order = rng.permutation(len(cols))
    Q = np.stack([cols[o] for o in order], axis=1)
    I = np.stack([ids[o] for o in order], axis=1)
    return Q, I, [f"Unlabeled {1 + j}" for j in range(len(cols))]


def _corrupt(P: np.ndarray, identity: np.ndarray, n_face: int, s: ForeignSettings,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``corrupt_fraction`` of the seen face samples: half swapped with the nearest face marker, half displaced."""
    P, identity = P.copy(), identity.copy()
    F = P[:, :n_face]
    seen = np.flatnonzero(np.isfinite(F[..., 0]).ravel())
    pick = rng.choice(seen, size=int(round(s.corrupt_fraction * seen.size)), replace=False)
    frames, markers = np.unravel_index(pick, F.shape[:2])
    swap = rng.random(pick.size) < 0.5
    ref = np.nanmedian(F, axis=0)
    d = np.linalg.norm(ref[:, None] - ref[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = np.argmin(d, axis=1)
    for f, k, sw in zip(frames.tolist(), markers.tolist(), swap.tolist()):
        if sw:
            j = int(nearest[k])
            P[f, [k, j]] = P[f, [j, k]]
            identity[f, [k, j]] = identity[f, [j, k]]
        elif np.isfinite(P[f, k, 0]):
            u = rng.normal(size=3)
            P[f, k] += s.corrupt_mm * 1e-3 * u / np.linalg.norm(u)
    return P, identity

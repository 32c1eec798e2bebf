"""Head poses smoothed over time in the session: accuracy with and without, under the simulator's head motion.

For a rig, a layout, a take's curves and a trained model (the files the
tutorial's commands write into one directory), the take is simulated with
0.1 mm jitter and head motion ``HeadMotion(deg, mm, cutoff_hz)`` for each
case given (default: the suite's 5° / 5 mm at 0.3 Hz and faster, larger
ones), then converted with ``SessionOptions(smooth_pose=False)`` (the
baseline, same run) and with the default (smoothed): per-vertex RMS (mm) of
the solved weights on the rig, and the mean and largest head rotation error.

    python benchmarks/bench_pose_smoothing.py DIR RIG [DEG,MM,HZ ...]
"""

from __future__ import annotations

import sys

import numpy as np

from mocaptools import io
from mocaptools.cli.capture import _layout_arg
from mocaptools.session import SessionOptions, convert, load_session_model
from mocaptools.simulate import HeadMotion, Jitter, simulate

CASES = ((5.0, 5.0, 0.3), (20.0, 20.0, 0.3), (20.0, 20.0, 1.0), (30.0, 30.0, 2.0))


def main(folder: str, rig_path: str, cases: tuple[tuple[float, float, float], ...] = CASES) -> None:
    rig = io.read_rig(rig_path)
    layout, curves = _layout_arg(f"{folder}/lay.json", rig), io.read_curves(f"{folder}/take.json")
    model, _ = load_session_model(f"{folder}/model.npz", None, need_rig=False)
    rows = [rig.shape_names.index(n) for n in model.shape_names]
    D = rig.deltas.reshape(rig.n_shapes, -1).astype(np.float64)[rows]
    truth_cols = [curves.shape_names.index(n) for n in model.shape_names]

    def vertex_rms_mm(W: np.ndarray) -> float:
        diff = ((W - curves.weights[:, truth_cols]) @ D).reshape(len(W), -1, 3)
        return float(np.sqrt((diff**2).sum(-1).mean()) * 1e3)

    for deg, mm, hz in cases:
        take, truth = simulate(rig, layout, curves, noise=[HeadMotion(deg, mm, hz), Jitter(0.1)], seed=0)
        out = []
        for smooth in (False, True):
            s = convert(take, model, options=SessionOptions(smooth_pose=smooth))
            c = (np.einsum("nij,nij->n", truth.head.rotations, s.head.rotations) - 1) / 2
            ang = np.degrees(np.arccos(np.clip(c, -1, 1)))
            out.append((vertex_rms_mm(s.curves.weights), ang.mean(), ang.max()))
        (a, ra, ma), (b, rb, mb) = out
        print(f"head {deg:g} deg {mm:g} mm {hz:g} Hz: vertex RMS {a:.4f} -> {b:.4f} mm ({b / a:.3f}x), head rotation "
              f"error mean {ra:.4f} -> {rb:.4f} deg, max {ma:.3f} -> {mb:.3f}")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    extra = tuple(tuple(float(v) for v in c.split(",")) for c in sys.argv[3:])
    main(sys.argv[1], sys.argv[2], extra or CASES)  # type: ignore[arg-type]

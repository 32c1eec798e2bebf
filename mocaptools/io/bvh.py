"""Head motion as a one-joint BVH (Biovision hierarchy) file.

One root joint (``Head`` by default) with six channels: ``Xposition
Yposition Zposition`` then three rotations, ``Zrotation Xrotation
Yrotation`` (ZXY, the order most BVH tools write), ``Yrotation Xrotation
Zrotation`` (YXZ: yaw, pitch, roll) or any other order; ``order="auto"``
picks the one that stays away from gimbal lock over the take. Rotation channels apply left to right
as intrinsic rotations, so ZXY means ``R = Rz @ Rx @ Ry``; a joint point
``x`` goes to ``R @ x + position``, the convention of
:class:`~mocaptools.capture.RigidMotion`. BVH carries no unit: positions are
written in centimetres by default (``units="mm"`` for millimetres), and the
reader must be told the same. Angles are degrees, unwrapped over time.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..pose import RigidMotion, euler_to_matrix, matrix_to_euler
from ..errors import ReadError, WriteError
from ..markers import METRES_PER_UNIT, UNIT_NAMES
from . import Format, atomic_path

UNITS = {u: 1.0 / METRES_PER_UNIT[u] for u in UNIT_NAMES}  # BVH numbers per metre
ORDERS = ("ZXY", "YXZ", "XYZ", "XZY", "YZX", "ZYX")
_AXES = {"X": 0, "Y": 1, "Z": 2}


def _scale(units: str, err: type[Exception], path: Path) -> float:
    if units not in UNITS:
        raise err(f"{path}: BVH units must be one of {', '.join(UNITS)}, got {units!r}")
    return UNITS[units]


def safe_order(rotations: np.ndarray, orders: tuple[str, ...] = ORDERS) -> str:
    """The Euler order whose middle angle stays farthest from ±90° over the take (no gimbal lock).

    The middle rotation of an Euler triple is the one that locks the other
    two at ±90°; near it the outer channels swing wildly from frame to frame.
    Ties go to the first order of ``orders`` (ZXY: what most BVH tools write).
    """
    R = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    if R.shape[0] == 0:
        return orders[0]
    worst = [float(np.abs(matrix_to_euler(R, o, unwrap=False)[:, 1]).max()) for o in orders]
    best = min(worst)
    return next(o for o, w in zip(orders, worst) if w <= best + 1.0)


def write_head_bvh(motion: RigidMotion, path: str | Path, *, units: str = "cm", order: str = "ZXY",
                   joint: str = "Head", end_site_m: float = 0.1, inputs: tuple[str | Path, ...] = ()) -> Path:
    """Write rigid head motion as a one-joint BVH.

    Parameters
    ----------
    motion : RigidMotion
        ``x_capture = R @ x_head + t`` per frame (metres).
    units : {"cm", "mm", "m"}, default="cm"
    order : {"ZXY", "YXZ", "XYZ", "XZY", "YZX", "ZYX", "auto"}, default="ZXY"
        Rotation channel order; ``"auto"``: :func:`safe_order` of the motion.
    joint : str
        Joint name (no spaces).
    end_site_m : float
        Length of the end site along +y (the head's up), only for display.
    """
    dest = Path(path)
    if not isinstance(motion, RigidMotion):
        raise WriteError(f"{dest}: expected a RigidMotion, got {type(motion).__name__}")
    scale = _scale(units, WriteError, dest)
    order = str(order).upper()
    if order == "AUTO" and np.isfinite(motion.rotations).all():
        order = safe_order(motion.rotations)
    if order not in ORDERS:
        raise WriteError(f"{dest}: BVH rotation order must be one of {', '.join(ORDERS)}, got {order!r}")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", joint):
        raise WriteError(f"{dest}: BVH joint name {joint!r} must be a word without spaces")
    if motion.n_frames == 0:
        raise WriteError(f"{dest}: no frames to write")
    if not (np.isfinite(motion.rotations).all() and np.isfinite(motion.translations).all()):
        raise WriteError(f"{dest}: head motion holds non-finite values (frames without a fit?)")
    det = np.linalg.det(motion.rotations)
    if np.abs(det - 1).max() > 1e-6:
        raise WriteError(f"{dest}: rotations are not proper rotation matrices (det {det.min():.3g}..{det.max():.3g})")
    angles = matrix_to_euler(motion.rotations, order)
    pos = motion.translations * scale
    rot_channels = " ".join(f"{a}rotation" for a in order)
    lines = [
        "HIERARCHY",
        f"ROOT {joint}",
        "{",
        "\tOFFSET 0.000000 0.000000 0.000000",
        f"\tCHANNELS 6 Xposition Yposition Zposition {rot_channels}",
        "\tEnd Site",
        "\t{",
        f"\t\tOFFSET 0.000000 {end_site_m * scale:.6f} 0.000000",
        "\t}",
        "}",
        "MOTION",
        f"Frames: {motion.n_frames}",
        f"Frame Time: {1.0 / motion.rate!r}",
    ]
    body = np.hstack([pos, angles])
    text = "\n".join(lines) + "\n" + "\n".join(" ".join(f"{v:.9g}" for v in row) for row in body) + "\n"
    with atomic_path(dest, inputs=inputs) as tmp:
        tmp.write_text(text, encoding="ascii")
    return dest


def read_head_bvh(path: str | Path, *, units: str = "cm") -> RigidMotion:
    """Read the root joint's motion of a BVH file as a :class:`RigidMotion` (metres).

    Any rotation order is accepted; channels of other joints are skipped.
    Without position channels the translations are the root offset.
    """
    path = Path(path)
    scale = _scale(units, ReadError, path)
    try:
        text = path.read_text(encoding="latin-1")
    except FileNotFoundError:
        raise ReadError(f"{path}: no such file") from None
    except OSError as exc:
        raise ReadError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not text.strip():
        raise ReadError(f"{path}: empty file, not a BVH file")
    head, sep, motion = text.partition("MOTION")
    if not head.lstrip().startswith("HIERARCHY") or not sep:
        raise ReadError(f"{path}: not a BVH file (no HIERARCHY ... MOTION sections)")
    tokens = head.split()
    channels: list[list[str]] = []
    root_offset = None
    name = None
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if tok in ("ROOT", "JOINT") and i + 1 < len(tokens):
            if name is None:
                name = tokens[i + 1]
            i += 2
            continue
        if tok == "OFFSET" and root_offset is None:
            try:
                root_offset = np.array([float(v) for v in tokens[i + 1 : i + 4]])
            except ValueError:
                raise ReadError(f"{path}: bad root OFFSET") from None
            i += 4
            continue
        if tok == "CHANNELS":
            try:
                n = int(tokens[i + 1])
            except (IndexError, ValueError):
                raise ReadError(f"{path}: bad CHANNELS line") from None
            channels.append(tokens[i + 2 : i + 2 + n])
            i += 2 + n
            continue
        i += 1
    if name is None or not channels or root_offset is None or len(root_offset) != 3:
        raise ReadError(f"{path}: no root joint with channels")
    root = channels[0]
    width = sum(len(c) for c in channels)
    m = re.search(r"Frames:\s*(\d+)\s+Frame Time:\s*([-+0-9.eE]+)", motion)
    if not m:
        raise ReadError(f"{path}: no 'Frames:' / 'Frame Time:' lines")
    n_frames, frame_time = int(m.group(1)), float(m.group(2))
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise ReadError(f"{path}: frame time {frame_time} is not a positive number")
    try:
        values = np.array(motion[m.end():].split(), dtype=np.float64)
    except ValueError:
        raise ReadError(f"{path}: non-numeric motion data") from None
    if values.size != n_frames * width:
        raise ReadError(f"{path}: {values.size} motion values, expected {n_frames} frames x {width} channels")
    if n_frames == 0:
        raise ReadError(f"{path}: no frames")
    data = values.reshape(n_frames, width)[:, : len(root)]
    pos = np.broadcast_to(root_offset, (n_frames, 3)).copy()
    rot_order, rot_cols = "", []
    for c, ch in enumerate(root):
        kind = ch[1:].lower()
        axis = ch[0].upper()
        if axis not in _AXES or kind not in ("position", "rotation"):
            raise ReadError(f"{path}: unknown channel {ch!r}")
        if kind == "position":
            pos[:, _AXES[axis]] = data[:, c]
        else:
            rot_order += axis
            rot_cols.append(c)
    if len(rot_order) != 3 or len(set(rot_order)) != 3:
        raise ReadError(f"{path}: root joint needs three rotation channels, got {rot_order or 'none'}")
    R = euler_to_matrix(data[:, rot_cols], rot_order)
    return RigidMotion(R, pos / scale, 1.0 / frame_time, {"source": str(path), "joint": name, "order": rot_order, "units": units})


FORMAT = Format("bvh", (".bvh",), readers={"head": read_head_bvh}, writers={"head": write_head_bvh})

"""Write the bundled sample data: the sample rig, the sample avatar, a ROM and a test take.

Usage::

    python samples/make_sample.py [--out DIR]

Every file is a deterministic function of the code (fixed seeds), so running
this again gives the same bytes. The package does not need these files:
``mocaptools.sample.load_sample_rig()`` makes the rig in memory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from mocaptools import synth
from mocaptools.curves import Curves
from mocaptools.errors import MocapError
from mocaptools.io import write_curves, write_rig
from mocaptools.sample import make_sample_rig, write_sample_avatar

ROM_SECONDS, ROM_SEED = 60.0, 0
TAKE_SECONDS, TAKE_SEED = 20.0, 1
FPS = 30.0
#: Weights are stored rounded down to this step: a third of the JSON size, and
#: rounding down keeps every rule (mouthClose <= jawOpen, blink + wide <= 1).
STEP = 1e-4


def _compact(curves: Curves) -> Curves:
    weights = np.floor(curves.weights / STEP) * STEP
    meta = dict(curves.meta, stored_step=STEP)
    return Curves(np.round(weights, 4), curves.shape_names, curves.fps, curves.timecode, curves.channels, meta)


def write_samples(out: Path) -> list[Path]:
    """Write ``sample_rig.glb``, ``sample_rom.json``, ``sample_take.json`` and ``sample_avatar.glb`` into ``out``."""
    rig = make_sample_rig()
    rig.meta["extras"] = {k: rig.meta[k] for k in ("generator", "version", "seed", "grid")}
    rom = synth.rom(rig.shape_names, seconds=ROM_SECONDS, fps=FPS, seed=ROM_SEED)
    take = synth.performance(rig.shape_names, seconds=TAKE_SECONDS, fps=FPS, seed=TAKE_SEED)
    return [
        write_rig(rig, out / "sample_rig.glb"),
        write_curves(_compact(rom), out / "sample_rom.json"),
        write_curves(_compact(take), out / "sample_take.json"),
        write_sample_avatar(out / "sample_avatar.glb"),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent,
                        help="folder to write into (default: this script's folder)")
    args = parser.parse_args(argv)
    try:
        for path in write_samples(args.out):
            print(f"{path}  {path.stat().st_size / 1024:.0f} KiB")
    except MocapError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""rig.evaluate on 3,000 frames: time and memory next to the bare matrix product.

Prints the time of ``Rig.evaluate`` (float32 and float64), the time of one
plain ``numpy.matmul`` of the same size measured in the same run (the
baseline: evaluate must be bound by it, ratio ≈ 1), a per-frame Python loop
for contrast, and the peak memory. Uses ICT actor_A from ../shared when
present, else the bundled sample rig.
"""

from __future__ import annotations

import numpy as np

from _common import best_time, ict_rig, peak_memory
from mocaptools.sample import make_sample_rig

N_FRAMES = 3000


def main() -> None:
    rig = ict_rig() or make_sample_rig()
    W = np.random.default_rng(0).uniform(size=(N_FRAMES, rig.n_shapes))
    D32 = rig.deltas.reshape(rig.n_shapes, -1)
    W32 = W.astype(np.float32)
    print(f"rig {rig.name}: {rig.n_vertices:,} vertices, {rig.n_shapes} shapes, {N_FRAMES:,} frames")
    t_mm, _ = best_time(lambda: W32 @ D32)
    t32, out = best_time(lambda: rig.evaluate(W))
    t64, _ = best_time(lambda: rig.evaluate(W, dtype=np.float64))
    n_loop = 200
    t_loop, _ = best_time(lambda: [rig.neutral + np.tensordot(w, rig.deltas, 1) for w in W[:n_loop]], repeat=1)
    t_loop *= N_FRAMES / n_loop
    mem, _ = peak_memory(lambda: rig.evaluate(W))
    print(f"bare float32 matmul (baseline) {t_mm * 1e3:8.1f} ms")
    print(f"evaluate float32               {t32 * 1e3:8.1f} ms   ratio to baseline {t32 / t_mm:5.2f}x   "
          f"{N_FRAMES / t32:,.0f} frames/s")
    print(f"evaluate float64               {t64 * 1e3:8.1f} ms   ratio to baseline {t64 / t_mm:5.2f}x")
    print(f"per-frame Python loop (est.)   {t_loop * 1e3:8.1f} ms   ratio to baseline {t_loop / t_mm:5.1f}x")
    print(f"output {out.nbytes / 1e6:.0f} MB float32; peak traced memory of evaluate {mem:.0f} MB "
          f"(output + {max(0.0, mem - out.nbytes / 1e6):.0f} MB temporaries)")


if __name__ == "__main__":
    main()

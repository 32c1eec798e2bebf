"""The paper as one run: Reverdy, Gibet & Larboulette (MIG 2015), Figs. 4 to 8.

Per actor (a rig; actors share one topology, like the paper's A, B, C, D):
a range-of-motion (ROM) take trains every solver on virtual markers of
every layout placed on that actor, and the test takes (real curves conformed
to the rig, or synthetic performances) are solved from virtual markers with
seeded Gaussian jitter. The error of a cell is pooled over every frame of
every test take (§3.2); the ROM is never a test frame.

Experiments
-----------
- **Fig. 4**: the STAR sets (``mpeg4-53``, ``facerobot35-like``,
  ``signcom41-like``, ``sign3d60-like``) on every actor.
- **Fig. 5**: per-vertex error heat maps on the first actor (STAR, MAN and
  the K-means set nearest 30 markers), best solver per jitter level; drawn
  from the Fig. 4/6/7/8 cells, no experiment of its own.
- **Fig. 6**: the MAN sets 62/46/30/15 on every actor (RMSE vs number of markers).
- **Fig. 7**: K-means trained on one actor (A on A, B on B) vs on the other
  actors combined (B+C+D: their ROMs concatenated, §6.2), evaluated on A and
  B, RMSE vs number of markers. The combined set is every actor but the
  first; Fig. 7 needs at least 3 actors (A and two or more to combine) and is
  skipped with a note otherwise.
- **Fig. 8**: STAR vs MAN vs K-means from the combined actors (every actor
  but the first; the first actor alone when it is the only one) on all actors.

Every cell is one (actor, layout, solver, jitter). The figures are study
sweeps (:func:`figure_sweeps`): the study engine (:mod:`mocaptools.study.run`)
fits each layout, trains each model, simulates each test take with the
``jitter`` noise model at the run's seed, solves it and measures it with the
study's metric, one study cell per test take; the paper pools the takes of a
cell (:func:`pool`). A cell whose layout, model or solve fails (a
:class:`~mocaptools.errors.MocapError`, or a numerical error such as a LAPACK
non-convergence) is stored with its error, shown in the report, and computed
again on the next run; the other cells go on. A cell shared by two figures (a
STAR set in Figs. 4 and 8, K-means from B+C+D in Figs. 7 and 8) is computed
once. The K-means layout from combined actors is placed on every actor
(markers are triangles + barycentric coordinates, so they transfer between
rigs of one topology); STAR and MAN sets are placed on each actor from its
landmarks.

Jitter
------
Learned solvers (``sogp``, ``gp``, ``ridge``) are trained on ROM markers with
the same jitter as the test markers (the ROM is captured by the same system:
the study's ``training_jitter_mm = "noise"``); rig-aware solvers (``lsq``, ``prior``) take their marker basis from the rig,
so one model serves every jitter level. At jitter 0 on an exactly linear rig,
every layout with ``3K ≥ L`` independent marker coordinates can be solved
exactly, so the noise-free experiment mostly shows float rounding: the
findings are stated per jitter level.

Findings rule
-------------
Two cells of one actor, solver and jitter (same test frames) are *the same*
unless their vertex RMS differ by more than :data:`SAME_RATIO` (10 %) *and*
the 95 % paired block-bootstrap interval of their ratio (blocks of one
second of test frames, :data:`N_BOOTSTRAP` resamples, seeded) excludes 1;
two errors both below :data:`NEGLIGIBLE_MM` (1 µm) are the same. See
:func:`compare`.

Files in REPORT_DIR
-------------------
``paper.json`` (settings, inputs, runs); the study engine's ``cells/KEY.json``
(one per cell and test take, written atomically as it finishes, so an
interrupted run resumes: a cell is reused when its key — a hash of
everything that determines it — is found), ``cells/KEY.npy`` (per-vertex
errors of the first actor's cells, for Fig. 5) and ``cache/`` (layouts and
models); ``results.csv`` (every number, one row per figure and cell),
``findings.csv``, ``fig4_star_jJ.png``, ``fig5_heatmaps_jJ.png``,
``fig6_man_jJ.png``, ``fig7_kmeans_training_jJ.png``,
``fig8_comparison_jJ.png`` and ``report.md``.
"""

from __future__ import annotations

from .inputs import (
    Actor, BLOCK_SECONDS, DEFAULT_COUNTS, DEFAULT_JITTERS_MM, FORMAT_TAG, FORMAT_VERSION, Inputs, MANIFEST, MAN_SETS,
    NEAREST_MARKERS, NEGLIGIBLE_MM, N_BOOTSTRAP, PaperSettings, Progress, QUICK, SAME_RATIO, STAR_SETS, actor_labels,
    base_config, check_actors, derive_seed, load_rig, make_inputs, take_name,
)
from .plan import CellPlan, LayoutPlan, Plan, make_plan
from .findings import Comparison, Finding, PAPER_FINDINGS, assess, compare
from .report import (
    YLABEL, fig5_layouts, plot_fig4, plot_fig5, plot_fig6, plot_fig7, plot_fig8, result_rows,
    write_paper_report,
)
from .run import PaperRun, figure_sweeps, paper_key, pool, prepare, run_paper

__all__ = [
    "Actor", "BLOCK_SECONDS", "CellPlan", "Comparison", "DEFAULT_COUNTS", "DEFAULT_JITTERS_MM",
    "FORMAT_TAG", "FORMAT_VERSION", "Finding", "Inputs", "LayoutPlan", "MANIFEST", "MAN_SETS",
    "NEAREST_MARKERS", "NEGLIGIBLE_MM", "N_BOOTSTRAP", "PAPER_FINDINGS", "PaperRun", "PaperSettings", "Plan",
    "Progress", "QUICK", "SAME_RATIO", "STAR_SETS", "YLABEL", "actor_labels", "assess", "base_config",
    "check_actors", "compare", "derive_seed", "fig5_layouts", "figure_sweeps", "load_rig", "make_inputs",
    "make_plan", "paper_key", "plot_fig4", "plot_fig5", "plot_fig6", "plot_fig7", "plot_fig8", "pool", "prepare",
    "result_rows", "run_paper", "take_name", "write_paper_report",
]

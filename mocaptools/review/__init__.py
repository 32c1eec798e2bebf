"""The review page of a solved session: the solved face over the captured markers, in one HTML file.

:func:`build_review` computes what the page shows (stabilised markers,
virtual markers, residual per frame, flagged ranges, the report summary);
:func:`write_page` writes the page (three.js vendored, everything embedded).
"""

from .data import Review, build_review, layout_from_report
from .page import THREE_VERSION, render, write_page

__all__ = ["THREE_VERSION", "Review", "build_review", "layout_from_report", "render", "write_page"]

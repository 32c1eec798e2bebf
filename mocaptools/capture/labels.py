"""Label matching: which column of a capture is which marker of a layout.

Real sessions name markers their own way: a subject prefix (``Actor1:LBRO``),
other capitalisation or separators (``l_brow_inner`` for ``LBrowInner``), or
names of another layout altogether. Matching goes, for each layout label,
through (1) a mapping file ``{capture label: layout label}``, (2) the exact
label, (3) the label without its subject prefix, (4) the same label up to
case and separators (``_``, ``-``, ``.``, spaces), when that is unambiguous.
Whatever is left over is reported both ways: capture labels that match no
layout marker, and layout markers the capture does not have.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..linalg import point_norms
from ..errors import LayoutError, ReadError
from ..io import read_json

#: Fewer matched markers than this cannot be stabilised or solved.
MIN_MATCHED = 3
_SEPARATORS = re.compile(r"[\s_\-.]+")


def loose_key(label: str) -> str:
    """``"L_Brow-Inner"`` → ``"lbrowinner"``: a label up to case and separators."""
    return _SEPARATORS.sub("", str(label)).casefold()


def strip_prefix(label: str) -> str:
    """``"Actor1:LBRO"`` → ``"LBRO"`` (the part after the last colon)."""
    return str(label).rsplit(":", 1)[-1]


@dataclass(eq=False)
class LabelMatch:
    """How the columns of a capture map onto the markers of a layout.

    Attributes
    ----------
    layout_labels : list of str
        The layout's markers, in the layout's order (the model's input order).
    columns : int array (n_layout,)
        Capture column of each layout marker, −1 when the capture lacks it.
    how : dict
        Layout label → ``"mapping"``, ``"exact"``, ``"prefix"`` or ``"loose"``.
    capture_labels : list of str
    unmatched_capture : list of str
        Capture labels no layout marker took (unlabelled points included).
    unmatched_layout : list of str
        Layout markers without a capture column (they are filled from the rig).
    unused_mapping : list of str
        Mapping entries whose capture label is not in the capture.
    """

    layout_labels: list[str]
    columns: np.ndarray
    how: dict[str, str]
    capture_labels: list[str]
    unmatched_capture: list[str] = field(default_factory=list)
    unmatched_layout: list[str] = field(default_factory=list)
    unused_mapping: list[str] = field(default_factory=list)

    @property
    def matched(self) -> np.ndarray:
        """Boolean (n_layout,): the layout marker has a capture column."""
        return self.columns >= 0

    @property
    def n_matched(self) -> int:
        return int(self.matched.sum())

    def apply(self, positions: np.ndarray) -> np.ndarray:
        """Capture positions (n, n_capture, 3) → layout order (n, n_layout, 3), NaN for unmatched markers."""
        P = np.asarray(positions)
        ok = self.matched
        if ok.all():
            return np.take(P, self.columns, axis=1).astype(np.float64, copy=False)
        out = np.full((P.shape[0], self.columns.size, 3), np.nan, dtype=np.float64)
        out[:, ok] = P[:, self.columns[ok]]
        return out

    def pairs(self) -> dict[str, str]:
        """Layout label → capture label, for the matched markers."""
        return {lab: self.capture_labels[c] for lab, c in zip(self.layout_labels, self.columns.tolist()) if c >= 0}

    def to_dict(self) -> dict[str, Any]:
        """The matching as it goes into a solve report."""
        counts: dict[str, int] = {}
        for v in self.how.values():
            counts[v] = counts.get(v, 0) + 1
        return {
            "matched": self.n_matched, "layout_markers": len(self.layout_labels),
            "capture_labels": len(self.capture_labels), "by": counts, "pairs": self.pairs(),
            "unmatched_capture": list(self.unmatched_capture), "unmatched_layout": list(self.unmatched_layout),
            "unused_mapping": list(self.unused_mapping),
        }

    def summary(self) -> str:
        """One or two lines for the terminal."""
        line = f"labels: {self.n_matched} of {len(self.layout_labels)} layout markers matched"
        parts = []
        if self.unmatched_layout:
            parts.append(f"missing from the capture: {_short(self.unmatched_layout)}")
        if self.unmatched_capture:
            parts.append(f"capture labels not in the layout: {_short(self.unmatched_capture)}")
        return line + ("; " + "; ".join(parts) if parts else "")


def _short(labels: Sequence[str], n: int = 8) -> str:
    s = ", ".join(labels[:n])
    return s + (f" (+{len(labels) - n} more)" if len(labels) > n else "")


def read_label_mapping(path: str | Path) -> dict[str, str]:
    """A JSON object ``{capture label: layout label}`` (both strings)."""
    path = Path(path)
    data = read_json(path, "label mapping")
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise ReadError(f"{path}: a label mapping must be a JSON object of capture label → layout label strings")
    return dict(data)


def _refuse_duplicates(orig: list[str], cap: list[str], taken: np.ndarray, free_layout: list[str], source: str) -> None:
    """Raise :class:`LayoutError` when a layout marker's label is on two capture columns: which one it is cannot be told."""
    columns: dict[str, list[int]] = {}
    for c in np.flatnonzero(~taken).tolist():
        columns.setdefault(orig[c], []).append(c)
    wanted = set(free_layout)
    for label, cs in columns.items():
        if len(cs) > 1 and (label in wanted or strip_prefix(label) in wanted):
            raise LayoutError(
                f"{source}: marker label {label!r} is on {len(cs)} capture columns ({', '.join(str(c) for c in cs)}, "
                f"read as {', '.join(repr(cap[c]) for c in cs)}): relabel the take, or map one of these to the "
                "layout marker in a label mapping file")


def match_labels(capture_labels: Sequence[str], layout_labels: Sequence[str], *,
                 mapping: Mapping[str, str] | None = None, original_labels: Sequence[str] | None = None,
                 source: str = "capture", min_matched: int = MIN_MATCHED) -> LabelMatch:
    """Match capture labels to layout labels.

    Parameters
    ----------
    capture_labels : labels of the capture's columns (as read, prefixes stripped or not).
    layout_labels : the layout's marker names.
    mapping : dict, optional
        Capture label → layout label; keys may be given with or without the
        subject prefix (``original_labels`` are the labels as the file has them).
    min_matched : int
        Fewer matches raise :class:`LayoutError` (with none at all, the
        message says so and suggests a mapping file).
    """
    cap = [str(s) for s in capture_labels]
    lay = [str(s) for s in layout_labels]
    orig = [str(s) for s in original_labels] if original_labels is not None and len(original_labels) == len(cap) else cap
    mapping = dict(mapping or {})
    unknown_targets = sorted({v for v in mapping.values() if v not in set(lay)})
    if unknown_targets:
        raise LayoutError(f"{source}: the label mapping names markers the layout does not have: {_short(unknown_targets)}")
    columns = -np.ones(len(lay), dtype=np.int64)
    how: dict[str, str] = {}
    taken = np.zeros(len(cap), dtype=bool)
    lay_index = {s: i for i, s in enumerate(lay)}

    def take(j: int, c: int, why: str) -> None:
        columns[j] = c
        taken[c] = True
        how[lay[j]] = why

    used_keys = set()
    for c in range(len(cap)):
        for key in (orig[c], cap[c], strip_prefix(orig[c])):
            if key in mapping:
                j = lay_index[mapping[key]]
                if columns[j] < 0 and not taken[c]:
                    take(j, c, "mapping")
                used_keys.add(key)
                break
    unused = [k for k in mapping if k not in used_keys]
    _refuse_duplicates(orig, cap, taken, [lay[j] for j in np.flatnonzero(columns < 0)], source)
    stages = (("exact", lambda s: s), ("prefix", strip_prefix), ("loose", lambda s: loose_key(strip_prefix(s))))
    for why, key in stages:
        free_cols: dict[str, list[int]] = {}
        for c in np.flatnonzero(~taken).tolist():
            free_cols.setdefault(key(cap[c]), []).append(c)
            if orig[c] != cap[c]:
                free_cols.setdefault(key(orig[c]), []).append(c)
        free_lay: dict[str, list[int]] = {}
        for j in np.flatnonzero(columns < 0).tolist():
            free_lay.setdefault(key(lay[j]), []).append(j)
        for k, js in free_lay.items():
            cs = sorted(set(free_cols.get(k, [])))
            if len(js) == 1 and len(cs) == 1 and not taken[cs[0]]:
                take(js[0], cs[0], why)
    match = LabelMatch(
        lay, columns, how, cap,
        unmatched_capture=[cap[c] for c in np.flatnonzero(~taken)],
        unmatched_layout=[lay[j] for j in np.flatnonzero(columns < 0)],
        unused_mapping=unused,
    )
    if match.n_matched == 0:
        raise LayoutError(
            f"{source}: none of its {len(cap)} marker labels match the {len(lay)} layout markers "
            f"(capture has {_short(cap, 4)}; layout has {_short(lay, 4)}): pass a label mapping file"
        )
    if match.n_matched < min_matched:
        raise LayoutError(
            f"{source}: only {match.n_matched} marker labels match the layout ({_short(list(match.pairs()), 4)}); "
            f"at least {min_matched} are needed: pass a label mapping file"
        )
    return match


# -- per-frame assignment of observed points to the solved rig's markers ------------------


def _needs_assignment(X: np.ndarray, C: np.ndarray, pred: np.ndarray, base: np.ndarray, gate_m: float) -> np.ndarray:
    """Frames whose labels the assignment could change: a labelled point beyond the gate of its marker's
    prediction (a swap, a displaced sample), or a point of another column within the gate of a marker the
    labels leave missing (an unlabelled fragment). The others keep their labels without an assignment."""
    posed = np.isfinite(pred[..., 0]).all(1)
    seen = np.isfinite(X[..., 0])
    with np.errstate(invalid="ignore"):
        far = (seen & ~(point_norms(X - pred) < gate_m)).any(1)
    other = np.setdiff1d(np.arange(C.shape[1]), base[base >= 0])
    near = np.zeros(X.shape[0], dtype=bool)
    if other.size:
        Co = C[:, other]
        rows = np.flatnonzero(np.isfinite(Co[..., 0]).any(1) & (~seen).any(1) & posed)
        for s in range(0, rows.size, 4096):
            r = rows[s : s + 4096]
            d = np.linalg.norm(Co[r][:, :, None] - pred[r][:, None], axis=-1)  # (n, M', K)
            with np.errstate(invalid="ignore"):
                near[r] = ((d < gate_m) & ~seen[r][:, None]).any((1, 2))
    return posed & (far | near)


def assign_markers(C: np.ndarray, pred: np.ndarray, gate_m: float) -> np.ndarray:
    """Per frame, the capture column (or −1) of each predicted marker: ``linear_sum_assignment`` with a gate.

    ``C`` (n, M, 3) are every capture column's points, ``pred`` (n, K, 3)
    where the solved rig puts each marker; an assignment costs the squared
    distance, and leaving a marker unassigned costs ``gate_m²``, so no point
    farther than the gate is ever taken (a ghost, a displaced sample).
    Frames without a prediction return −1 throughout.
    """
    from scipy.optimize import linear_sum_assignment

    n, K, _ = pred.shape
    out = np.full((n, K), -1, dtype=np.int64)
    g2 = gate_m * gate_m
    finite_c = np.isfinite(C[..., 0])
    finite_p = np.isfinite(pred[..., 0])
    for f in range(n):
        cols = np.flatnonzero(finite_c[f])
        ks = np.flatnonzero(finite_p[f])
        if cols.size == 0 or ks.size == 0:
            continue
        d2 = ((pred[f, ks][:, None] - C[f, cols][None]) ** 2).sum(-1)
        cost = np.hstack([d2, np.where(np.eye(ks.size, dtype=bool), g2, np.inf)])
        cost = np.where(np.isfinite(cost), cost, 1e6 * g2 + d2.max(initial=0.0))
        r, c = linear_sum_assignment(cost)
        take = (c < cols.size) & (cost[r, np.minimum(c, cost.shape[1] - 1)] < g2)
        out[f, ks[r[take]]] = cols[c[take]]
    return out


def matching(labels: Sequence[str], patterns: Sequence[str] | None) -> np.ndarray:
    """Boolean mask of the labels that match any of the glob patterns (case-insensitive)."""
    import fnmatch

    pats = [p.casefold() for p in (patterns or ())]
    return np.array([any(fnmatch.fnmatchcase(l.casefold(), p) for p in pats) for l in labels], dtype=bool)

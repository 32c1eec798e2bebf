"""``mocaptools review``: the page's data, the command, and the page itself in headless Chromium."""

from __future__ import annotations

import hashlib
import io as stdio
import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from gltf_validator import validate
from mocaptools import io
from mocaptools.errors import ReadError
from mocaptools.layout import Layout
from mocaptools.review import build_review, render
from mocaptools.review.chromium import Chromium, find_chromium
from mocaptools.review.page import MARKER_STEP_M, MODULES, THREE_VERSION, quantise_markers

VENDOR = Path(__file__).resolve().parents[1] / "mocaptools" / "review" / "vendor" / "three"
BACKGROUND = (0x20, 0x24, 0x2A)  # the viewer's clear colour
READY = "window.review && window.review.ready"


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from review_helpers import make_session

    return make_session(tmp_path_factory.mktemp("review"))


@pytest.fixture(scope="module")
def loaded(session):
    take = io.find("markers", session["take"])(session["take"])
    rig, curves = io.read_rig(session["solved"]), io.read_curves(session["solved"])
    report = json.loads(session["report"].read_text())
    return take, rig, curves, report, Layout.load(session["layout"])


@pytest.fixture(scope="module")
def page(session, run, tmp_path_factory):
    out = tmp_path_factory.mktemp("page") / "review.html"
    result = run("review", session["take"], session["solved"], "-o", out, "--report", session["report"])
    assert result.exit_code == 0, result.output
    return out


# -- data -------------------------------------------------------------------------------------
def test_markers_sit_on_the_solved_face(loaded):
    """Stabilised onto the solved face, the markers are as close to it as the solve found them."""
    take, rig, curves, report, layout = loaded
    r = build_review(take, rig, curves, layout=layout)
    assert r.markers.shape == (take.n_frames, len(layout), 3) and r.markers.dtype == np.float32
    assert not r.beside and r.virtual is not None
    ours = r.residual_mm
    theirs = np.array([np.nan if v is None else v for v in report["per_frame"]["residual_mm"]])
    ok = np.isfinite(ours) & np.isfinite(theirs)
    assert ok.mean() > 0.95
    # the solve's head pose and ours are fitted differently, the residual is the same to a fraction of a millimetre
    assert abs(np.median(ours[ok]) - np.median(theirs[ok])) < 0.1
    assert np.median(ours[ok]) < 1.0
    # a label swap makes frames the solve flagged stand out in ours too
    flagged = np.zeros(take.n_frames, bool)
    for a, b in report["flagged"]["ranges"]:
        flagged[a:b] = True
    assert flagged.any()
    assert np.nanmedian(ours[flagged]) > 3 * np.nanmedian(ours[~flagged])


def test_report_gives_the_residual_ranges_and_summary(loaded, session):
    take, rig, curves, report, layout = loaded
    r = build_review(take, rig, curves, layout=layout, report=report, report_path=session["report"])
    assert r.ranges == report["flagged"]["ranges"]
    assert r.threshold_mm == report["flagged"]["threshold_mm"]
    np.testing.assert_allclose(r.residual_mm, np.array(report["per_frame"]["residual_mm"], dtype=float))
    assert {"labels", "gaps filled", "stabilisation residual", "flagged"} <= set(r.summary)
    assert str(report["gaps"]["spline"]) in r.summary["gaps filled"]


def test_without_report_flags_come_from_the_residual(loaded):
    take, rig, curves, _, layout = loaded
    r = build_review(take, rig, curves, layout=layout)
    res = np.nan_to_num(r.residual_mm)
    for a, b in r.ranges:
        assert (res[a:b] > r.threshold_mm).all()
    covered = np.zeros(take.n_frames, bool)
    for a, b in r.ranges:
        covered[a:b] = True
    assert not (res[~covered] > r.threshold_mm).any()


def test_without_layout_markers_go_beside_the_face(loaded):
    take, rig, curves, _, _ = loaded
    r = build_review(take, rig, curves)
    assert r.beside and r.virtual is None and r.residual_mm is None and r.ranges == []
    seen = np.isfinite(r.markers[..., 0])
    assert seen.mean() > 0.9
    assert np.nanmin(r.markers[..., 0]) > rig.neutral[:, 0].max()
    # stabilised on themselves: the markers' spread over time is expression, not head motion (5°, 10 mm)
    raw = np.nanstd(take.positions, axis=0).max()
    assert np.nanstd(r.markers, axis=0).max() < 0.5 * raw


def test_mismatched_inputs_are_refused(loaded, session):
    take, rig, curves, report, layout = loaded
    short = take.__class__(take.positions[:-5], take.labels, take.rate, dict(take.meta))
    with pytest.raises(ReadError, match="frames"):
        build_review(short, rig, curves, layout=layout)
    slow = take.__class__(take.positions, take.labels, take.rate / 2, dict(take.meta))
    with pytest.raises(ReadError, match="fps"):
        build_review(slow, rig, curves, layout=layout)
    with pytest.raises(ReadError, match="not a solve report"):
        build_review(take, rig, curves, report={"frames": take.n_frames}, report_path=session["report"])
    with pytest.raises(ReadError, match="covers"):
        build_review(take, rig, curves, report=report | {"frames": 3}, report_path=session["report"])


# -- page -------------------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, hnp.array_shapes(min_dims=3, max_dims=3, min_side=1, max_side=6).map(lambda s: (*s[:2], 3)),
                  elements=st.one_of(st.floats(-0.16, 0.16), st.just(np.nan))))
def test_quantised_markers_come_back_within_half_a_step(markers):
    """What the page decodes (steps × 10 µm + median) is within 5 µm of the markers; missing stays missing."""
    markers[np.isnan(markers).any(-1)] = np.nan
    q, offset = quantise_markers(markers)
    n, K, _ = markers.shape
    assert q.shape == (K, 3, n) and q.dtype == np.dtype("<i2")
    back = np.where(q == -32768, np.nan, q * MARKER_STEP_M + offset[:, :, None]).transpose(2, 0, 1)
    gone = np.isnan(back)
    assert (gone == np.isnan(markers)).all()  # nothing farther than 327 mm from the median here: nothing dropped
    np.testing.assert_array_less(np.abs(back[~gone] - markers[~gone]), MARKER_STEP_M / 2 + 1e-12)


def test_markers_beyond_the_int16_range_are_drawn_missing():
    markers = np.zeros((5, 2, 3))
    markers[3, 1, 2] = 0.5  # half a metre from the marker's median: a glitch, not a face
    q, _ = quantise_markers(markers)
    assert q[1, 2, 3] == -32768 and (np.delete(q.reshape(-1), 1 * 15 + 2 * 5 + 3) == 0).all()


def test_vendored_three_is_the_pinned_release():
    sums = dict(line.split()[::-1] for line in (VENDOR / "SHA256SUMS").read_text().splitlines())
    for name, digest in sums.items():
        assert hashlib.sha256((VENDOR / name).read_bytes()).hexdigest() == digest, name
    assert {f for f, _ in MODULES.values()} | {"LICENSE"} == set(sums)
    assert f'="{THREE_VERSION.split(".")[1]}"' in (VENDOR / "three.core.min.js").read_text()  # three's REVISION


def test_page_is_self_contained(page, session, loaded, tmp_path):
    report = loaded[3]
    text = page.read_text()
    assert "Copyright" in text and "three.js authors" in text.lower()  # the licence travels with the code
    # nothing loaded from elsewhere: every src/href is a data: URL, a fragment, or absent
    for attr in re.findall(r"""(?:src|href)\s*=\s*["']([^"']*)""", text):
        assert attr.startswith(("data:", "#")), attr
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', text, re.S).group(1))["imports"]
    assert set(imports) == set(MODULES) and all(u.startswith("data:text/javascript;base64,") for u in imports.values())
    import base64

    glb = "".join(re.findall(r'<script type="application/octet-stream" class="review-glb">(.*?)</script>', text, re.S))
    embedded = tmp_path / "embedded.glb"
    embedded.write_bytes(base64.b64decode(glb))
    assert not validate(embedded)
    # the solved glb, lighter: the same rig, the weights to 1/65535, no head channels (the viewer does not read them)
    rig, solved = io.read_rig(session["solved"]), io.read_curves(session["solved"])
    rig2, curves = io.read_rig(embedded), io.read_curves(embedded)
    np.testing.assert_array_equal(rig2.neutral, rig.neutral)
    np.testing.assert_array_equal(rig2.deltas, rig.deltas)
    np.testing.assert_array_equal(rig2.triangles, rig.triangles)
    assert curves.fps == solved.fps and curves.n_frames == report["frames"]
    assert np.abs(curves.weights - solved.weights).max() <= 0.5 / 65535 + 1e-7
    assert solved.channels and not curves.channels
    assert embedded.stat().st_size < session["solved"].stat().st_size


def test_cli_errors_are_one_line(session, run, tmp_path):
    r = run("review", session["take"], session["solved"], "-o", tmp_path / "x.png")
    assert r.exit_code == 1 and "written as .html" in r.output
    r = run("review", session["take"], tmp_path / "nope.glb", "-o", tmp_path / "x.html")
    assert r.exit_code == 1 and "no such file" in r.output
    r = run("review", session["take"], session["report"], "-o", tmp_path / "x.html")
    assert r.exit_code == 1 and ".glb" in r.output
    r = run("review", session["take"], session["solved"], "-o", session["report"], "--report", session["report"])
    assert r.exit_code == 1
    assert not (tmp_path / "x.html").exists()
    assert "Traceback" not in r.output


def test_report_names_the_layout(session, run, tmp_path):
    """With only the report, the layout comes from the model it names: markers go over the face."""
    out = tmp_path / "r.html"
    r = run("review", session["take"], session["solved"], "-o", out, "--report", session["report"])
    assert r.exit_code == 0 and "over the face" in r.output
    r = run("review", session["take"], session["solved"], "-o", out)
    assert r.exit_code == 0 and "beside the face" in r.output


# -- in the browser ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    if find_chromium() is None:
        from optional import missing

        missing("chromium", "no Chromium for the review page tests (apt-get install chromium)")
    with Chromium(width=1280, height=760) as b:
        b.call("Network.enable", page=True)
        yield b


def _pixels(png: bytes) -> np.ndarray:
    import matplotlib.image

    return (matplotlib.image.imread(stdio.BytesIO(png), format="png")[..., :3] * 255).round().astype(np.int16)


def _rect(browser, selector: str) -> dict:
    return browser.evaluate(f"(() => {{ const r = document.querySelector('{selector}').getBoundingClientRect(); "
                            "return {x: r.left, y: r.top, w: r.width, h: r.height}; })()")


def _viewport(browser, png: bytes) -> np.ndarray:
    r = _rect(browser, "#view canvas")
    img = _pixels(png)
    return img[int(r["y"]) + 30 : int(r["y"] + r["h"]), int(r["x"]) : int(r["x"] + r["w"])]  # below the legend


def _moving_frames(curves) -> tuple[int, int]:
    """The first frame and the one whose weights differ most from it."""
    W = curves.weights
    return 0, int(np.argmax(np.abs(W - W[0]).sum(1)))


def test_face_is_drawn_and_moves(browser, page, loaded):
    _, rig, curves, _, _ = loaded
    a, b = _moving_frames(curves)
    assert a != b
    url = page.as_uri()
    shots = {}
    for f in (a, b, a):
        browser.open(f"{url}#frame={f}&captured=0&solved=0", ready=READY)
        assert browser.evaluate("window.review.frame") == f
        shots.setdefault(f, []).append(_viewport(browser, browser.screenshot()))
    assert not browser.errors
    face = np.abs(shots[a][0] - np.array(BACKGROUND)).max(-1) > 12
    assert face.mean() > 0.05, f"only {face.mean():.1%} of the viewport is not background"
    # the face is the middle of the picture, not a border or a legend
    rows, cols = np.flatnonzero(face.any(1)), np.flatnonzero(face.any(0))
    assert 0.2 < cols.mean() / face.shape[1] < 0.8 and 0.2 < rows.mean() / face.shape[0] < 0.8
    changed = np.abs(shots[b][0] - shots[a][0]).max(-1) > 12
    assert changed.sum() > 200, f"{changed.sum()} pixels changed between frames {a} and {b}"
    face_b = np.abs(shots[b][0] - np.array(BACKGROUND)).max(-1) > 12
    assert (changed & (face | face_b)).sum() > 0.9 * changed.sum()  # what moved is the face (where it was or went)
    # the same frame twice draws the same picture: the change above is the animation, not noise
    assert np.abs(shots[a][1] - shots[a][0]).max() <= 2
    requests = [e["params"]["request"]["url"] for e in browser.events if e.get("method") == "Network.requestWillBeSent"]
    assert requests and all(u.startswith(("file:", "data:")) for u in requests), requests


def test_markers_are_drawn_and_labelled_on_hover(browser, page, loaded):
    *_, layout = loaded
    browser.open(f"{page.as_uri()}#frame=10", ready=READY)
    with_markers = _viewport(browser, browser.screenshot())
    orange = (np.abs(with_markers - np.array([0xFF, 0x8C, 0x1A])).max(-1) < 40).sum()
    assert orange > 50
    k = 5
    p = browser.evaluate(f"window.review.screenOf('captured', {k})")
    assert p is not None
    browser.hover(p["x"], p["y"])
    browser.wait("!document.getElementById('tip').hidden")
    tip = browser.evaluate("document.getElementById('tip').textContent")
    assert tip.startswith(layout.labels[k]) and "mm" in tip


def test_clicking_a_flagged_range_jumps_there(browser, page, loaded):
    *_, report, _ = loaded
    ranges = report["flagged"]["ranges"]
    n = report["frames"]
    a, b = max(ranges, key=lambda r: r[1] - r[0])
    browser.open(f"{page.as_uri()}#frame=0", ready=READY)
    assert browser.evaluate("window.review.frame") == 0
    r = _rect(browser, "#chart")
    browser.click(r["x"] + r["w"] * (a + b) / 2 / n, r["y"] + r["h"] / 2)
    browser.wait(f"window.review.frame === {a}")
    # the page shows it: the scrubber and the clock moved too
    assert browser.evaluate("document.getElementById('scrub').value") == str(a)
    assert f"frame {a} " in browser.evaluate("document.getElementById('clock').textContent")
    # a click outside every flagged range seeks to the frame under the pointer
    gaps = [f for f in range(n) if all(not (lo - 10 <= f < hi + 10) for lo, hi in ranges)]
    f = gaps[len(gaps) // 2]
    browser.click(r["x"] + r["w"] * (f + 0.5) / n, r["y"] + r["h"] / 2)
    browser.wait(f"Math.abs(window.review.frame - {f}) <= 1")


def test_flagged_range_list_links_jump_there(browser, page, loaded):
    *_, report, _ = loaded
    a, _ = report["flagged"]["ranges"][-1]
    browser.open(f"{page.as_uri()}#frame=0", ready=READY)
    p = browser.evaluate("(() => { const r = document.querySelector('#ranges li:last-child a').getBoundingClientRect(); "
                         "return {x: r.left + r.width / 2, y: r.top + r.height / 2}; })()")
    browser.click(p["x"], p["y"])
    browser.wait(f"window.review.frame === {a}")


def test_play_advances_at_the_take_rate(browser, page):
    """Played, the page advances ``rate`` frames a second (two samples, so the start-up does not count).

    Each sample is taken in an animation frame, after the page's own loop set
    the frame for that frame's timestamp: on a loaded machine the ticks are far
    apart, and a sample between them would read a frame one tick old.
    """
    import time

    sample = "new Promise((done) => requestAnimationFrame((now) => done([window.review.frame, now])))"
    browser.open(f"{page.as_uri()}#frame=0", ready=READY)
    browser.evaluate("window.review.play()")
    browser.wait("window.review.frame > 0")
    f1, t1 = browser.evaluate(sample)
    time.sleep(2.0)
    f2, t2 = browser.evaluate(sample)
    rate = browser.evaluate("window.review.data.rate")
    browser.evaluate("window.review.pause()")
    assert (f2 - f1) / ((t2 - t1) / 1000) == pytest.approx(rate, rel=0.25)

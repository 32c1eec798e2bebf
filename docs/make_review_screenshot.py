"""Make docs/review.png, the README's picture of the review page (needs Chromium, see tests/README.md).

A 6-second simulated take on the bundled sample rig with two label swaps
(the tests' session), solved and reviewed, shown at the first frame of its
longest flagged range. Run: ``python docs/make_review_screenshot.py``.
"""

from __future__ import annotations

import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
OUT = ROOT / "docs" / "review.png"
WIDTH, HEIGHT = 1200, 640
COLOURS = 96  # a palette PNG keeps the picture small


def main() -> None:
    from cli_helpers import run
    from PIL import Image
    from review_helpers import make_session

    from mocaptools.review.chromium import Chromium

    with tempfile.TemporaryDirectory() as tmp:
        paths = make_session(Path(tmp))
        page = Path(tmp) / "review.html"
        result = run("review", paths["take"], paths["solved"], "-o", page, "--report", paths["report"])
        if result.exit_code != 0:
            raise SystemExit(result.output)
        ranges = json.loads(paths["report"].read_text())["flagged"]["ranges"]
        frame = max(ranges, key=lambda r: r[1] - r[0])[0] + 5 if ranges else 0
        with Chromium(width=WIDTH, height=HEIGHT) as browser:
            browser.open(f"{page.as_uri()}#frame={frame}", ready="window.review && window.review.ready")
            png = browser.screenshot()
    img = Image.open(io.BytesIO(png)).convert("RGB").quantize(COLOURS, dither=Image.Dither.NONE)
    img.save(OUT, optimize=True)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} kB), frame {frame}")


if __name__ == "__main__":
    main()

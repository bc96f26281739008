"""README.md and docs/: every relative link, image and #anchor resolves, every image in docs/img
is shown somewhere, and the README's tour of the API runs as written."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), ROOT / "benchmarks" / "results" / "README.md"]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6}) (.*)$")


def _outside_code(text: str) -> list[str]:
    """The lines outside fenced code blocks."""
    lines, fence = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fence = not fence
            continue
        if not fence:
            lines.append(line)
    return lines


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens.

    >>> slug("The hand's lag: two context frames and two-step windows")
    'the-hands-lag-two-context-frames-and-two-step-windows'
    >>> slug("LPIPS and FVD (`coco_rl/metrics/lpips.py`, `coco_rl/metrics/fvd.py`)")
    'lpips-and-fvd-coco_rlmetricslpipspy-coco_rlmetricsfvdpy'
    """
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    fence = False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fence = not fence
        m = None if fence else HEADING.match(line)
        if m:
            s = slug(m.group(2))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def _links(page: Path):
    for line in _outside_code(page.read_text()):
        for target in LINK.findall(line):
            if not re.match(r"^[a-z]+:", target):
                yield target


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    broken = []
    for target in _links(page):
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: {dest.name} has no heading #{anchor}")
    assert not broken, f"{page.relative_to(ROOT)}:\n" + "\n".join(broken)


def test_every_image_is_shown_somewhere():
    shown = {(page.parent / t.partition("#")[0]).resolve() for page in PAGES for t in _links(page)}
    unused = [p.name for p in sorted((ROOT / "docs" / "img").iterdir()) if p.resolve() not in shown]
    assert not unused, f"docs/img holds images no page shows: {unused}"


def test_the_readme_tour_runs(tmp_path):
    text = (ROOT / "README.md").read_text()
    tour = text.split("## A tour of the API", 1)[1].split("\n## ", 1)[0]
    code = "\n".join(re.findall(r"```python\n(.*?)```", tour, re.S))
    assert "CoCoLoss" in code and "CategoricalCEMPlanner" in code  # the tour was found
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "'ARC_ref': 1.0" in out.stdout  # the simulator's line of the tour

"""Every relative link of the README and docs/ points at a file that exists and, with a #fragment, at a heading
of it (the anchor GitHub derives from the heading's text): the repository's documentation is all its users see."""

from __future__ import annotations

import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$")


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation dropped, spaces as hyphens."""
    text = re.sub(r"`|\*|_(?=\W)|(?<=\W)_", "", heading.strip().lower())
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # a link keeps its text
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def prose(path: Path):
    """(line number, line) of a Markdown page outside its fenced code blocks."""
    fenced = False
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced:
            yield number, line


@functools.lru_cache(maxsize=None)
def anchors(path: Path) -> frozenset[str]:
    return frozenset(anchor(m.group(1)) for _, line in prose(path) if (m := HEADING.match(line)))


def links(path: Path):
    for number, line in prose(path):
        for target in LINK.findall(re.sub(r"`[^`]*`", "", line)):
            if not re.match(r"[a-z]+:", target):  # http(s):, mailto:
                yield number, target


def test_the_anchor_rule_on_headings_of_this_repository():
    assert anchor("Departures from the paper") == "departures-from-the-paper"
    assert anchor("LPIPS and FVD weights") == "lpips-and-fvd-weights"
    assert anchor("The `evaluate` command") == "the-evaluate-command"
    assert anchor("Errors and exit status") == "errors-and-exit-status"


def test_every_relative_link_of_the_docs_resolves():
    pages = [ROOT / "README.md", ROOT / "results" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        for number, target in links(page):
            file, _, fragment = target.partition("#")
            dest = (page.parent / file).resolve() if file else page
            where = f"{page.relative_to(ROOT)}:{number}: {target}"
            if not dest.exists():
                broken.append(f"{where} (no such file)")
            elif fragment and dest.suffix == ".md" and fragment not in anchors(dest):
                broken.append(f"{where} (no heading #{fragment} in {dest.relative_to(ROOT)})")
    assert not broken, "\n".join(broken)


def test_every_results_report_is_in_the_index():
    listed = {target for _, target in links(ROOT / "results" / "README.md")}
    reports = {p.name for p in (ROOT / "results").glob("*.md") if p.name != "README.md"}
    assert reports <= listed, f"results/README.md lists none of {sorted(reports - listed)}"

"""The README stays true: its set-up is the two make commands, every `avo-xai COMMAND` it names
exists, and every relative link and image points to a file (and heading) that exists."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from avo_xai.cli.main import _command_modules

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))

# -- set-up and commands ---------------------------------------------------------------------

def test_setup_is_the_two_make_commands_first():
    text = README.read_text()
    setup = text.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```\n(.*?)```", setup, re.S)
    assert block, "the Set-up section needs a code block"
    lines = [ln.split("#")[0].strip() for ln in block.group(1).splitlines() if ln.strip()]
    assert lines == ["make demo", "make test"]
    assert text.index("## Set-up") < text.index("## Quick start") < text.index("## Commands")


def _named_commands(text: str) -> set[str]:
    """Subcommands the README writes as code: `avo-xai NAME` spans and code-block lines."""
    names = set(re.findall(r"`avo-xai ([a-z][a-z0-9-]*)", text))
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, re.S):
        names |= set(re.findall(r"^\s*(?:\$ )?avo-xai ([a-z][a-z0-9-]*)", block, re.M))
    return names


def test_named_commands_exist():
    names = _named_commands(README.read_text())
    assert {"saliency", "consistency", "loss", "trust", "evaluate", "train", "export", "zoo", "report",
            "demo", "synth", "metrics", "segment", "scenarios"} <= names
    unknown = names - set(_command_modules())
    assert not unknown, f"README.md names commands that avo-xai lacks: {sorted(unknown)}"


def test_command_scan_catches_a_typo():
    assert _named_commands("run `avo-xai salency --seq 07`\n```\navo-xai evalute --seq 07\n```\n") == {
        "salency", "evalute"}


# -- links -----------------------------------------------------------------------------------

def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to dashes."""
    return re.sub(r"[^a-z0-9 _-]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    return {_slug(h) for h in re.findall(r"^#{1,6} (.+)$", text, re.M)}


def _links(text: str) -> list[str]:
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold no links
    targets = re.findall(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text)
    targets += re.findall(r"<img[^>]*\bsrc=\"([^\"]+)\"", text)
    return [t for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:", t)]  # skip http:, mailto:


@pytest.mark.parametrize("page", [README, *DOCS], ids=lambda p: p.relative_to(REPO).as_posix())
def test_relative_links_and_images_exist(page):
    bad = []
    for target in _links(page.read_text()):
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        if not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(target)
    assert not bad, f"{page.name}: broken links {bad}"
    if page == README:
        assert len(_links(page.read_text())) >= 10


def test_link_check_catches_a_broken_link(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# Top\n![x](missing.png) [y](#top) [z](#nowhere) [w](https://example.org)\n")
    links = _links(page.read_text())
    assert links == ["missing.png", "#top", "#nowhere"]
    assert "top" in _anchors(page) and "nowhere" not in _anchors(page)

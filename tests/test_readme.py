"""The README stays true: its performance table is what benchmarks/perf_table.py generates from
benchmarks/results/ now, its set-up is the two make commands, every `avo-xai COMMAND` it names
exists, and every relative link and image points to a file (and heading) that exists."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

from avo_xai.cli.main import COMMANDS

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))

def _perf_table_module():
    spec = importlib.util.spec_from_file_location("perf_table", REPO / "benchmarks" / "perf_table.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


perf_table = _perf_table_module()


# -- the performance table -------------------------------------------------------------------

def test_readme_table_is_the_generated_one():
    text = README.read_text()
    assert perf_table.readme_table(text) == perf_table.perf_table(), (
        "README.md's performance table differs from benchmarks/results/: run "
        "`python benchmarks/perf_table.py --write README.md`")


def test_table_has_a_row_per_result_file():
    table = perf_table.perf_table()
    files = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "benchmarks" / "results").glob("*.json"))
    assert files
    for f in files:
        assert f"]({f})" in table, f
    data = json.loads((REPO / "benchmarks" / "results" / "forward_bench.json").read_text())
    assert f"{data['torch_eager_ms']:.1f} / {data['onnxruntime_ms']:.1f} ms" in table


def _bench(tmp_path: Path, name: str, data: dict) -> Path:
    (tmp_path / name).write_text(json.dumps(data))
    return tmp_path


def test_table_follows_the_json(tmp_path):
    d = {"config": "small", "arch": "avo", "input": "96x312", "threads": 1, "torch_eager_ms": 12.34,
         "onnxruntime_ms": 5.67, "speedup": 2.18, "target_speedup": 1.8,
         "machine": {"cpu": "Intel(R) Xeon(R) Processor", "cores": 16, "hardware_bf16": True},
         "created": "2027-01-02T03:04:05+0000", "commit": "0123456789abcdef"}
    rows = perf_table.perf_rows(_bench(tmp_path, "forward_bench_x.json", d))
    assert len(rows) == 1
    row = rows[0]
    assert "12.3 / 5.7 ms (2.18x; target 1.8x)" == row.figure
    assert row.machine == "Intel Xeon, 16 cores, bf16 in hardware"
    assert row.recorded == "2027-01-02 012345678"
    assert "1 thread:" in row.what


def test_unknown_benchmark_still_gets_a_row(tmp_path):
    rows = perf_table.perf_rows(_bench(tmp_path, "shard_bench.json", {"workers": 4, "s_per_frame": 0.5}))
    assert [(r.what, r.figure, r.machine, r.recorded) for r in rows] == [
        ("shard bench", "workers 4, s_per_frame 0.500", "not recorded", "not recorded")]


def test_damaged_result_is_one_line_naming_it(tmp_path):
    (tmp_path / "train_bench.json").write_text("{not json")
    with pytest.raises(perf_table.PerfTableError, match=r"train_bench\.json: not readable JSON"):
        perf_table.perf_rows(tmp_path)
    (tmp_path / "train_bench.json").write_text(json.dumps({"config": "small"}))
    with pytest.raises(perf_table.PerfTableError, match=r"train_bench\.json: missing or malformed field"):
        perf_table.perf_rows(tmp_path)


def test_write_replaces_only_between_the_markers(tmp_path):
    results = _bench(tmp_path, "road_bench.json", {"input": "8x8", "patch": 4, "steps": 3, "calls": 9,
                                                    "old_s": 2.0, "new_s": 1.0, "speedup": 2.0})
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\n\nbefore\n{perf_table.START}\nstale | table\n{perf_table.END}\nafter\n")
    assert perf_table.write_readme(readme, results) is True
    text = readme.read_text()
    assert text.startswith("# t\n\nbefore\n") and text.endswith(f"{perf_table.END}\nafter\n")
    assert "stale" not in text and "2.00 / 1.00 s (2.00x)" in text
    assert perf_table.readme_table(text) == perf_table.perf_table(results)
    assert perf_table.write_readme(readme, results) is False  # already current

    readme.write_text("# no markers\n")
    with pytest.raises(perf_table.PerfTableError, match="README.md: needs one"):
        perf_table.write_readme(readme, results)
    assert readme.read_text() == "# no markers\n"


def test_cli_prints_and_reports_errors(tmp_path, capsys):
    assert perf_table.main(["--results", str(tmp_path / "missing")]) == 1
    assert "perf_table.py: error:" in capsys.readouterr().err
    assert perf_table.main([]) == 0
    assert capsys.readouterr().out == perf_table.perf_table()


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
    unknown = names - set(COMMANDS)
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

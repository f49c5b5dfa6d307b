"""The README's performance table, generated from the JSON files in ``benchmarks/results/``.

    python benchmarks/perf_table.py                    # print the markdown table
    python benchmarks/perf_table.py --write README.md  # replace the table between the markers

Each benchmark writes its figures as JSON (``forward_bench.py``, ``ig_bench.py``,
``road_bench.py``, ``train_bench.py``; the trust checks' ``manifest.json`` records their run
time). This script turns them into rows (what was measured, the figure, the machine, the date or
commit where the file records one, the source file), so that the README cannot drift from the
measurements: ``tests/test_readme.py`` compares the README's table with this output. A JSON file
of a kind this script does not know still gets a row with its top-level numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from avo_xai._fs import atomic_file  # a failed write leaves the README as it was
from avo_xai.errors import AvoXaiError

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
START = "<!-- perf-table:start -->"
END = "<!-- perf-table:end -->"
NOT_RECORDED = "not recorded"


class PerfTableError(AvoXaiError):
    """A results file or the README cannot be used; the message is one line."""


@dataclass(frozen=True)
class PerfRow:
    """One line of the table: what was measured, its figure, where and when, from which file."""

    what: str
    figure: str
    machine: str
    recorded: str
    source: str  # path relative to the repository root


# -- formatting ------------------------------------------------------------------------------

def _num(x: float, digits: int = 3) -> str:
    """``x`` with ``digits`` significant digits, in plain or 1.2e-03 notation as fits."""
    x = float(x)
    if x == 0 or not math.isfinite(x):
        return str(x) if not math.isfinite(x) else "0"
    if 1e-2 <= abs(x) < 1e5:
        decimals = max(0, digits - 1 - math.floor(math.log10(abs(x))))
        return f"{x:.{decimals}f}"
    return f"{x:.{digits - 1}e}"


def _sci(x: float) -> str:
    return f"{float(x):.1e}"


def _ratio(x: float) -> str:
    return f"{float(x):.2f}x"


def _machine(data: dict) -> str:
    """The machine as the file records it: CPU, cores, whether it has bfloat16 in hardware."""
    m = data.get("machine")
    if not isinstance(m, dict):
        return NOT_RECORDED
    cpu = str(m.get("cpu") or "CPU").replace("(R)", "").replace("(TM)", "")
    cpu = " ".join(cpu.replace(" Processor", "").split())
    parts = [cpu]
    if m.get("cores"):
        parts.append(f"{m['cores']} cores")
    if "hardware_bf16" in m:
        parts.append("bf16 in hardware" if m["hardware_bf16"] else "no bf16 in hardware")
    if m.get("gpu"):
        parts.append(str(m["gpu"]))
    return ", ".join(parts)


def _recorded(data: dict) -> str:
    """Date (YYYY-MM-DD) and commit if the file records them, else ``not recorded``."""
    date = next((str(data[k]) for k in ("date", "created", "timestamp") if data.get(k)), "")
    commit = next((str(data[k]) for k in ("commit", "git_commit") if data.get(k)), "")
    parts = [date[:10]] if date else []
    if commit:
        parts.append(commit[:9])
    return " ".join(parts) or NOT_RECORDED


def _threads(data: dict) -> str:
    n = data.get("threads")
    if not n:
        return ""
    return f", {n} thread" + ("s" if n != 1 else "")


def _loaded_note(path: Path) -> str:
    return " (taken while another job held a core: not comparable)" if "loaded" in path.stem else ""


# -- one reader per benchmark ----------------------------------------------------------------

def _forward(path: Path, d: dict) -> list[tuple[str, str]]:
    what = (f"one recurrent step, {d.get('config')} {d.get('arch')} at {d.get('input')}{_threads(d)}: "
            "torch eager / onnxruntime")
    fig = f"{d['torch_eager_ms']:.1f} / {d['onnxruntime_ms']:.1f} ms ({_ratio(d['speedup'])}"
    if d.get("target_speedup"):
        fig += f"; target {d['target_speedup']:g}x"
    return [(what, fig + ")")]


def _train(path: Path, d: dict) -> list[tuple[str, str]]:
    batch = d.get("batch") or ["?", "?"]
    what = (f"training step, {d.get('config')} {d.get('arch')}, {batch[0]} x {batch[1]} pairs"
            f"{_threads(d)}: fp32 / bf16 encoder")
    ms = d["ms_per_step"]
    return [(what, f"{ms['fp32']:.0f} / {ms['bf16']:.0f} ms ({_ratio(d['speedup_bf16'])})")]


def _road(path: Path, d: dict) -> list[tuple[str, str]]:
    what = (f"ROAD imputation of the trust curves, {d.get('input')}, {d.get('patch')}-pixel patches, "
            f"{d.get('steps')} curve points, {d.get('calls')} calls: before / now")
    fig = f"{_num(d['old_s'])} / {_num(d['new_s'])} s ({_ratio(d['speedup'])}"
    if d.get("target_speedup"):
        fig += f"; target {d['target_speedup']:g}x"
    fig += ")"
    if "max_abs_difference" in d:
        fig += f", max difference {_sci(d['max_abs_difference'])}"
    return [(what, fig)]


def _speedups_by_repeat(d: dict) -> list[float]:
    if d.get("speedup_by_repeat"):
        return [float(x) for x in d["speedup_by_repeat"]]
    t = d.get("timings_s") or {}
    naive, engine = t.get("naive") or [], t.get("engine") or []
    return [a / b for a, b in zip(naive, engine) if b]


def _ig(path: Path, d: dict) -> list[tuple[str, str]]:
    model = d.get("model") or f"{d.get('config')} {d.get('arch')}"
    head = f"IG of {model} at {d.get('size')}, {d.get('steps')} steps"
    if d.get("frames"):
        head += f" ({d['frames']})"
    loaded = _loaded_note(path)
    rows = [(f"{head}{_threads(d)}: naive captum / engine / fp32 compute bound{loaded}",
             f"{d['naive_s_per_frame']:.1f} / {d['engine_s_per_frame']:.1f} / "
             f"{d['compute_bound_s_per_frame']:.2g} s a frame")]
    if not loaded:  # speed-ups and memory of a loaded run say nothing about the engine
        reps = _speedups_by_repeat(d)
        fig = _ratio(d["speedup"])
        if len(reps) > 1:
            fig += " (" + ", ".join(_ratio(r) for r in reps) + ")"
        fig += f"; {100 * d['fraction_of_bound']:.0f} % of the bound"
        rows.append(("same run: engine over naive captum, best of each (repeat by repeat); "
                     "share of the compute bound", fig))
        if d.get("peak_gib") and d.get("linearity_ratio") is not None:
            rows.append(("same run: engine peak memory; time for 4 frames against 2",
                         f"{d['peak_gib']['engine']:.2f} GiB; {_ratio(d['linearity_ratio'])}"))
    if "agreement" in d:
        a = d["agreement"]
        verdict = "met" if a.get("passed") else (
            "absolute target met, relative missed" if a.get("within_max") else "missed")
        rows.append((f"{head}: relative L2 to a float64 IG, engine / naive captum (target: engine "
                     f"<= {_sci(a['max'])} and <= {a['ratio']:g}x naive's)",
                     f"{_sci(a['engine'])} / {_sci(a['naive'])}, {verdict}"))
    elif "relative_l2_to_fp64" in d:
        r = d["relative_l2_to_fp64"]
        rows.append(("same run: relative L2 to a float64 IG, naive captum / engine",
                     f"{_sci(r['naive'])} / {_sci(r['engine'])}"))
    fig = f"{_sci(d['relative_l2'])}"
    label = "engine"
    if "matched_layout" in d:
        fig += f" / {_sci(d['matched_layout']['relative_l2_to_naive'])}"
        label += " / naive's own layout, frozen and batched"
    rows.append((f"same run: relative L2 to naive captum, {label}", fig))
    if "quadrature" in d:
        q = d["quadrature"]
        rows.append((f"same run: quadrature error against float64 at {q['reference_steps']} steps "
                     f"({q['rule']})", _sci(q["engine"])))
    if d.get("rules"):
        tol = d.get("rules_tolerance", 0.01)
        parts = [f"{rule} {info['steps_to_tolerance']}" for rule, info in
                 sorted(d["rules"].items(), key=lambda kv: kv[1]["steps_to_tolerance"])]
        rows.append((f"same model: IG steps to {100 * tol:g} % of the float64 reference, per captum rule",
                     ", ".join(parts)))
    return rows


def _trust(path: Path, d: dict) -> list[tuple[str, str]]:
    p = d.get("parameters") or {}
    data = (d.get("data") or {}).get("source", "")
    where = "real KITTI" if data.startswith("KITTI") else "built-in"
    methods = ", ".join(p.get("trust_methods") or d.get("methods") or [])
    what = (f"trust checks (`avo-xai trust`), {where} {p.get('seq')} frames {p.get('frames')}, {p.get('steps')} IG steps, "
            f"methods {methods}: run time per model")
    secs = d.get("seconds") or {}
    fig = ", ".join(f"{name} {s / 60:.0f} min" for name, s in secs.items())
    return [(what, fig or "-")]


def _scale(path: Path, d: dict) -> list[tuple[str, str]]:
    rows = []
    runs = d.get("throughput") or []
    if runs:
        first = runs[0]
        steps = (d.get("settings") or {}).get("steps", "?")
        what = (f"sharded IG of avo/small, built-in 07, {first['frames']} frames, {steps} steps, "
                f"{first['shards']} shards: " + " / ".join(r["runner"] for r in runs))
        fig = " / ".join(f"{r['frames_per_s']:.2f}" for r in runs) + " frames/s (" + ", ".join(
            _ratio(r["speedup_vs_serial"]) for r in runs[1:]) + " of serial)"
        rows.append((what, fig))
        if all("first_shard_start_s" in r for r in runs):
            rows.append(("same runs: seconds before the first shard starts; driver overhead per shard after it",
                         " / ".join(f"{r['first_shard_start_s']:.2f}" for r in runs) + " s; " +
                         " / ".join(f"{r['overhead_per_shard_after_start_s']:.3f}" for r in runs) + " s"))
    mem = [r for r in d.get("memory") or [] if "frames" in r]
    if mem:
        for code in dict.fromkeys(r["code"] for r in mem):
            pts = sorted((r["frames"], r["peak_rss_mb"]) for r in mem if r["code"] == code)
            slopes = [r for r in d["memory"] if r.get("code") == code and "slope_mb_per_frame" in r]
            what = f"peak memory of `avo-xai saliency`, avo/small, built-in 07, {code}: " + " / ".join(
                f"{n}" for n, _ in pts) + " frames"
            fig = " / ".join(f"{m:.0f}" for _, m in pts) + " MB"
            if slopes:
                fig += "; " + ", ".join(f"{r['slope_mb_per_frame']:.2f} MB a frame from {r['from_frames']} to "
                                        f"{r['to_frames']}" for r in slopes)
            rows.append((what, fig))
    return rows or _generic(path, d)


def _generic(path: Path, d: dict) -> list[tuple[str, str]]:
    """A file of a kind this script does not know: its first top-level numbers."""
    nums = [(k, v) for k, v in d.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    fig = ", ".join(f"{k} {v if isinstance(v, int) else _num(v)}" for k, v in nums[:4]) or "see the file"
    return [(path.stem.replace("_", " "), fig)]


READERS: dict[str, Callable[[Path, dict], list[tuple[str, str]]]] = {
    "forward_bench": _forward,
    "train_bench": _train,
    "road_bench": _road,
    "ig_bench": _ig,
    "scale_bench": _scale,
}


def _reader(path: Path, data: dict) -> Callable[[Path, dict], list[tuple[str, str]]]:
    if path.name == "manifest.json":
        return _trust if data.get("kind") == "trust" else _generic
    for prefix, reader in READERS.items():
        if path.stem == prefix or path.stem.startswith(prefix + "_"):
            return reader
    return _generic


def _files(results: Path) -> Iterable[Path]:
    """The JSON files in ``results`` (sorted), then each subfolder's ``manifest.json``."""
    yield from sorted(results.glob("*.json"))
    yield from sorted(results.glob("*/*/manifest.json"))
    yield from sorted(results.glob("*/manifest.json"))


def perf_rows(results: Path = RESULTS) -> list[PerfRow]:
    """Read every result file in ``results`` and return the table's rows, in file order."""
    results = Path(results)
    if not results.is_dir():
        raise PerfTableError(f"{results}: no such folder; run from the repository or pass --results")
    rows: list[PerfRow] = []
    for path in _files(results):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise PerfTableError(f"{path}: not readable JSON ({err}); re-run its benchmark or remove it") from None
        if not isinstance(data, dict):
            raise PerfTableError(f"{path}: expected a JSON object; re-run its benchmark or remove it")
        try:
            pairs = _reader(path, data)(path, data)
        except (KeyError, TypeError, ValueError, ZeroDivisionError) as err:
            raise PerfTableError(f"{path}: missing or malformed field {err}; re-run its benchmark") from None
        try:
            source = path.resolve().relative_to(REPO).as_posix()
        except ValueError:
            source = path.as_posix()
        rows += [PerfRow(what, fig, _machine(data), _recorded(data), source) for what, fig in pairs]
    return rows


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def perf_table(results: Path = RESULTS) -> str:
    """The markdown table (with a one-line note on how it is made), ending in a newline."""
    lines = ["_Generated by `python benchmarks/perf_table.py --write README.md` from "
             "`benchmarks/results/`; do not edit by hand._", "",
             "| measured | figure | machine | date / commit | file |", "|---|---|---|---|---|"]
    for r in perf_rows(results):
        label = r.source.removeprefix("benchmarks/results/")
        lines.append(f"| {_cell(r.what)} | {_cell(r.figure)} | {_cell(r.machine)} | {_cell(r.recorded)} "
                     f"| [{label}]({r.source}) |")
    return "\n".join(lines) + "\n"


def readme_table(text: str, where: str = "README.md") -> str:
    """The text between the perf-table markers of ``text`` (without the marker lines)."""
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise PerfTableError(f"{where}: needs one '{START}' line followed by one '{END}' line; add them "
                             "where the performance table goes")
    inner = text[text.index(START) + len(START):text.index(END)]
    return inner.strip("\n") + "\n"


def replace_table(text: str, table: str, where: str = "README.md") -> str:
    """``text`` with the part between the markers replaced by ``table``."""
    readme_table(text, where)  # validates the markers
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{table.rstrip()}\n{END}{tail}"


def write_readme(readme: Path, results: Path = RESULTS) -> bool:
    """Replace the table in ``readme``; True when the file changed."""
    readme = Path(readme)
    try:
        text = readme.read_text()
    except OSError as err:
        raise PerfTableError(f"{readme}: cannot read it ({err.strerror}); pass the README's path to --write") from None
    new = replace_table(text, perf_table(results), str(readme))
    if new == text:
        return False
    with atomic_file(readme) as fh:
        fh.write(new)
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=RESULTS, help="folder of benchmark JSON files")
    ap.add_argument("--write", type=Path, metavar="README", help="replace the table between the markers")
    args = ap.parse_args(argv)
    try:
        if args.write:
            changed = write_readme(args.write, args.results)
            print(f"{args.write}: performance table {'updated' if changed else 'already current'}")
        else:
            sys.stdout.write(perf_table(args.results))
    except AvoXaiError as err:
        print(f"perf_table.py: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

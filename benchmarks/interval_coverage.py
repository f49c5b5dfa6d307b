"""How often the project's interval of the mean holds the true mean, per number of frames.

    python benchmarks/interval_coverage.py [--replications 1000] [--phi 0.5] [--context-phis 0,0.8]
                                           [--sizes 3,4,...] [--out PATH]

For every series length n of ``--sizes``, ``--replications`` stationary AR(1) series (``--phi``,
mean 0) get the interval of their mean exactly as ``avo_xai/stats/bootstrap.py`` makes it
(automatic block, studentized t interval, 2000 resamples), with the minimum frame count lifted
so that it can be measured; the coverage is the share of intervals that hold 0. The minimum n is
the smallest size from which every size of the grid covers at least COVERAGE_TARGET: the rule
``MIN_INTERVAL_FRAMES`` must follow (the run says whether it does). ``--context-phis`` adds the
same columns for other correlations, to show what the rule does not promise. Seeded: a rerun
prints the same table.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from avo_xai.stats.bootstrap import COVERAGE_TARGET, MIN_INTERVAL_FRAMES, Coverage, interval_coverage

SIZES = (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 20, 25, 30, 40, 50, 75, 100, 150, 200, 300)


def coverage_table(sizes, phi: float, replications: int, seed: int = 0) -> list[Coverage]:
    """One :class:`Coverage` per size."""
    return [interval_coverage(n, phi=phi, replications=replications, seed=seed) for n in sizes]


def minimum_frames(rows: list[Coverage], target: float = COVERAGE_TARGET) -> int | None:
    """The smallest size from which every size of ``rows`` covers at least ``target`` (None: not
    even the largest)."""
    best = None
    for r in sorted(rows, key=lambda r: -r.frames):
        if r.coverage < target:
            break
        best = r.frames
    return best


def _agreement(found: int | None) -> str:
    if found == MIN_INTERVAL_FRAMES:
        return "agrees"
    if found is not None and found < MIN_INTERVAL_FRAMES:
        return "stricter than the simulation asks"
    return "DISAGREES: intervals are printed below the size that covers"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replications", type=int, default=1000)
    ap.add_argument("--phi", type=float, default=0.5)
    ap.add_argument("--context-phis", default="0,0.8", help="comma-separated; empty for none")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="also write the table to this text file")
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",")]
    others = [float(p) for p in a.context_phis.split(",") if p.strip()]
    t0 = time.perf_counter()
    main_rows = coverage_table(sizes, a.phi, a.replications, a.seed)
    context = {phi: coverage_table(sizes, phi, a.replications, a.seed) for phi in others}
    lines = [f"interval of the mean, AR(1) phi {a.phi:g}, {a.replications} replications per size, seed {a.seed} "
             f"(95 % intervals as avo_xai/stats/bootstrap.py makes them; coverage target {COVERAGE_TARGET:g})",
             "  n  coverage  +-1.96se  mean width  mean block  printed" + "".join(f"  phi {p:g}" for p in others)]
    for k, r in enumerate(main_rows):
        printed = "yes" if r.frames >= MIN_INTERVAL_FRAMES else "no"
        lines.append(f"{r.frames:>3}  {r.coverage:8.3f}  {1.96 * r.standard_error:8.3f}  {r.mean_width:10.3f}  "
                     f"{r.mean_block:10.1f}  {printed:>7}"
                     + "".join(f"  {context[p][k].coverage:7.3f}" for p in others))
    found = minimum_frames(main_rows)
    lines.append(f"minimum n (every size from it on covers >= {COVERAGE_TARGET:g}): {found}; "
                 f"MIN_INTERVAL_FRAMES = {MIN_INTERVAL_FRAMES} "
                 f"({_agreement(found)})")
    lines.append(f"{time.perf_counter() - t0:.0f} s")
    text = "\n".join(lines)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()

"""Measure a candidate pair against the numbers a shipped pair must meet (issue 35, item 2).

    python benchmarks/ship_check.py --avo runs/shipped/avo-settle.pt --deepvo runs/shipped/deepvo-settle.pt \
        --label train_shipped [--stages looks,evaluate,edited,val] [--work /tmp/ship_check]

Stages (each one `avo-xai` run or a direct call; the result folders go to --work):
- looks: the input-dependence probes with the state of the real sequence held, on KITTI 06 frames
  10, 20, 30, 40 (../shared/data/kitti_mini, else the tests' fixture) and built-in 07 frames
  100-140 every 10th: static and black pair in m a frame, the reversed pair's tz over the real one;
- evaluate: t_rel on built-in 07 and on 07 mirrored (`evaluate --mirror`);
- edited: t_rel on the whole of 07 re-rendered without its moving objects (`counterfactual
  --frames all --edit remove-moving --context edited`);
- val: the mean t_rel on the validation world (seed 2030, sequences 03-07 and 10).
Prints one table with each bar and writes benchmarks/results/ship_check_<label>.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
AVO_XAI = str(Path(sys.executable).with_name("avo-xai"))
KITTI_MINI = [ROOT.parent / "shared" / "data" / "kitti_mini", ROOT / "tests" / "data" / "kitti_mini"]
VAL_SEQS = "03,04,05,06,07,10"
# the bars of issue 35: (model, key) -> (limit, "max" or "min")
BARS = {
    "static_m": 0.05, "black_m": 0.10,
    "t_rel_07": {"avo": 8.5, "deepvo": 17.0}, "t_rel_07_mirrored": {"avo": 9.5, "deepvo": 17.0},
    "t_rel_07_gap": 3.0, "t_rel_07_edited": 7.8, "val_mean": {"avo": 7.43, "deepvo": 6.09},
}


def _run(args: list[str]) -> None:
    print("$", " ".join(args), flush=True)
    subprocess.run(args, check=True)


def looks(models: dict[str, str]) -> dict:
    from avo_xai.data.builtin import ensure_builtin
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context
    from avo_xai.models.vonet import zoo
    from avo_xai.trust.input_dependence import probe_frames, summarise

    mini = next(p for p in KITTI_MINI if (p / "sequences" / "06").is_dir())
    n_mini = len(list((mini / "sequences" / "06" / "image_0").glob("*.png")))
    kitti_frames = [f for f in (10, 20, 30, 40) if f < n_mini] or [5, 10, 15]
    places = {"KITTI 06": (KittiOdometry(mini).sequence("06"), kitti_frames),
              "built-in 07": (KittiOdometry(ensure_builtin(["07"], progress=False)).sequence("07"),
                              list(range(100, 141, 10)))}
    out = {}
    for name, path in models.items():
        model, _ = zoo.load(path)
        for where, (sequence, frames) in places.items():
            stack = FrameStack.load(sequence, range(frames[-1] + 1), tuple(model.input_size), progress=False)
            s = summarise(probe_frames(model, stack, run_context(model, stack), frames))
            out[(name, where)] = {"frames": frames, "real_m": s["real_trans_m"], "static_m": s["static_trans_m"],
                                  "black_m": s["black_trans_m"], "reversed_tz_ratio": s["reversed_tz_ratio"]}
    return out


def evaluate(models: dict[str, str], work: Path) -> dict:
    out_dir = work / "evaluate07"
    _run([AVO_XAI, "evaluate", "--seq", "07", "--mirror", "--models", ",".join(models.values()), "--out", str(out_dir)])
    return _trel(out_dir, models)


def _trel(folder: Path, models: dict[str, str]) -> dict:
    records = json.loads((folder / "metrics.json").read_text())
    by_path = {_display(p): n for n, p in models.items()}
    return {(by_path.get(r["model"], r["model"]), r["seq"]): r["t_rel_percent"] for r in records}


def _display(path: str) -> str:
    import torch

    arch = torch.load(path, map_location="cpu", weights_only=False)["arch"]
    return f"{arch}:{Path(path).stem}"


def edited(models: dict[str, str], work: Path) -> dict:
    out_dir = work / "edited07"
    _run([AVO_XAI, "counterfactual", "--seq", "07", "--frames", "all", "--edit", "remove-moving", "--context",
          "edited", "--models", ",".join(models.values()), "--out", str(out_dir)])
    table = pd.read_csv(out_dir / "trajectory_errors.csv")
    by_path = {_display(p): n for n, p in models.items()}
    return {(by_path.get(r.model, r.model), r.run): r.t_rel_percent for r in table.itertuples()}


def val(models: dict[str, str], work: Path) -> dict:
    world = work / "val2030"
    if not (world / "sequences" / "10").is_dir():
        _run([AVO_XAI, "synth", "--out", str(world), "--seqs", "03-07,10", "--seed", "2030"])
    out_dir = work / "val2030-eval"
    _run([AVO_XAI, "evaluate", "--kitti-root", str(world), "--seq", VAL_SEQS, "--models", ",".join(models.values()),
          "--out", str(out_dir)])
    return _trel(out_dir, models)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--avo", required=True)
    ap.add_argument("--deepvo", required=True)
    ap.add_argument("--label", required=True)
    ap.add_argument("--stages", default="looks,evaluate,edited,val")
    ap.add_argument("--work", default="/tmp/ship_check")
    a = ap.parse_args()
    models = {"avo": str(Path(a.avo).resolve()), "deepvo": str(Path(a.deepvo).resolve())}
    work = Path(a.work) / a.label
    work.mkdir(parents=True, exist_ok=True)
    result_file = ROOT / "benchmarks" / "results" / f"ship_check_{a.label}.json"
    rows = {name: {"checkpoint": path} for name, path in models.items()}
    if result_file.exists():
        rows.update(json.loads(result_file.read_text())["models"])
    stages = a.stages.split(",")
    if "looks" in stages:
        for (name, where), m in looks(models).items():
            rows[name][f"looks {where}"] = m
    if "evaluate" in stages:
        trel = evaluate(models, work)
        for name in models:
            rows[name]["t_rel_07"], rows[name]["t_rel_07_mirrored"] = trel[(name, "07")], trel[(name, "07-mirrored")]
    if "edited" in stages:
        trel = edited(models, work)
        for name in models:
            rows[name]["t_rel_07_original_world"] = trel[(name, "original")]
            rows[name]["t_rel_07_edited"] = trel[(name, "edited")]
    if "val" in stages:
        trel = val(models, work)
        for name in models:
            per_seq = {s: trel[(name, s)] for s in VAL_SEQS.split(",")}
            rows[name]["val"] = per_seq
            rows[name]["val_mean"] = sum(per_seq.values()) / len(per_seq)
    verdicts = []
    for name, r in rows.items():
        for key, m in r.items():
            if key.startswith("looks "):
                verdicts.append((name, f"{key}: static m", m["static_m"], BARS["static_m"], m["static_m"] <= BARS["static_m"]))
                verdicts.append((name, f"{key}: black m", m["black_m"], BARS["black_m"], m["black_m"] <= BARS["black_m"]))
                verdicts.append((name, f"{key}: reversed tz ratio", m["reversed_tz_ratio"], "-1 +- 25 %",
                                 abs(m["reversed_tz_ratio"] + 1) <= 0.25))
        for key in ("t_rel_07", "t_rel_07_mirrored", "t_rel_07_edited", "val_mean"):
            if key in r:
                bar = BARS[key][name] if isinstance(BARS[key], dict) else BARS[key]
                verdicts.append((name, key, r[key], bar, r[key] <= bar))
        if "t_rel_07" in r and "t_rel_07_mirrored" in r:
            gap = abs(r["t_rel_07"] - r["t_rel_07_mirrored"])
            verdicts.append((name, "|07 - 07 mirrored|", gap, BARS["t_rel_07_gap"], gap <= BARS["t_rel_07_gap"]))
    table = pd.DataFrame(verdicts, columns=["model", "measure", "value", "bar", "meets"])
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    result_file.write_text(json.dumps({"label": a.label, "models": rows, "verdicts": table.to_dict("records")},
                                      indent=1, default=str) + "\n")
    print("wrote", result_file)


if __name__ == "__main__":
    main()

"""Evaluate VO models over sequences: trajectories, the KITTI metric per model and sequence,
a Table-1-style comparison, and a zero-motion baseline beside the models."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from avo_xai.data.kitti import KittiOdometry
from avo_xai.evaluation.metrics import OdometryMetrics, evaluate_odometry
from avo_xai.geometry import mirror_poses
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.predict import SequencePrediction, predict_sequence
from avo_xai.models.protocol import VOModel

ZERO_MOTION = "zero-motion"
#: The per-(model, sequence) numbers of a record: None throughout where there is no ground truth.
METRIC_COLUMNS = ("t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m", "ate_rmse_m", "rpe_trans_m",
                  "rpe_rot_deg")
MIRRORED = "-mirrored"  # suffix of a mirror-image sequence's id


def mirrored_id(seq: str) -> str:
    return f"{seq}{MIRRORED}"


@dataclass
class EvaluationRecord:
    model: str
    seq: str
    metrics: OdometryMetrics | None
    note: str = ""

    def to_dict(self) -> dict:
        base = {"model": self.model, "seq": self.seq, "note": self.note or None}
        if self.metrics is None:  # no ground truth: every metric column, empty
            return base | dict.fromkeys(METRIC_COLUMNS)
        return base | self.metrics.to_dict()


@dataclass
class EvaluationResult:
    """Predictions and metrics for every (model, sequence)."""

    records: list[EvaluationRecord]
    predictions: dict[tuple[str, str], SequencePrediction]
    ground_truth: dict[str, np.ndarray | None]
    checkpoints: dict[str, object] = field(default_factory=dict)
    backend: str = "torch"

    def table(self, metric: str = "t_rel_percent") -> pd.DataFrame:
        """Sequences x models of one metric (NaN where a sequence has no ground truth)."""
        df = pd.DataFrame([r.to_dict() for r in self.records])
        df[metric] = pd.to_numeric(df[metric])  # None -> NaN, also where no record has a value
        return df.pivot(index="seq", columns="model", values=metric)

    def table1(self) -> pd.DataFrame:
        """The paper's Table 1 layout: 't_rel / r_rel' per sequence and model, plus the mean."""
        t = self.table("t_rel_percent")
        r = self.table("r_rel_deg_per_100m")
        cells = t.copy().astype(object)
        for c in t.columns:
            cells[c] = [f"{a:.2f} / {b:.3f}" if pd.notna(a) else "n/a" for a, b in zip(t[c], r[c])]
        def mean_row(rows) -> dict:
            tt, rr = t.loc[rows], r.loc[rows]
            return {c: (f"{tt[c].mean():.2f} / {rr[c].mean():.3f}" if tt[c].notna().any() else "n/a")
                    for c in t.columns}

        flipped = [s for s in t.index if str(s).endswith(MIRRORED)]
        if flipped:  # each drive's mean apart, then both together
            cells.loc["mean (as recorded)"] = mean_row([s for s in t.index if s not in flipped])
            cells.loc["mean (mirrored)"] = mean_row(flipped)
        cells.loc["mean"] = mean_row(list(t.index))
        cells.index.name = "seq"
        return cells

    def metrics_of(self, model: str, seq: str) -> OdometryMetrics | None:
        for r in self.records:
            if r.model == model and r.seq == seq:
                return r.metrics
        return None


def evaluate_models(models: dict[str, tuple[VOModel, object]], root: Path, seqs: list[str],
                    backend: str = "torch", onnx_paths: dict[str, Path] | None = None,
                    camera: str | None = None, zero_motion: bool = True, progress: bool = True,
                    mirror: bool = False) -> EvaluationResult:
    """Run every model over every sequence (from the first ground-truth pose when there is one).

    ``mirror``: also run each sequence with ground truth mirrored left-right (frames and poses,
    :func:`~avo_xai.geometry.mirror_poses`), recorded as ``<seq>-mirrored``: a second test drive
    of the same difficulty, which shows how much one sequence's t_rel owes to chance."""
    dataset = KittiOdometry(root)
    records, preds, gts = [], {}, {}
    for seq in seqs:
        sequence = dataset.sequence(seq, camera=camera)
        gt = sequence.poses if sequence.has_ground_truth else None
        views = [(seq, gt, False)] + ([(mirrored_id(seq), mirror_poses(gt), True)] if mirror and gt is not None
                                      else [])
        frames = range(sequence.n_frames)
        stacks: dict[tuple[tuple[int, int], bool], FrameStack] = {}  # (input size, mirrored)
        for seq_id, truth, flipped in views:
            gts[seq_id] = truth
            for name, (model, ckpt) in models.items():
                size = tuple(ckpt.input_size)
                if (size, False) not in stacks:
                    stacks[(size, False)] = FrameStack.load(sequence, frames, size, progress)
                if flipped and (size, True) not in stacks:
                    stacks[(size, True)] = stacks[(size, False)].mirrored()
                stack = stacks[(size, flipped)]
                pred = predict_sequence(model, stack, backend=backend, onnx_path=(onnx_paths or {}).get(name),
                                        start_pose=truth[0] if truth is not None else None, progress=progress)
                preds[(name, seq_id)] = pred = replace(pred, seq=seq_id)
                records.append(_record(name, seq_id, truth, pred.poses, sequence.ground_truth_note))
            if zero_motion and truth is not None:
                still = np.repeat(truth[:1], len(truth), axis=0)
                records.append(_record(ZERO_MOTION, seq_id, truth, still, ""))
    return EvaluationResult(records=records, predictions=preds, ground_truth=gts,
                            checkpoints={n: c for n, (_, c) in models.items()}, backend=backend)


def _record(model: str, seq: str, gt, est, note: str) -> EvaluationRecord:
    if gt is None:  # the trajectory is still written; metrics need ground truth
        return EvaluationRecord(model, seq, None, note=f"{note}; trajectory written, no metrics")
    m = evaluate_odometry(gt, est)
    return EvaluationRecord(model, seq, m, note=m.note or "")


def stamp_metrics(checkpoint: Path, source, seqs: list[str], progress: bool = False) -> dict[str, dict]:
    """Evaluate a checkpoint on ``seqs`` and record the metrics in its provenance (the zoo shows
    them). Returns {seq: metrics}."""
    from avo_xai.models.vonet.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(checkpoint)
    model = ckpt.build_model()
    result = evaluate_models({"model": (model, ckpt)}, source.root, seqs, progress=progress)
    metrics = {}
    for r in result.records:
        if r.model == "model" and r.metrics is not None:
            d = r.metrics.to_dict()
            metrics[r.seq] = {k: d[k] for k in ("t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m",
                                                "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg")}
    zero = {r.seq: round(r.metrics.t_rel_percent, 2) for r in result.records
            if r.model == ZERO_MOTION and r.metrics is not None and r.metrics.t_rel_percent is not None}
    prov = dict(ckpt.provenance) | {"metrics": metrics, "metrics_data": source.label,
                                    "zero_motion_t_rel_percent": zero}
    save_checkpoint(checkpoint, model, ckpt.target_mean, ckpt.target_cov, prov)
    return metrics

"""Frame-to-frame loss traces (the paper's loss analysis): per model and frame, the loss with the
checkpoint's covariance and the translation and rotation errors of the increment, beside the
share of the image covered by moving objects."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from avo_xai.analyses.intervals import FrameStatistic, frame_differences, mean, model_intervals, std
from avo_xai.data.kitti import KittiSequence
from avo_xai.errors import AvoXaiError
from avo_xai.geometry import se3_exp, se3_inverse, targets_from_poses
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.runner import predict_sequence
from avo_xai.models.checkpoint import Checkpoint
from avo_xai.models.vonet import VONet
from avo_xai.training.loss import PaperLoss


@dataclass
class LossTrace:
    """``table``: model, frame, loss, t_err (m), r_err (deg); ``moving_area`` per frame."""

    seq: str
    frames: range
    table: pd.DataFrame
    moving_area: pd.Series | None
    moving_origin: str = ""
    backend: str = "torch"
    checkpoints: dict[str, Checkpoint] = field(default_factory=dict)

    def fluctuation(self, **bootstrap) -> pd.DataFrame:
        """Per model: mean and std of the loss, its largest frame-to-frame jump, mean errors and
        the share of the loss on each axis; ``<statistic>_ci_low``/``_ci_high`` are block-bootstrap
        intervals over frames of the statistics in :data:`FLUCTUATION` (``bootstrap``: arguments
        of :func:`~avo_xai.analyses.intervals.block_bootstrap`). The largest jump has none: the
        bootstrap does not hold for a maximum."""
        ci = model_intervals(self.table, FLUCTUATION, **bootstrap).set_index(["model", "statistic"])
        rows = []
        for model, g in self.table.groupby("model", sort=False):
            loss = g["loss"].to_numpy()
            rows.append({"model": model, "mean_loss": float(loss.mean()), "std_loss": float(loss.std()),
                         "max_jump": float(np.abs(np.diff(loss)).max()) if len(loss) > 1 else 0.0,
                         "mean_t_err_m": float(g["t_err"].mean()), "mean_r_err_deg": float(g["r_err"].mean()),
                         **{f"share_{axis}": float(g[f"loss_{axis}"].sum() / loss.sum()) if loss.sum() else 0.0
                            for axis in AXES},
                         **{f"{name}_{bound}": ci.loc[(model, name), bound]
                            for name in FLUCTUATION for bound in ("ci_low", "ci_high")}})
        return pd.DataFrame(rows)

    def fluctuation_differences(self, **bootstrap) -> pd.DataFrame:
        """Paired differences (model_a minus model_b, the same frame blocks for both) of the
        :data:`FLUCTUATION` statistics between every pair of models; the columns of
        :data:`~avo_xai.analyses.intervals.DIFFERENCE_COLUMNS`."""
        return frame_differences(self.table, FLUCTUATION, **bootstrap)

    def _repr_html_(self) -> str:
        return f"<b>LossTrace</b> sequence {self.seq} frames {self.frames.start}:{self.frames.stop}" + \
            self.fluctuation().to_html(index=False, float_format=lambda v: f"{v:.4g}")


#: the axes of xi, translation first; ``loss_<axis>`` columns split the loss among them
AXES = ("x", "y", "z", "rx", "ry", "rz")

#: the fluctuation statistics that get intervals and paired differences, over loss.csv's columns
FLUCTUATION = {"mean_loss": FrameStatistic(("loss",), mean), "std_loss": FrameStatistic(("loss",), std),
               "mean_t_err_m": FrameStatistic(("t_err",), mean),
               "mean_r_err_deg": FrameStatistic(("r_err",), mean)}


def per_frame_errors(xi: np.ndarray, T_star: np.ndarray, target_cov: np.ndarray) -> pd.DataFrame:
    """Loss, translation error (m), rotation error (deg) of increments xi against T*, and the
    loss's share on each axis (``loss_x`` ... ``loss_rz``, summing to ``loss``)."""
    xi_t = torch.as_tensor(xi, dtype=torch.float64)
    T = torch.as_tensor(T_star, dtype=torch.float64)
    criterion = PaperLoss(target_cov).double()
    loss = criterion(xi_t, T).numpy()
    shares = criterion.per_axis(xi_t, T).numpy()
    E = se3_inverse(T) @ se3_exp(xi_t)
    t_err = E[:, :3, 3].norm(dim=-1).numpy()
    cos = ((E[:, 0, 0] + E[:, 1, 1] + E[:, 2, 2] - 1) / 2).clamp(-1, 1)
    r_err = np.degrees(torch.arccos(cos).numpy())
    return pd.DataFrame({"loss": loss, "t_err": t_err, "r_err": r_err,
                         **{f"loss_{axis}": shares[:, k] for k, axis in enumerate(AXES)}})


def run_loss_trace(models: dict[str, tuple[VONet, Checkpoint]], sequence: KittiSequence, frames: range,
                   backend: str = "torch", onnx_paths: dict[str, Path] | None = None, segmentation=None,
                   progress: bool = True) -> LossTrace:
    """Run each model from frame 0 (its recurrent state as in the full sequence) up to the range."""
    if not sequence.has_ground_truth:
        raise AvoXaiError(f"the loss trace needs ground truth: {sequence.ground_truth_note}")
    rel = sequence.relative_poses()
    rows = []
    stacks: dict[tuple[int, int], FrameStack] = {}
    for name, (model, ckpt) in models.items():
        size = tuple(ckpt.input_size)
        if size not in stacks:
            stacks[size] = FrameStack.load(sequence, range(frames.stop), size, progress)
        pred = predict_sequence(model, stacks[size], backend=backend, onnx_path=(onnx_paths or {}).get(name),
                                progress=progress)
        idx = np.array([t for t in frames]) - 1  # xi[k] joins frames k and k+1
        cov = ckpt.target_cov
        if cov is None:  # a model from elsewhere: whiten by this sequence's own motion statistics
            cov = np.cov(targets_from_poses(sequence.poses), rowvar=False) + 1e-12 * np.eye(6)
        df = per_frame_errors(pred.xi[idx], rel[idx], cov)
        df.insert(0, "frame", list(frames))
        df.insert(0, "model", name)
        rows.append(df)
    moving = None
    if segmentation is not None:
        size = sequence.image_size
        moving = pd.Series({t: float(segmentation.moving(t, size).mean()) for t in frames}, name="moving_area")
    return LossTrace(seq=sequence.seq, frames=frames, table=pd.concat(rows, ignore_index=True),
                     moving_area=moving, moving_origin=segmentation.moving_origin if segmentation else "",
                     backend=backend, checkpoints={n: c for n, (_, c) in models.items()})


def write_loss_trace(trace: LossTrace, out, source) -> Path:
    """loss.csv, moving_area.csv, fluctuation.csv, fluctuation_differences.csv, loss_trace.png, manifest
    and report."""
    from avo_xai._fs import atomic_dir
    from avo_xai.report.html import figure_to_png, render_report
    from avo_xai.report.sections import figures, sections
    from avo_xai.results import build_manifest, checkpoint_record, write_manifest

    with atomic_dir(out) as tmp:
        trace.table.to_csv(tmp / "loss.csv", index=False)
        if trace.moving_area is not None:
            trace.moving_area.rename_axis("frame").reset_index().to_csv(tmp / "moving_area.csv", index=False)
        trace.fluctuation().to_csv(tmp / "fluctuation.csv", index=False)
        trace.fluctuation_differences().to_csv(tmp / "fluctuation_differences.csv", index=False)
        params = {"seq": trace.seq, "frames": f"{trace.frames.start}:{trace.frames.stop}", "backend": trace.backend}
        write_manifest(tmp, build_manifest(
            "loss", params, checkpoints={n: checkpoint_record(c) for n, c in trace.checkpoints.items()},
            data={"source": source.label, "root": str(source.root)},
            extra={"moving_origin": trace.moving_origin, "models": list(trace.checkpoints)}))
        for name, fig in figures(tmp):
            (tmp / f"{name}.png").write_bytes(figure_to_png(fig, dpi=150))
        render_report(tmp / "report.html", f"Loss trace: sequence {trace.seq}", sections(tmp), subtitle=source.label)
    return Path(out)

"""Frame-to-frame loss traces (the paper's loss analysis): per model and frame, the loss with the
checkpoint's covariance and the translation and rotation errors of the increment, beside the
share of the image covered by moving objects."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from avo_xai.stats.bootstrap import FrameStatistic, frame_differences, mean, model_intervals, std
from avo_xai.data.kitti import KittiSequence
from avo_xai.errors import AvoXaiError
from avo_xai.geometry import se3_exp, se3_inverse, targets_from_poses
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.predict import predict_sequence
from avo_xai.models.protocol import VOModel
from avo_xai.report.folder import Layout, ResultFolder
from avo_xai.report.html import Section, table
from avo_xai.report.writer import ResultWriter
from avo_xai.results import ResultKind, register_kind
from avo_xai.viz.plots import loss_figure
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
    checkpoints: dict[str, object] = field(default_factory=dict)

    def fluctuation(self, **bootstrap) -> pd.DataFrame:
        """Per model: mean and std of the loss, its largest frame-to-frame jump, mean errors and
        the share of the loss on each axis; ``<statistic>_ci_low``/``_ci_high`` are block-bootstrap
        intervals over frames of the statistics in :data:`FLUCTUATION` (``bootstrap``: arguments
        of :func:`~avo_xai.stats.bootstrap.block_bootstrap`). The largest jump has none: the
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
                            for name in FLUCTUATION for bound in ("ci_low", "ci_high")},
                         "note": next((n for n in ci.loc[model, "note"] if n), "")})
        return pd.DataFrame(rows)

    def fluctuation_differences(self, **bootstrap) -> pd.DataFrame:
        """Paired differences (model_a minus model_b, the same frame blocks for both) of the
        :data:`FLUCTUATION` statistics between every pair of models; the columns of
        :data:`~avo_xai.stats.bootstrap.DIFFERENCE_COLUMNS`."""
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


def run_loss_trace(models: dict[str, tuple[VOModel, object]], sequence: KittiSequence, frames: range,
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


# -- the result folder ------------------------------------------------------------------------------
def report_figures(folder: ResultFolder) -> list[tuple[str, object]]:
    """The loss trace with the moving-object area, drawn from the folder's tables."""
    seq = folder.parameters("seq")["seq"]
    mv = folder.csv("moving_area.csv", required=False)
    series = mv.set_index("frame")["moving_area"] if mv is not None else None
    return [("loss_trace", loss_figure(folder.csv("loss.csv"), series, title=f"sequence {seq}"))]


def report_sections(folder: ResultFolder, layout: Layout) -> list[Section]:
    """The report sections of a loss result folder, from its files alone."""
    from avo_xai.report.frame_viewer import per_frame_table

    compact = layout.compact
    p = folder.parameters("seq", "frames")
    return [
        Section(f"Loss trace: sequence {p['seq']}, frames {p['frames']}", text=[
            "The paper's frame-to-frame loss 1/2 g^T Sigma^-1 g (each checkpoint's training covariance) per "
            f"model; shaded: the share of the image covered by {folder.manifest.get('moving_origin', 'moving objects')}. "
            "The share_ columns split the loss among the axes x y z rx ry rz (translation first).",
            *folder.interval_text("fluctuation_differences.csv")],
            figures=folder.figure_sections(), tables=[table(folder.csv("fluctuation.csv"), "fluctuation per model",
                                                            index=False)]),
        *([] if compact else [Section("Per-frame values", tables=[per_frame_table(folder.csv("loss.csv"), "loss.csv",
                                                                                  viewer=False)])]),
        folder.provenance(),
    ]


_DIFFERENCES = (("model_a", "model_b", "statistic", "difference", "ci_low", "ci_high"), ("difference", "ci_low", "ci_high"))
KIND = register_kind(ResultKind(
    name="loss", sections=report_sections, figures=report_figures,
    tables={"loss.csv": (("model", "frame", "loss"), ("frame", "loss")),
            "moving_area.csv": (("frame", "moving_area"), ("frame", "moving_area")),
            "fluctuation.csv": (("model",), ()), "fluctuation_differences.csv": _DIFFERENCES},
    title=lambda m: f"Loss trace: sequence {m['parameters']['seq']}"))


def write_loss_trace(trace: LossTrace, out, source) -> Path:
    """loss.csv, moving_area.csv, fluctuation.csv, fluctuation_differences.csv, loss_trace.png, manifest
    and report."""
    params = {"seq": trace.seq, "frames": f"{trace.frames.start}:{trace.frames.stop}", "backend": trace.backend}
    with ResultWriter(KIND, out, params, checkpoints=trace.checkpoints,
                      data={"source": source.label, "root": str(source.root)}, subtitle=source.label) as w:
        w.table("loss.csv", trace.table)
        if trace.moving_area is not None:
            w.table("moving_area.csv", trace.moving_area.rename_axis("frame").reset_index())
        w.table("fluctuation.csv", trace.fluctuation())
        w.table("fluctuation_differences.csv", trace.fluctuation_differences())
        w.extra(moving_origin=trace.moving_origin, models=list(trace.checkpoints))
    return Path(out)

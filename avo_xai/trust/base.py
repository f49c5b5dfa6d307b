"""What every trust check shares: the context it runs on, what it returns, and the registry.

A check (as a Quantus metric) is one subclass of :class:`TrustCheck` that declares its name and
files and implements :meth:`~TrustCheck.run` for one model; the base does the rest. ``run``
gets a :class:`TrustContext` (the model, its frames, recurrent context, attributions of every
method, the explained function of each frame) and returns a :class:`CheckOutput`: rows for the
long ``trust.csv`` (model, method, check, metric, stage, value) and per-frame tables. Once every
model has run, :meth:`~TrustCheck.combine` may add what needs all of them (intervals, paired
model differences); :meth:`~TrustCheck.figures` and :meth:`~TrustCheck.sections` read the
check's files back for the report, so that ``avo-xai report --from`` rebuilds them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
import torch

from avo_xai.attribution.baselines import baseline_images
from avo_xai.attribution.engine import AttributionSettings
from avo_xai.attribution.explained import ExplainedFunction
from avo_xai.attribution.methods import method_name
from avo_xai.attribution.result import AttributionResult
from avo_xai.attribution.targets import resolve_target
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import RecurrentContext
from avo_xai.models.protocol import device_of, state_to

TRUST_COLUMNS = ["model", "method", "check", "metric", "stage", "value"]


@dataclass(frozen=True)
class TrustSettings:
    """What the trust checks run. Frames for the costly checks (the randomisation cascade, ROAD,
    infidelity) are every ``*_every``-th frame of the range; the rest run on every frame.
    ``lags``: the frames of memory by frame (0: off); ``checks``: the names of the checks to
    run (None: every registered one)."""

    methods: tuple = ("ig", "saliency", "input_x_gradient")
    sanity: bool = True
    sanity_frames: int = 5  # evenly spaced over the range
    sanity_steps: int = 16  # IG steps of the randomised models (maps agree with 50 to about 0.01)
    faithfulness: bool = True
    patch: int = 16
    curve_steps: int = 20
    n_random: int = 5
    road_every: int = 5
    infidelity_every: int = 5
    memory: bool = True
    memory_state_baseline: str = "zero"
    input_dependence: bool = True
    lags: int = 0
    seed: int = 0
    checks: tuple | None = None
    onnx_curves: bool = True  # faithfulness curves on onnxruntime where the model exports its step
    agreement_objects: int = 5  # objects removed alone per pair by the agreement check (0: off)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["methods"] = [method_name(m) for m in self.methods]
        d["checks"] = None if self.checks is None else list(self.checks)
        # the lag profile starts its older state where the memory check does (None: no lags run)
        d["lags_state_baseline"] = self.memory_state_baseline if self.lags else None
        return d


def rows(model: str, method: str, check: str, metric: str, stage, value) -> pd.DataFrame:
    """One row of the long ``trust.csv`` layout."""
    return pd.DataFrame([{"model": model, "method": method, "check": check, "metric": metric, "stage": stage,
                          "value": value}], columns=TRUST_COLUMNS)


@dataclass
class CheckOutput:
    """What a check found for one model: rows of ``trust.csv``, per-frame tables (file name ->
    table; the tables of all models are concatenated into one file) and arrays (NPZ file name ->
    named arrays, merged over models)."""

    rows: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=TRUST_COLUMNS))
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    arrays: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # NPZ file -> named arrays


@dataclass
class TrustContext:
    """One model's view of a trust run: its frames (a stack from frame 0 at its input size), its
    recurrent context, the attributions of every method, the settings, and helpers for the
    explained function, the images and the baselines of a frame."""

    name: str
    model: object
    card: object
    stack: FrameStack
    frames: range
    settings: AttributionSettings
    trust: TrustSettings
    context: RecurrentContext
    attributions: dict[str, AttributionResult] = field(default_factory=dict)
    T_star: dict[int, torch.Tensor] | None = None
    labels: object = None
    cache: object = None
    progress: bool = False
    _onnx: dict = field(default_factory=dict, repr=False)  # the onnxruntime session of pair_forward

    @property
    def device(self) -> torch.device:
        return device_of(self.model)

    def function(self, t: int, target=None) -> ExplainedFunction:
        """The explained function of frame t (the state before t held), on the model's device."""
        reference = self.context.reference_before(t)
        t_star = None if self.T_star is None else self.T_star[t]
        return ExplainedFunction(self.model, resolve_target(target or self.settings.target,
                                                            getattr(self.card, "target_cov", None)),
                                 state=state_to(self.context.state_before(t), self.device),
                                 reference=None if reference is None else reference.to(self.device),
                                 t_star=None if t_star is None else t_star.to(self.device))

    def pair_forward(self, t: int):
        """``(prev, cur) -> F`` of frame t without gradients, for the many perturbed pairs of the
        faithfulness curves: on onnxruntime where the model exports its step and runs on the CPU
        (faster than torch eager; the same F to about 1e-7), else :meth:`function`."""
        if self.device.type == "cpu" and self.trust.onnx_curves:
            if "session" not in self._onnx:
                from avo_xai.inference.onnx_forward import onnx_pair_session

                self._onnx["session"] = onnx_pair_session(self.model, self.card)
            session = self._onnx["session"]
            if session is not None:
                from avo_xai.inference.onnx_forward import OnnxPairFunction

                f = self.function(t)
                return OnnxPairFunction(session, self.model, f.target, f.state, f.reference, f.t_star)
        return self.function(t)

    def images(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames t-1 and t, (1, 3, H, W) each, in [0, 1]."""
        k = t - self.stack.frames.start
        images = self.stack.images(k - 1, k + 1)
        return images[0:1], images[1:2]

    def baselines(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        return baseline_images(self.settings.baseline, self.stack, t, self.settings.seed)

    def spaced(self, n: int) -> range:
        """About ``n`` evenly spaced frames of the range, as a range (the engine takes ranges)."""
        step = max(1, len(self.frames) // max(n, 1))
        return range(self.frames.start, self.frames.stop, step)[:n]


class TrustCheck:
    """One trust check. Subclasses set ``name`` (the ``check`` column of ``trust.csv``),
    ``title`` and ``files`` (the per-frame tables it writes) and implement :meth:`run`."""

    name: str = ""
    title: str = ""
    files: tuple[str, ...] = ()

    def enabled(self, trust: TrustSettings) -> bool:
        """Whether the settings ask for this check (besides ``trust.checks``)."""
        return True

    def run(self, ctx: TrustContext) -> CheckOutput:
        raise NotImplementedError

    def combine(self, tables: Mapping[str, pd.DataFrame], trust: TrustSettings) -> dict[str, pd.DataFrame]:
        """Tables that need every model (intervals, model differences), from the merged ones."""
        return {}

    def figures(self, folder) -> list[tuple[str, object]]:
        """(name, matplotlib figure) pairs drawn from the check's files in a result folder."""
        return []

    def sections(self, folder) -> list:
        """The report sections of the check, from its files in a result folder."""
        return []


_CHECKS: dict[str, TrustCheck] = {}


def register_check(check: TrustCheck) -> TrustCheck:
    """Add (or replace, by name) a check; the order of registration is the order of the report."""
    _CHECKS[check.name] = check
    return check


def registered_checks() -> list[TrustCheck]:
    return list(_CHECKS.values())


def active_checks(trust: TrustSettings) -> list[TrustCheck]:
    """The registered checks these settings run."""
    chosen = [c for c in _CHECKS.values() if c.enabled(trust)]
    if trust.checks is not None:
        unknown = sorted(set(trust.checks) - set(_CHECKS))
        if unknown:
            from avo_xai.errors import AvoXaiError

            raise AvoXaiError(f"unknown trust check {', '.join(unknown)}; choose from {', '.join(_CHECKS)}")
        chosen = [c for c in chosen if c.name in trust.checks]
    return chosen

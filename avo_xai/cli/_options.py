"""Options that several commands share, declared once. Their choices come from
:mod:`avo_xai.cli._choices`, so that ``--help`` does not import torch."""

from __future__ import annotations

import click

from avo_xai.cli._choices import BASELINE_NAMES, METHOD_NAMES, TARGET_NAMES

#: :data:`avo_xai.attribution.engine.TOLERANCE_SAFETY_BOUND`, here without importing torch (a test
#: keeps the two equal)
TOLERANCE_SAFETY_BOUND = 4.0
_SAFETY_KEY = "avo_xai.tolerance_safety"
_RULE_KEY = "avo_xai.rule"
#: :data:`avo_xai.attribution.quadrature.RULES` and auto, without importing torch (a test keeps them equal)
RULE_NAMES = ("auto", "gausslegendre", "nested", "fitted")


def _baseline(ctx, param, value):
    from avo_xai.attribution.baselines import parse_baseline
    from avo_xai.errors import AvoXaiError

    try:
        parse_baseline(value)
    except AvoXaiError as err:
        raise click.BadParameter(str(err)) from None
    return value.strip()


def _finite(ctx, param, value):
    if value is not None and value != value:  # NaN passes click's range check
        raise click.BadParameter("nan is not a number; give a relative error between 0 and 1, e.g. 0.01")
    return value


def _keep_safety(ctx, param, value):
    if value != value:  # NaN passes click's range check
        raise click.BadParameter("nan is not a number; give a factor of at least 1, e.g. 3")
    ctx.meta[_SAFETY_KEY] = value  # ig_settings reads it: the commands' signatures stay as they are
    return value


def _keep_rule(ctx, param, value):
    ctx.meta[_RULE_KEY] = value  # ig_settings reads it, as --tolerance-safety
    return value


def _given(ctx, name: str) -> bool:
    """Whether option ``name`` was on the command line (not its default)."""
    source = ctx.get_parameter_source(name) if ctx is not None else None
    return source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")


def ig_settings(target, baseline, steps: int, tolerance: float | None, max_steps: int, **extra):
    """The :class:`~avo_xai.attribution.engine.AttributionSettings` of the running command's
    :func:`ig_options` (with ``--tolerance-safety``), checked for what was given on the command line:
    ``--max-steps`` below ``--steps`` is an error only where both were given and ``--steps`` is
    the count that runs, never for defaults or for a ``--steps`` that ``--tolerance`` does not use."""
    from avo_xai.attribution.engine import AttributionSettings
    from avo_xai.errors import AvoXaiError

    ctx = click.get_current_context(silent=True)
    safety = ctx.meta.get(_SAFETY_KEY, 1.0) if ctx is not None else 1.0
    rule = ctx.meta.get(_RULE_KEY, "auto") if ctx is not None else "auto"
    if "rule" not in extra:
        extra["rule"] = rule
    if tolerance is None and max_steps < steps and _given(ctx, "max_steps") and _given(ctx, "steps"):
        raise AvoXaiError(f"--max-steps {max_steps} is below --steps {steps}, and without --tolerance only --steps "
                          "counts; drop --max-steps, or pass --tolerance T to refine up to it")
    if tolerance is None and _given(ctx, "tolerance_safety") and safety != 1.0:
        raise AvoXaiError(f"--tolerance-safety {safety:g} multiplies the error estimate of --tolerance, and no "
                          "--tolerance was given; pass --tolerance T or drop --tolerance-safety")
    return AttributionSettings(target=target, baseline=baseline, steps=steps, tolerance=tolerance,
                               max_steps=max_steps, tolerance_safety=safety, **extra)


def method_option(fn):
    """``--method``: the attribution method (saliency, consistency)."""
    return click.option("--method", type=click.Choice(list(METHOD_NAMES)), default="ig", show_default=True,
                        help="Attribution method (captum): ig, gradients, SmoothGrad/VarGrad over IG, "
                             "GradientShap, occlusion, segment ablation, Grad-CAM, or AVO's attention.")(fn)


def ig_options(fn):
    """Options shared by every command that attributes (saliency, consistency, trust)."""
    for opt in reversed([
        click.option("--target", type=click.Choice(TARGET_NAMES), default="trans_norm", show_default=True,
                     help="What IG explains: an se(3) component, a norm, or the frame loss."),
        click.option("--baseline", default="black", show_default=True, callback=_baseline,
                     help=f"{', '.join(BASELINE_NAMES)} (the previous frame twice: no motion visible), or frame-K "
                          "(frame t-K twice)."),
        click.option("--steps", type=click.IntRange(2, 4096), default=50, show_default=True,
                     help="Integration steps (Gauss-Legendre); not used with --tolerance."),
        click.option("--tolerance", type=click.FloatRange(0, 1), default=None, callback=_finite,
                     help="Integrate until the ESTIMATED relative error of the maps (times --tolerance-safety) is "
                          "at most this, or --max-steps is reached: by default with the model's fitted placement "
                          "(fitted once per model on a few frames, then refined where each frame needs it; "
                          "--rule nested: the nested midpoint rule, 4, 12, 36, ... points, estimate "
                          "|I_k - I_(k-1)| / sqrt(10)). An estimate, not a bound: the true error can be larger "
                          "(see --tolerance-safety)."),
        click.option("--tolerance-safety", type=click.FloatRange(1, 1000), default=1.0, show_default=True,
                     metavar="F", callback=_keep_safety, expose_value=False,
                     help="Multiply the error estimate of --tolerance by F before comparing it (more steps, more "
                          f"margin). {TOLERANCE_SAFETY_BOUND:g} kept the true error of the nested rule within the "
                          "tolerance in every case measured from the black baseline on random small ReLU networks "
                          "(benchmarks/results/tolerance_safety.md); from a baseline close to the frames (blur), "
                          "where few units switch along the path, no factor was a bound. 1 compares the estimate "
                          "as it is."),
        click.option("--max-steps", type=click.IntRange(2, 8192), default=400, show_default=True,
                     help="The most points --tolerance refines to (not used without it)."),
        click.option("--rule", type=click.Choice(RULE_NAMES), default="auto", show_default=True,
                     callback=_keep_rule, expose_value=False,
                     help="IG's quadrature: gausslegendre (--steps points), nested (the midpoint levels of "
                          "--tolerance), fitted (a placement of the points fitted once per model on a few frames "
                          "and kept beside the attribution cache; with --tolerance it refines where each frame "
                          "needs it), or auto: fitted with --tolerance, gausslegendre without."),
        click.option("--no-cache", is_flag=True, help="Recompute even if cached attributions exist."),
    ]):
        fn = opt(fn)
    return fn

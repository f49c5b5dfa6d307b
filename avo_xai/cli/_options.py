"""Options that several commands share, declared once. Their choices come from
:mod:`avo_xai.cli._choices`, so that ``--help`` does not import torch."""

from __future__ import annotations

import click

from avo_xai.cli._choices import BASELINE_NAMES, METHOD_NAMES, TARGET_NAMES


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
                     help="Integration steps (Gauss-Legendre)."),
        click.option("--tolerance", type=click.FloatRange(0, 1), default=None, callback=_finite,
                     help="Integrate by the nested midpoint rule (4, 12, 36, ... points, each level reusing the "
                          "last) until the estimated relative error of the maps is at most this (max --max-steps; "
                          "--steps is then not used)."),
        click.option("--max-steps", type=click.IntRange(2, 8192), default=400, show_default=True),
        click.option("--no-cache", is_flag=True, help="Recompute even if cached attributions exist."),
    ]):
        fn = opt(fn)
    return fn

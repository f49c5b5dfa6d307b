"""The names the CLI offers for the built-in methods, targets and baselines, without importing
torch, so that ``--help`` and option parsing stay fast. A test checks them against the
registries they name (:data:`avo_xai.attribution.methods.METHODS`, ...)."""

from __future__ import annotations

METHOD_NAMES = ("ig", "saliency", "input_x_gradient", "smoothgrad", "vargrad", "gradient_shap", "occlusion",
                "feature_ablation", "gradcam", "attention")
TARGET_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz", "trans_norm", "rot_norm", "loss")
BASELINE_NAMES = ("black", "blur", "mean", "noise", "static")

"""VO networks: the model protocol any network implements, the families that load them by
``--models`` prefix (avo-xai's own AVO and DeepVO, DeepVO-pytorch checkpoints, a user's Python
file, ...), and the capabilities a model may offer. Names are imported on first use, so that
``import avo_xai.models`` costs nothing until a model is needed."""

from __future__ import annotations

import importlib

_EXPORTS = {
    "ARCHITECTURES": "avo_xai.models.vonet.config", "CONFIGS": "avo_xai.models.vonet.config",
    "ModelConfig": "avo_xai.models.vonet.config", "get_config": "avo_xai.models.vonet.config",
    "VONet": "avo_xai.models.vonet.network", "LSTMState": "avo_xai.models.vonet.network",
    "SequenceOutput": "avo_xai.models.vonet.network",
    "ContextSpec": "avo_xai.models.protocol", "ModelCard": "avo_xai.models.protocol",
    "ModuleAdapter": "avo_xai.models.protocol", "VOModel": "avo_xai.models.protocol",
    "as_vo_model": "avo_xai.models.protocol",
    "display_name": "avo_xai.models.registry", "load_model": "avo_xai.models.registry",
    "ModelFamily": "avo_xai.models.registry", "register_family": "avo_xai.models.registry",
    "families": "avo_xai.models.registry", "check_contract": "avo_xai.models.contract",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'avo_xai.models' has no attribute {name!r}")

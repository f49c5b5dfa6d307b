"""The model zoo (AVO, DeepVO), the model protocol any VO network implements, and loaders for
avo-xai checkpoints, DeepVO-pytorch checkpoints and a user's own module."""

from avo_xai.models.config import ARCHITECTURES, CONFIGS, ModelConfig, get_config
from avo_xai.models.loading import display_name, load_model
from avo_xai.models.protocol import ContextSpec, ModelCard, ModuleAdapter, VOModel, as_vo_model
from avo_xai.models.vonet import LSTMState, SequenceOutput, VONet

__all__ = ["ARCHITECTURES", "CONFIGS", "ContextSpec", "LSTMState", "ModelCard", "ModelConfig", "ModuleAdapter",
           "SequenceOutput", "VOModel", "VONet", "as_vo_model", "display_name", "get_config", "load_model"]

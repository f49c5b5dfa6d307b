"""The model zoo: AVO (self-attention VO) and DeepVO, checkpoints, FlowNetS import, ONNX."""

from avo_xai.models.config import ARCHITECTURES, CONFIGS, ModelConfig, get_config
from avo_xai.models.vonet import LSTMState, SequenceOutput, VONet

__all__ = ["ARCHITECTURES", "CONFIGS", "LSTMState", "ModelConfig", "SequenceOutput", "VONet", "get_config"]

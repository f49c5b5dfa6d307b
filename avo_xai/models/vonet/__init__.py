"""avo-xai's own networks, AVO and DeepVO (the paper's pair): the architecture, checkpoints, the
shipped zoo, FlowNetS weights, ONNX export and the frozen copy the attribution engine runs. It
is the one model family that knows these types; the rest of avo-xai sees the model protocol
and the capabilities a VONet offers (:mod:`avo_xai.models.capabilities`)."""

from avo_xai.models.vonet.config import ARCHITECTURES, CONFIGS, ModelConfig, get_config
from avo_xai.models.vonet.network import LSTMState, SequenceOutput, VONet

__all__ = ["ARCHITECTURES", "CONFIGS", "LSTMState", "ModelConfig", "SequenceOutput", "VONet", "get_config"]

"""Model configurations: the paper's numbers and smaller ones for CPU work."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

# FlowNetS encoder layer table: name, output channels, kernel, stride.
FLOWNETS_LAYERS: tuple[tuple[str, int, int, int], ...] = (
    ("conv1", 64, 7, 2), ("conv2", 128, 5, 2), ("conv3", 256, 5, 2), ("conv3_1", 256, 3, 1),
    ("conv4", 512, 3, 2), ("conv4_1", 512, 3, 1), ("conv5", 512, 3, 2), ("conv5_1", 512, 3, 1),
    ("conv6", 1024, 3, 2), ("conv6_1", 1024, 3, 1),
)

ARCHITECTURES = ("avo", "deepvo")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that shapes a network; it travels inside every checkpoint."""

    name: str
    width: float = 1.0  # multiplier on the FlowNetS channel counts
    lstm_hidden: int = 1024
    lstm_layers: int = 2
    attention_dk: int = 128  # per head; d_q = d_k
    attention_dv: int = 128
    attention_heads: int = 1
    input_size: tuple[int, int] = (218, 720)  # H, W the network is fed (the paper's KITTI size)
    dropout: float = 0.0

    def channels(self) -> list[int]:
        return [max(4, int(round(c * self.width))) for _, c, _, _ in FLOWNETS_LAYERS]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f for f in cls.__dataclass_fields__}
        d = {k: v for k, v in d.items() if k in known}
        d["input_size"] = tuple(d.get("input_size", (218, 720)))
        return cls(**d)

    def with_input_size(self, size: tuple[int, int]) -> ModelConfig:
        return replace(self, input_size=tuple(size))


CONFIGS: dict[str, ModelConfig] = {
    # exactly the paper: FlowNetS widths, d_k = d_v = 128, one head, 2 x 1024 LSTM, (218, 720)
    "paper": ModelConfig(name="paper"),
    # the shipped CPU models: a quarter of the channels, at 3/4 of the built-in data's 128 x 416
    "small": ModelConfig(name="small", width=0.25, lstm_hidden=192, attention_dk=32,
                         attention_dv=32, input_size=(96, 312)),
    # tests and quick experiments
    "tiny": ModelConfig(name="tiny", width=0.125, lstm_hidden=32, attention_dk=16,
                        attention_dv=16, input_size=(32, 104)),
}


def get_config(name: str) -> ModelConfig:
    from avo_xai.errors import AvoXaiError

    if name not in CONFIGS:
        raise AvoXaiError(f"unknown model configuration {name!r}; choose one of {', '.join(CONFIGS)}")
    return CONFIGS[name]



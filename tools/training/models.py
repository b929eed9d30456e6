"""The paper's recurrent models (section 4.3) as torch modules, with the scaling inside.

`x → (x − mean)/std → 2-layer GRU or LSTM → last hidden state → dense ReLU → linear → ·std_y +
mean_y`. The mean/std are buffers fitted on the training split, so they are exported as graph
nodes and the slave never scales by hand. The paper's head is "a fully connected layer with
ReLU"; a ReLU on the output itself could not predict a retraction (negative displacement) or
anything below the target mean once scaled, so the ReLU is on a hidden dense layer and the
output is linear. `residual=True` (not the paper's) predicts the step's error `d − u` and adds
`u` back: the network then only has to learn the small part.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer
from torch import nn

Arch = Literal["gru", "lstm"]


class ModelConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    arch: Arch = "gru"
    hidden_n: int = Field(default=16, ge=1, le=512)
    layers_n: int = Field(default=2, ge=1, le=4)
    lr: float = Field(default=1e-4, gt=0.0, le=1.0)
    batch_n: int = Field(default=24, ge=1, le=4096)
    epochs_n: int = Field(default=20, ge=1, le=10000)
    val_fraction: float = Field(default=0.0, ge=0.0, lt=1.0)  # of the training split
    residual: bool = False
    #: a cosine decay of the learning rate over the batches, from `lr` to `lr · lr_final_ratio`
    #: (None: constant, the paper's). The noise of the last batches' steps stays in the weights
    #: otherwise: a residual learnt at a constant 3e-3 was 7–12 µm off the truth on steps a
    #: noise of 6.7 µm could have told to 1 µm (docs/compensation.md)
    lr_final_ratio: float | None = Field(default=None, gt=0.0, le=1.0)

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        """Without a schedule the dump is what it was before the field (an artefact's metadata,
        and so its model id, reproduce)."""
        out: dict[str, object] = handler(self)
        if out.get("lr_final_ratio") is None:
            out.pop("lr_final_ratio", None)
        return out


#: the paper's reference configurations (section 4.3)
PAPER_CONFIGS: dict[str, ModelConfig] = {
    "gru": ModelConfig(arch="gru", hidden_n=16, layers_n=2, lr=1e-4, batch_n=24, epochs_n=20),
    "lstm": ModelConfig(
        arch="lstm", hidden_n=32, layers_n=2, lr=1e-4, batch_n=32, epochs_n=90, val_fraction=0.2
    ),
}


class StepResponseNet(nn.Module):
    # buffers (register_buffer): the scaling learnt from the training split
    x_mean: torch.Tensor
    x_std: torch.Tensor
    y_mean: torch.Tensor
    y_std: torch.Tensor

    def __init__(self, config: ModelConfig, n_features: int) -> None:
        super().__init__()
        self.config = config
        rnn = nn.GRU if config.arch == "gru" else nn.LSTM
        self.rnn = rnn(n_features, config.hidden_n, num_layers=config.layers_n, batch_first=True)
        self.head = nn.Sequential(
            nn.Linear(config.hidden_n, config.hidden_n), nn.ReLU(), nn.Linear(config.hidden_n, 1)
        )
        self.register_buffer("x_mean", torch.zeros(n_features))
        self.register_buffer("x_std", torch.ones(n_features))
        self.register_buffer("y_mean", torch.zeros(1))
        self.register_buffer("y_std", torch.ones(1))

    def fit_scaling(self, x: torch.Tensor, y: torch.Tensor) -> None:
        """Feature scaling from the training split only (the paper scales its stacked data)."""
        flat = x.reshape(-1, x.shape[-1])
        self.x_mean.copy_(flat.mean(0))
        self.x_std.copy_(flat.std(0).clamp_min(1e-6))
        t = self.target(x, y)
        self.y_mean.copy_(t.mean().reshape(1))
        self.y_std.copy_(t.std().clamp_min(1e-6).reshape(1))

    def target(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """What the network regresses (before scaling): d, or d − u when residual."""
        return y - x[:, -1, 0] if self.config.residual else y

    def scaled_target(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return (self.target(x, y) - self.y_mean) / self.y_std

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """The network's scaled output (the training loss is taken on this)."""
        h, _ = self.rnn((x - self.x_mean) / self.x_std)
        return self.head(h[:, -1, :]).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.raw(x) * self.y_std + self.y_mean
        return out + x[:, -1, 0] if self.config.residual else out

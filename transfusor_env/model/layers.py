"""Building blocks shared by the denoiser and the CVAE: the condition-induced linear layer and
sinusoidal embeddings."""

from __future__ import annotations

import math

import torch
from torch import nn

from transfusor_env.model.configs import GATES


class ConditionInducedLinear(nn.Module):
    """``f(x, c) = (W1 x + b1) * sigmoid(W2 g + b2) + (W3 c + b3)``, the paper's fusion layer.

    ``g`` is the condition ``c`` by default, as the paper's text and MID's ConcatSquashLinear
    have it; ``gate="x"`` uses ``x`` as in the paper's equation (10).

    :param in_features: channels of the trajectory features ``x``
    :param out_features: channels of the output
    :param condition_features: channels of the condition embedding ``c``
    :param gate: what the sigmoid gate looks at: ``"condition"`` or ``"x"``
    """

    def __init__(
        self, in_features: int, out_features: int, condition_features: int, gate: str = "condition"
    ) -> None:
        super().__init__()
        if gate not in GATES:
            raise ValueError(f"unknown gate {gate!r}; valid choices: {', '.join(GATES)}")
        self.gate = gate
        self.layer = nn.Linear(in_features, out_features)
        self.gate_layer = nn.Linear(condition_features if gate == "condition" else in_features, out_features)
        self.condition_bias = nn.Linear(condition_features, out_features)

    def forward(self, x: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """Fuse features ``x`` (batch, tokens, in) with a condition (batch, 1, condition)."""
        gate_input = condition if self.gate == "condition" else x
        return self.layer(x) * torch.sigmoid(self.gate_layer(gate_input)) + self.condition_bias(condition)


def sinusoidal_embedding(values: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Transformer-style sin/cos features of a (batch,) tensor of steps or positions.

    :param values: (batch,) float or integer values
    :param dim: even embedding size
    :param max_period: longest wavelength
    """
    if dim % 2:
        raise ValueError(f"sinusoidal embedding size must be even, got {dim}")
    half = dim // 2
    frequencies = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=values.device) / half
    )
    angles = values.float()[:, None] * frequencies[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class SinusoidalMLPEmbedding(nn.Module):
    """Sinusoidal features followed by a two-layer MLP (the step and speed embeddings).

    :param dim: output size
    :param scale: multiplies the input before the sinusoids, so a value range of about 1 spans
        many periods (e.g. 1000 for a normalised speed)
    """

    def __init__(self, dim: int, scale: float = 1.0) -> None:
        super().__init__()
        self.dim = dim
        self.scale = scale
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        """(batch,) values -> (batch, dim) embeddings."""
        return self.mlp(sinusoidal_embedding(values * self.scale, self.dim))


def positional_encoding(tokens: int, dim: int) -> torch.Tensor:
    """(tokens, dim) fixed sinusoidal position encoding over a trajectory's points."""
    return sinusoidal_embedding(torch.arange(tokens), dim)


def transformer_encoder(width: int, heads: int, layers: int, feedforward: int) -> nn.TransformerEncoder:
    """A stack of post-norm Transformer blocks (MSA, residual, norm, feed-forward, residual, norm).

    :param width: token width
    :param heads: attention heads
    :param layers: number of blocks
    :param feedforward: hidden size of each block's feed-forward layer
    """
    block = nn.TransformerEncoderLayer(
        d_model=width, nhead=heads, dim_feedforward=feedforward, dropout=0.0, batch_first=True
    )
    return nn.TransformerEncoder(block, num_layers=layers, enable_nested_tensor=False)


def speed_embedding(dim: int) -> nn.Sequential:
    """A smooth MLP of the normalised initial speed (1 -> dim): nearby speeds get nearby embeddings."""
    return nn.Sequential(nn.Linear(1, dim), nn.SiLU(), nn.Linear(dim, dim))


def fused_condition(
    parts: list[torch.Tensor], speed_mlp: nn.Module | None, speed: torch.Tensor | None, model: str
) -> torch.Tensor:
    """(batch, 1, condition): the embeddings ``parts`` and, for a speed-conditioned model, the speed's.

    :param parts: (batch, size) embeddings of the other conditions (class, diffusion step)
    :param speed_mlp: the model's :func:`speed_embedding`; None for a labels-only model
    :param speed: (batch,) normalised initial speed; required exactly where ``speed_mlp`` is given
    :param model: how error messages name the model ("CVAE", "denoiser")
    """
    if speed_mlp is not None:
        if speed is None:
            raise ValueError(f"this {model} is speed-conditioned: pass the normalised speed")
        parts = [*parts, speed_mlp(speed.float().reshape(-1, 1))]
    elif speed is not None:
        raise ValueError(f"this {model} is not speed-conditioned: speed must be None")
    return torch.cat(parts, dim=-1)[:, None, :]

"""The Transfusor denoiser: predicts the noise in noisy trajectory increments.

It knows nothing about noise schedules or datasets: its inputs are the noisy (normalised)
increments, the diffusion step, the class index (``num_classes`` means "no class", the
classifier-free-guidance path) and, optionally, the normalised initial speed.
"""

from __future__ import annotations

import torch
from torch import nn

from transfusor_env.model.configs import TransfusorConfig
from transfusor_env.model.layers import (
    ConditionInducedLinear,
    SinusoidalMLPEmbedding,
    fused_condition,
    positional_encoding,
    speed_embedding,
    transformer_encoder,
)

PAPER_PARAMETER_COUNT = 1_100_164


class Transfusor(nn.Module):
    """The denoiser epsilon_theta(x_k, k, c [, speed]).

    :param config: hyper-parameters
    """

    def __init__(self, config: TransfusorConfig) -> None:
        super().__init__()
        self.config = config
        self.null_class = config.num_classes
        self.class_embedding = nn.Embedding(config.num_classes + 1, config.class_dim)
        self.step_embedding = SinusoidalMLPEmbedding(config.step_dim)
        condition_dim = config.class_dim + config.step_dim
        if config.speed_conditioned:
            self.speed_embedding = speed_embedding(config.speed_dim)
            condition_dim += config.speed_dim
        self.input_layer = nn.Linear(config.channels, config.width)
        self.fusion = ConditionInducedLinear(config.width, config.width, condition_dim, config.gate)
        self.register_buffer(
            "position_encoding", positional_encoding(config.tokens, config.width), persistent=False
        )
        self.transformer = transformer_encoder(config.width, config.heads, config.layers, config.feedforward)
        self.reduce1 = ConditionInducedLinear(config.width, config.width // 2, condition_dim, config.gate)
        self.reduce2 = ConditionInducedLinear(config.width // 2, config.channels, condition_dim, config.gate)

    def condition(
        self, step: torch.Tensor, class_index: torch.Tensor, speed: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(batch, 1, condition) embedding of step, class and (for a speed model) speed."""
        parts = [self.class_embedding(class_index), self.step_embedding(step)]
        speed_mlp = self.speed_embedding if self.config.speed_conditioned else None
        return fused_condition(parts, speed_mlp, speed, "denoiser")

    def forward(
        self,
        x: torch.Tensor,
        step: torch.Tensor,
        class_index: torch.Tensor,
        speed: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicted noise, same shape as ``x``.

        :param x: (batch, tokens, channels) noisy normalised increments
        :param step: (batch,) diffusion step indices 0..K-1
        :param class_index: (batch,) class indices; ``num_classes`` means "no class"
        :param speed: (batch,) normalised initial speed, only for a speed-conditioned model
        """
        condition = self.condition(step, class_index, speed)
        h = self.fusion(self.input_layer(x), condition) + self.position_encoding
        h = self.transformer(h)
        h = nn.functional.silu(self.reduce1(h, condition))
        return self.reduce2(h, condition)


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters of a model."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)

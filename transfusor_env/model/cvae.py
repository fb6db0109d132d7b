"""The baseline: a conditional variational autoencoder with Transformer encoder and decoder.

As the paper describes it, the class (and, optionally, the initial speed) is fused with the
trajectory features by the same condition-induced linear layers as in the Transfusor; the
encoder and the decoder each have Transformer blocks; the loss is the reconstruction MSE plus
a weighted KL divergence to the standard normal prior; generation decodes prior noise
with the class.
"""

from __future__ import annotations

import torch
from torch import nn

from transfusor_env.model.configs import CVAEConfig
from transfusor_env.model.layers import (
    ConditionInducedLinear,
    fused_condition,
    positional_encoding,
    speed_embedding,
    transformer_encoder,
)

PAPER_PARAMETER_COUNT = 1_918_084


class CVAE(nn.Module):
    """Conditional VAE over normalised increments.

    :param config: hyper-parameters
    """

    def __init__(self, config: CVAEConfig) -> None:
        super().__init__()
        self.config = config
        self.class_embedding = nn.Embedding(config.num_classes, config.class_dim)
        condition_dim = config.class_dim
        if config.speed_conditioned:
            self.speed_embedding = speed_embedding(config.speed_dim)
            condition_dim += config.speed_dim
        flat = config.tokens * config.width
        self.register_buffer(
            "position_encoding", positional_encoding(config.tokens, config.width), persistent=False
        )
        # encoder: trajectory -> tokens -> latent mean and log-variance
        self.encoder_input = nn.Linear(config.channels, config.width)
        self.encoder_fusion = ConditionInducedLinear(config.width, config.width, condition_dim, config.gate)
        self.encoder = transformer_encoder(config.width, config.heads, config.layers, config.feedforward)
        self.to_latent = nn.Sequential(
            nn.Linear(flat, config.hidden_dim),
            nn.SiLU(),
            nn.Linear(config.hidden_dim, 2 * config.latent_dim),
        )
        # decoder: latent -> tokens -> trajectory
        self.from_latent = nn.Sequential(
            nn.Linear(config.latent_dim, config.hidden_dim),
            nn.SiLU(),
            nn.Linear(config.hidden_dim, flat),
        )
        self.decoder_fusion = ConditionInducedLinear(config.width, config.width, condition_dim, config.gate)
        self.decoder = transformer_encoder(config.width, config.heads, config.layers, config.feedforward)
        self.reduce1 = ConditionInducedLinear(config.width, config.width // 2, condition_dim, config.gate)
        self.reduce2 = ConditionInducedLinear(config.width // 2, config.channels, condition_dim, config.gate)

    def condition(self, class_index: torch.Tensor, speed: torch.Tensor | None) -> torch.Tensor:
        """(batch, 1, condition) embedding of the class and (for a speed model) the speed."""
        speed_mlp = self.speed_embedding if self.config.speed_conditioned else None
        return fused_condition([self.class_embedding(class_index)], speed_mlp, speed, "CVAE")

    def encode(self, x: torch.Tensor, condition: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent mean and log-variance of (batch, tokens, channels) increments."""
        h = self.encoder_fusion(self.encoder_input(x), condition) + self.position_encoding
        h = self.encoder(h)
        mean, log_variance = self.to_latent(h.flatten(1)).chunk(2, dim=-1)
        return mean, log_variance

    def decode(self, z: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """(batch, tokens, channels) increments from (batch, latent) codes."""
        h = self.from_latent(z).view(-1, self.config.tokens, self.config.width)
        h = self.decoder_fusion(h, condition) + self.position_encoding
        h = self.decoder(h)
        h = nn.functional.silu(self.reduce1(h, condition))
        return self.reduce2(h, condition)

    def loss(
        self,
        x: torch.Tensor,
        class_index: torch.Tensor,
        speed: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Reconstruction MSE + kl_weight * KL(q(z|x,c) || N(0, I)) per trajectory.

        The arguments are those of :meth:`transfusor_env.generation.models.GenerativeModel.loss`;
        ``generator`` draws the reparameterisation noise.
        """
        condition = self.condition(class_index, speed)
        mean, log_variance = self.encode(x, condition)
        z = mean + (0.5 * log_variance).exp() * torch.randn(mean.shape, generator=generator)
        reconstruction = nn.functional.mse_loss(self.decode(z, condition), x)
        kl = 0.5 * (mean.pow(2) + log_variance.exp() - 1 - log_variance).sum(-1).mean()
        return reconstruction + self.config.kl_weight * kl

    @torch.inference_mode()
    def generate(
        self, noise: torch.Tensor, class_index: torch.Tensor, speed: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Normalised increments decoded from prior noise.

        :param noise: (batch, latent_dim) samples of the standard normal prior
        :param class_index: (batch,) class indices
        :param speed: (batch,) normalised initial speed for a speed-conditioned model
        """
        return self.decode(noise, self.condition(class_index, speed))

"""One interface for both generative models, and the one registry of a checkpoint's ``kind``.

As stable-baselines3's ``BaseAlgorithm`` gives interchangeable algorithms one interface, a
:class:`GenerativeModel` gives the Transfusor (a denoiser and its diffusion process) and the
CVAE baseline the same three things: the training loss on a batch of normalised increments,
the shape of the noise one trajectory is generated from, and generation from that noise and a
condition (class, optionally initial speed). Training and the sampler use only this interface;
whether the sampler settings (sampler, steps, guidance) apply is the class's ``is_diffusion``.

The ``kind`` string of a checkpoint's ``config.json`` maps to its class here, in
:data:`MODEL_KINDS`; its config dataclass and whether it is a diffusion model come from the
torch-free :data:`~transfusor_env.generation.checkpoint_files.KINDS`, which reads configs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import torch
from torch import nn

from transfusor_env.generation.checkpoint_files import KINDS
from transfusor_env.generation.diffusion import Diffusion, DiffusionConfig
from transfusor_env.generation.schedule import SamplingOptions
from transfusor_env.model.configs import ArchitectureConfig
from transfusor_env.model.cvae import CVAE
from transfusor_env.model.transfusor import Transfusor


class GenerativeModel(ABC):
    """A network with its training loss and its generation from noise and a condition.

    :param network: the network whose weights a checkpoint stores
    :param diffusion: the forward process (diffusion models only; None otherwise)
    """

    kind: ClassVar[str]  # the checkpoint's "kind"
    network_class: ClassVar[type[nn.Module]]
    config_class: ClassVar[type[ArchitectureConfig]]
    is_diffusion: ClassVar[bool]  # whether sampler, steps and guidance apply

    def __init__(self, network: nn.Module, diffusion: DiffusionConfig | None = None) -> None:
        self.network = network

    @classmethod
    @abstractmethod
    def for_training(cls, network: nn.Module, schedule: str = "linear") -> GenerativeModel:
        """The model around a freshly built network, with the default settings of its kind.

        :param network: the network to train
        :param schedule: beta schedule of a diffusion model (``"linear"`` or ``"cosine"``)
        """

    @property
    def diffusion_config(self) -> DiffusionConfig | None:
        """The diffusion settings a checkpoint stores (None for a model without diffusion)."""
        return None

    @abstractmethod
    def noise_shape(self) -> tuple[int, ...]:
        """Shape of the noise one trajectory is generated from."""

    @abstractmethod
    def loss(
        self,
        x: torch.Tensor,
        class_index: torch.Tensor,
        speed: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The training loss of a batch.

        :param x: (batch, tokens, channels) normalised increments
        :param class_index: (batch,) class indices
        :param speed: (batch,) normalised initial speed for a speed-conditioned model
        :param generator: source of the loss's randomness
        """

    @abstractmethod
    def generate(
        self,
        noise: torch.Tensor,
        class_index: torch.Tensor,
        speed: torch.Tensor | None,
        options: SamplingOptions,
        generator: torch.Generator,
    ) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
        """Normalised increments from noise; returns ``(x_0, {k: x_k for k in options.record_steps})``.

        :param noise: (batch, *noise_shape) noise, drawn by the caller
        :param class_index: (batch,) class indices
        :param speed: (batch,) normalised initial speed for a speed-conditioned model
        :param options: the sampler settings, with the checkpoint's defaults filled in
        :param generator: source of any further noise (the stochastic samplers)
        """


class DiffusionModel(GenerativeModel):
    """The Transfusor: a denoiser trained and sampled by its diffusion process.

    :param network: the denoiser
    :param diffusion: the forward process
    """

    kind = "transfusor"
    network_class = Transfusor
    config_class = KINDS[kind].config_class
    is_diffusion = KINDS[kind].is_diffusion

    def __init__(self, network: Transfusor, diffusion: DiffusionConfig | None = None) -> None:
        super().__init__(network)
        if diffusion is None:
            raise ValueError("a diffusion model needs its diffusion settings")
        self.diffusion = Diffusion(diffusion)

    @classmethod
    def for_training(cls, network: Transfusor, schedule: str = "linear") -> DiffusionModel:
        return cls(network, DiffusionConfig(schedule=schedule))

    @property
    def diffusion_config(self) -> DiffusionConfig:
        return self.diffusion.config

    def noise_shape(self) -> tuple[int, ...]:
        return (self.network.config.tokens, self.network.config.channels)

    def loss(self, x, class_index, speed=None, generator=None) -> torch.Tensor:
        return self.diffusion.loss(self.network, x, class_index, speed, generator)

    def generate(self, noise, class_index, speed, options, generator):
        return self.diffusion.sample(
            self.network,
            class_index,
            speed,
            sampler=options.sampler,
            steps=options.steps,
            guidance=options.guidance,
            spacing=options.spacing,
            generator=generator,
            record_steps=options.record_steps,
            precision=options.precision,
            initial_noise=noise,
        )


class CVAEModel(GenerativeModel):
    """The CVAE baseline: its own loss; generation decodes prior noise.

    :param network: the CVAE
    :param diffusion: must be None
    """

    kind = "cvae"
    network_class = CVAE
    config_class = KINDS[kind].config_class
    is_diffusion = KINDS[kind].is_diffusion

    def __init__(self, network: CVAE, diffusion: DiffusionConfig | None = None) -> None:
        super().__init__(network)
        if diffusion is not None:
            raise ValueError("a CVAE has no diffusion settings")

    @classmethod
    def for_training(cls, network: CVAE, schedule: str = "linear") -> CVAEModel:
        return cls(network)

    def noise_shape(self) -> tuple[int, ...]:
        return (self.network.config.latent_dim,)

    def loss(self, x, class_index, speed=None, generator=None) -> torch.Tensor:
        return self.network.loss(x, class_index, speed, generator)

    def generate(self, noise, class_index, speed, options, generator):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=options.precision == "bfloat16"):
            return self.network.generate(noise, class_index, speed).float(), {}


MODEL_KINDS: dict[str, type[GenerativeModel]] = {model.kind: model for model in (DiffusionModel, CVAEModel)}

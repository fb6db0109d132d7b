"""The networks' hyper-parameters, without torch: what a checkpoint's config.json describes.

The torch networks (:mod:`transfusor_env.model.transfusor`, :mod:`transfusor_env.model.cvae`) and the
numpy denoiser (:mod:`transfusor_env.model.numpy_transfusor`) are built from these.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

GATES = ("condition", "x")


class ArchitectureConfig:
    """What the model configs share: validation of sizes, heads and gate; speed flag; JSON form.

    Subclasses are frozen dataclasses with ``width``, ``heads``, ``gate`` and ``speed_dim``
    fields; every int field is a size, which must be >= 1, except ``speed_dim`` (0: no speed).
    """

    def check_architecture(self) -> None:
        name = type(self).__name__
        # The annotations are strings (from __future__ import annotations).
        sizes = [field.name for field in fields(self) if field.type == "int" and field.name != "speed_dim"]
        for size in sizes:
            if int(getattr(self, size)) < 1:
                raise ValueError(f"{name}.{size} must be >= 1, got {getattr(self, size)}")
        if self.width % self.heads:
            raise ValueError(
                f"{name}.heads {self.heads} must divide {name}.width {self.width} (each attention head "
                f"gets width / heads channels)"
            )
        if self.gate not in GATES:
            raise ValueError(f"{name}.gate {self.gate!r} is unknown; valid choices: {', '.join(GATES)}")

    @property
    def speed_conditioned(self) -> bool:
        return self.speed_dim > 0

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TransfusorConfig(ArchitectureConfig):
    """Hyper-parameters of the denoiser.

    :param tokens: points per trajectory
    :param channels: values per point (x and y increments)
    :param width: Transformer width
    :param heads: attention heads
    :param layers: Transformer blocks
    :param feedforward: hidden size of each block's feed-forward layer
    :param class_dim: size of the class embedding
    :param step_dim: size of the diffusion-step embedding
    :param speed_dim: size of the initial-speed embedding; 0 for a labels-only model
    :param num_classes: number of lane-change classes (one more table entry means "no class")
    :param gate: gate of the condition-induced layers: ``"condition"`` or ``"x"``
    """

    tokens: int = 15
    channels: int = 2
    width: int = 128
    heads: int = 4
    layers: int = 4
    feedforward: int = 768
    class_dim: int = 64
    step_dim: int = 64
    speed_dim: int = 0
    num_classes: int = 12
    gate: str = "condition"

    def __post_init__(self) -> None:
        self.check_architecture()
        if self.speed_dim < 0:
            raise ValueError(f"TransfusorConfig.speed_dim must be >= 0, got {self.speed_dim}")


@dataclass(frozen=True)
class CVAEConfig(ArchitectureConfig):
    """Hyper-parameters of the CVAE.

    :param tokens: points per trajectory
    :param channels: values per point
    :param width: Transformer width
    :param heads: attention heads
    :param layers: Transformer blocks in the encoder and again in the decoder
    :param feedforward: hidden size of each block's feed-forward layer
    :param latent_dim: size of the latent variable
    :param hidden_dim: hidden size of the MLPs between the token sequence and the latent
    :param class_dim: size of the class embedding
    :param speed_dim: size of the initial-speed embedding; 0 for a labels-only model
    :param num_classes: number of lane-change classes
    :param gate: gate of the condition-induced layers: ``"condition"`` or ``"x"``
    :param kl_weight: weight of the KL term in the loss
    """

    tokens: int = 15
    channels: int = 2
    width: int = 128
    heads: int = 4
    layers: int = 2
    feedforward: int = 768
    latent_dim: int = 32
    hidden_dim: int = 192
    class_dim: int = 64
    speed_dim: int = 0
    num_classes: int = 12
    gate: str = "condition"
    kl_weight: float = 1e-3

    def __post_init__(self) -> None:
        self.check_architecture()
        if self.speed_dim < 0 or self.kl_weight < 0:
            raise ValueError("CVAEConfig.speed_dim and kl_weight must be >= 0")

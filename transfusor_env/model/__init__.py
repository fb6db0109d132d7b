"""Neural networks: the Transfusor denoiser and the CVAE baseline."""

from transfusor_env.model.cvae import CVAE, CVAEConfig
from transfusor_env.model.layers import ConditionInducedLinear
from transfusor_env.model.transfusor import Transfusor, TransfusorConfig, parameter_count

__all__ = [
    "CVAE",
    "CVAEConfig",
    "ConditionInducedLinear",
    "Transfusor",
    "TransfusorConfig",
    "parameter_count",
]

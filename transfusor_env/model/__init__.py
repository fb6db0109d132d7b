"""Neural networks: the Transfusor denoiser and the CVAE baseline.

The torch networks are imported on first use, so that the torch-free modules of this package
(:mod:`~transfusor_env.model.configs`, :mod:`~transfusor_env.model.numpy_transfusor`) do not
import torch.
"""

from importlib import import_module

_HOMES = {
    "CVAE": "cvae",
    "CVAEConfig": "configs",
    "ConditionInducedLinear": "layers",
    "Transfusor": "transfusor",
    "TransfusorConfig": "configs",
    "parameter_count": "transfusor",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(import_module(f"transfusor_env.model.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'transfusor_env.model' has no attribute {name!r}")

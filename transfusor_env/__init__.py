"""transfusor-env: controllable human-like lane changes for highway-env."""

from transfusor_env.labels import LABELS, Label

__all__ = ["LABELS", "Label"]
__version__ = "0.1.0"

"""What every configuration shares: the strict pydantic base model.

``StrictConfig``: unknown keys are errors, a config is frozen, and every float must be finite (``None`` is how a
config says "off"; the one field that gives infinity a meaning says so with ``Field(allow_inf_nan=True)``).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

__all__ = ["StrictConfig"]


class StrictConfig(BaseModel):
    """Base of the configuration models: extra keys forbidden, frozen, floats finite."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

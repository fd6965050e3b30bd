"""TorchRL environments over pamp's composer tasks."""

from pamp.envs.composer_wrapper import ComposerWrapper, nest_by_separator

__all__ = ["ComposerWrapper", "nest_by_separator"]

"""TorchRL environments over pamp's composer tasks."""

from pamp.envs.composer_wrapper import ComposerWrapper, nest_by_separator
from pamp.envs.factory import make_batched_env, wrap_composer_task
from pamp.envs.locomotion import make_locomotion_env

__all__ = ["ComposerWrapper", "make_batched_env", "make_locomotion_env", "nest_by_separator", "wrap_composer_task"]

"""TorchRL environments over pamp's composer tasks."""

from pamp.envs.batched import BatchedComposerEnv
from pamp.envs.cart import make_cart_env
from pamp.envs.composer_wrapper import ComposerWrapper, nest_by_separator
from pamp.envs.factory import make_batched_env, make_composer_environment, wrap_composer_task
from pamp.envs.locomotion import make_locomotion_env

__all__ = [
    "BatchedComposerEnv",
    "ComposerWrapper",
    "make_batched_env",
    "make_cart_env",
    "make_composer_environment",
    "make_locomotion_env",
    "nest_by_separator",
    "wrap_composer_task",
]

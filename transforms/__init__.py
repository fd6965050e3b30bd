"""Reusable TorchRL transforms of the pamp project.

:class:`StateProjection` builds the (partial) AMP state phi(s) for the observation and the next
observation, inside a :class:`~torchrl.envs.TransformedEnv` or on replay-buffer samples;
:class:`AMPStateLayout` tells its presets (:meth:`StateProjection.partial`,
:meth:`StateProjection.full`) where an env keeps each quantity. :class:`RewardSplit` splits an env's
reward into per-objective columns from its logged terms (for multi-critic PPO such as
:class:`losses.AdvantageMixingPPOLoss`). The package depends on torch/tensordict/torchrl only: it imports neither MuJoCo, dm_control nor ``pamp``.
"""

from transforms.reward_split import RewardSplit
from transforms.state_projection import AMPStateLayout, StateProjection

__all__ = ["AMPStateLayout", "RewardSplit", "StateProjection"]

"""TorchRL adapter for dm_control composer environments.

TorchRL's ``DMControlWrapper`` accepts only ``dm_control.rl.control.Environment``; a composer
``Environment`` has the same dm_env interface but keeps its random state on the environment, not
on the task. :class:`ComposerWrapper` subclasses the wrapper, reuses its spec conversion and
step/reset output handling, and changes only what differs:

- the type check accepts ``composer.Environment``;
- seeding replaces composer's ``RandomState`` (used by every task and variation hook);
- composer names observations ``entity/observable``; the ``/`` is turned into TensorDict
  nesting, so ``"robot/joint_pos"`` becomes ``("robot", "joint_pos")``.
"""

from __future__ import annotations

import collections
from typing import Any, Mapping

import numpy as np
from dm_control import composer
from torchrl.envs.libs.dm_control import DMControlWrapper, _dmcontrol_to_torchrl_spec_transform


def nest_by_separator(flat: Mapping[str, Any], separator: str = "/") -> dict[str, Any]:
    """Turns ``{"a/b": x}`` into ``{"a": {"b": x}}`` (order kept)."""
    nested: dict[str, Any] = collections.OrderedDict()
    for key, value in flat.items():
        parts = key.split(separator)
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, collections.OrderedDict())
            if not isinstance(node, dict):
                raise ValueError(f"observation {key!r} collides with a non-nested observation {part!r}")
        node[parts[-1]] = value
    return nested


class ComposerWrapper(DMControlWrapper):
    """A ``DMControlWrapper`` for ``dm_control.composer.Environment``."""

    def _check_kwargs(self, kwargs: dict) -> None:
        env = kwargs.get("env")
        if env is None:
            raise TypeError("ComposerWrapper needs an `env` (a dm_control.composer.Environment)")
        if not isinstance(env, composer.Environment):
            raise TypeError(f"env must be a dm_control.composer.Environment, got {type(env).__name__}")

    def _build_env(self, env: composer.Environment, _seed: int | None = None, **kwargs) -> composer.Environment:
        if kwargs.get("from_pixels"):
            raise ValueError("ComposerWrapper renders through `env.render()`; from_pixels is not supported")
        self.from_pixels = False
        self.pixels_only = False
        return env

    def _make_specs(self, env: composer.Environment) -> None:
        super()._make_specs(env)
        # Re-convert the observation spec with composer's "entity/name" keys nested.
        self.observation_spec = _dmcontrol_to_torchrl_spec_transform(
            nest_by_separator(self._env.observation_spec()), device=self.device
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # composer hands this RandomState to every hook (task, entities, variations); the next
        # reset() draws from it, exactly as a composer env built with ``random_state=seed`` would.
        self._env._random_state = np.random.RandomState(seed)

    def _output_transform(self, timestep_tuple):
        observation, reward, terminated, truncated, done, info = super()._output_transform(timestep_tuple)
        return nest_by_separator(observation), reward, terminated, truncated, done, info

    @property
    def task(self) -> composer.Task:
        """The wrapped composer task."""
        return self._env.task

    @property
    def physics(self):
        """The wrapped environment's physics."""
        return self._env.physics

    def render(self, height: int = 360, width: int = 640, camera_id: int | str = -1) -> np.ndarray:
        """An RGB frame of the scene (set ``MUJOCO_GL=egl`` on headless machines)."""
        return self._env.physics.render(height=height, width=width, camera_id=camera_id)

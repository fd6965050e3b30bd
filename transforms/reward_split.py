"""A scalar reward split into per-objective columns, as a TorchRL :class:`~torchrl.envs.Transform`.

Multi-critic PPO variants (advantage mixing, :class:`losses.AdvantageMixingPPOLoss`) estimate one
value and one advantage per objective, e.g. locomotion and arm reaching for a legged manipulator. An
env that logs its reward terms (``("reward_terms", name)`` entries) and sums them into ``"reward"``
gets those columns from :class:`RewardSplit`: each named objective is a weighted sum of some terms,
and one objective takes the rest of the reward, so the columns always add up to the env's reward
(whatever else the env does to it: clipping at zero, a termination penalty).

This module depends on torch, tensordict and torchrl only (no MuJoCo, no ``pamp``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["RewardSplit"]


class RewardSplit(Transform):
    """Writes ``out_key``: the reward split into one column per objective, in ``objectives`` order.

    ``objectives`` maps each objective's name to ``{term key: coefficient}`` (the column is
    ``sum_k coefficient_k * term_k``, each term an entry with a trailing dimension of 1 beside the
    reward); at most one objective may map to ``None``: the remainder, ``reward`` minus the other
    columns. The coefficients are the env's own weights of those terms in its reward (times its time
    step where the env scales by it). With a remainder the columns add up to the env's reward whatever
    else the env does to it; with every objective explicit they add up to the weighted sum of the
    terms, before any clipping of the reward (a clip at zero would otherwise hand the remainder minus
    the other columns on the clipped steps).

    Inside a :class:`~torchrl.envs.TransformedEnv` the split is an observation of the next step
    (zeros at reset, as :class:`~torchrl.envs.RewardSum` does for its running sum); called on a
    tensordict (``transform(data["next"])``) it splits that tensordict's reward in place.
    """

    def __init__(
        self,
        objectives: Mapping[str, Mapping[NestedKey, float] | None],
        *,
        reward_key: NestedKey = "reward",
        out_key: NestedKey = "objective_reward",
    ) -> None:
        """Checks ``objectives`` (at least two, exactly one remainder, finite coefficients, no term twice)."""
        if not isinstance(objectives, Mapping) or len(objectives) < 2:
            raise ValueError(f"RewardSplit needs a mapping of at least two objectives, got {objectives!r}")
        remainders = [name for name, terms in objectives.items() if terms is None]
        if len(remainders) > 1:
            raise ValueError(f"RewardSplit: at most one objective takes the rest of the reward (maps to None); "
                             f"got {remainders} of {list(objectives)}")
        self._objectives: dict[str, dict[NestedKey, float] | None] = {}
        seen: dict[NestedKey, str] = {}
        for name, terms in objectives.items():
            if terms is None:
                self._objectives[name] = None
                continue
            if not isinstance(terms, Mapping) or not terms:
                raise ValueError(f"RewardSplit: objective {name!r} needs a non-empty mapping of terms to "
                                 f"coefficients, got {terms!r}")
            checked: dict[NestedKey, float] = {}
            for key, coefficient in terms.items():
                key = unravel_key(key)
                if key in seen:
                    raise ValueError(f"RewardSplit: term {key!r} is in objectives {seen[key]!r} and {name!r}")
                if isinstance(coefficient, bool) or not isinstance(coefficient, (int, float)) \
                        or not math.isfinite(coefficient):
                    raise ValueError(f"RewardSplit: objective {name!r}, term {key!r}: coefficient {coefficient!r} "
                                     f"must be a finite number")
                seen[key] = name
                checked[key] = float(coefficient)
            self._objectives[name] = checked
        self.reward_key, self.out_key = unravel_key(reward_key), unravel_key(out_key)
        super().__init__(in_keys=[self.reward_key, *seen], out_keys=[self.out_key])

    @property
    def names(self) -> tuple[str, ...]:
        """The objectives, in column order."""
        return tuple(self._objectives)

    def split(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The columns ``[..., num_objectives]`` of ``tensordict``'s reward (which holds the terms beside it)."""
        reward = self._entry(tensordict, self.reward_key)
        if reward.ndim == 0 or reward.shape[-1] != 1:
            raise ValueError(f"RewardSplit: the reward {self.reward_key!r} has shape {tuple(reward.shape)}, expected "
                             "a trailing dimension of 1")
        columns = {
            name: sum(coefficient * self._term(tensordict, key, name, reward.shape) for key, coefficient in terms.items())
            for name, terms in self._objectives.items() if terms is not None
        }
        for name in (name for name, terms in self._objectives.items() if terms is None):
            columns[name] = reward - sum(columns.values())
        return torch.cat([columns[name].to(reward.dtype) for name in self._objectives], dim=-1)

    @staticmethod
    def _entry(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"RewardSplit: the tensordict has no entry {key!r} "
                           f"(keys: {sorted(tensordict.keys(True, True), key=str)})")
        return value

    @classmethod
    def _term(cls, tensordict: TensorDictBase, key: NestedKey, objective: str, reward_shape: torch.Size) -> torch.Tensor:
        term = cls._entry(tensordict, key)
        if term.shape != reward_shape:  # (B,) against (B, 1) would broadcast to (B, B)
            raise ValueError(f"RewardSplit: objective {objective!r}, term {key!r} has shape {tuple(term.shape)}, "
                             f"the reward {tuple(reward_shape)}")
        return term

    def _reward_spec(self):
        """The parent env's spec of the reward (the split's shape, dtype and device follow it)."""
        if self.parent is None:
            raise RuntimeError(f"RewardSplit: {self.out_key!r}'s spec comes from the env's reward spec; append the "
                               "transform to a TransformedEnv first (on collected data call it directly)")
        return self.parent.full_reward_spec[self.reward_key]

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.out_key, self.split(tensordict))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Splits ``tensordict``'s reward in place (outside an env: collected ``data["next"]``)."""
        return self._call(tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reward_spec = self._reward_spec()
        zeros = torch.zeros((*tensordict_reset.batch_size, len(self._objectives)), dtype=reward_spec.dtype,
                            device=tensordict_reset.device)
        return tensordict_reset.set(self.out_key, zeros)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds the ``[*batch, num_objectives]`` split, with the reward's dtype and device."""
        reward_spec = self._reward_spec()
        observation_spec[self.out_key] = Unbounded(
            shape=(*reward_spec.shape[:-1], len(self._objectives)), dtype=reward_spec.dtype, device=reward_spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(objectives={self._objectives}, out_key={self.out_key!r})"

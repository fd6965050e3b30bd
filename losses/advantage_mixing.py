"""Advantage mixing for PPO: one clipped ratio per action group, each driven mostly by its own objective.

A legged manipulator's legs and arm act on one reward. With a single PPO ratio every action dimension
is credited with the advantage of the whole reward, so the arm's joints learn from a signal dominated
by locomotion noise. Advantage mixing (Fu, Cheng and Pathak, *Deep Whole-Body Control*, CoRL 2022)
gives each objective its own value estimate and advantage, and each action group its own clipped
ratio, weighted by its own objective's advantage plus ``beta`` times the others'. ``beta`` grows to 1
during training, where every group sees the advantage of the whole reward again.

* :class:`MultiObjectiveGAE` -- TorchRL's :class:`~torchrl.objectives.value.GAE` over a reward and a
  value with one column per objective (the done flags are shared).
* :class:`AdvantageMixingPPOLoss` -- :class:`~torchrl.objectives.ClipPPOLoss` with per-group ratios and
  mixed advantages; its critic outputs one value per objective.

The module depends on torch, tensordict and torchrl only (no MuJoCo, no ``pamp``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

__all__ = ["AdvantageMixingPPOLoss", "MultiObjectiveGAE", "per_dimension_log_prob"]


class MultiObjectiveGAE(GAE):
    """GAE on a reward and a value of shape ``[..., num_objectives]``, one estimate per column.

    TorchRL's GAE wants the done and terminated flags shaped like the reward; an env's are
    ``[..., 1]``. This estimator broadcasts them over the objectives on a shallow copy of the input and
    writes the advantage, value target and values back into the input.
    """

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        """Writes ``[..., num_objectives]`` advantages and value targets into ``tensordict``."""
        keys = self.tensor_keys
        reward = tensordict.get(("next", keys.reward))
        view = tensordict.copy()
        next_view = view.get("next").copy()
        for key in (keys.done, keys.terminated):
            flag = next_view.get(key)
            if flag.shape != reward.shape:
                if flag.shape[-1] != 1:
                    raise ValueError(f"MultiObjectiveGAE: ('next', {key!r}) has shape {tuple(flag.shape)}; "
                                     f"it must end in 1 or match the reward's {tuple(reward.shape)}")
                next_view.set(key, flag.expand(reward.shape))
        view.set("next", next_view)
        super().forward(view, *args, **kwargs)
        written = [keys.advantage, keys.value_target, keys.value, ("next", keys.value)]
        tensordict.update(view.select(*written, strict=False))
        return tensordict


def per_dimension_log_prob(distribution: D.Distribution, action: torch.Tensor) -> torch.Tensor:
    """Per-action-dimension log-densities ``[..., action_size]`` of ``action``, up to action-only terms.

    Unwraps transformed distributions (``TanhNormal``: tanh, then a fixed affine map into the action
    box) to their factorized base (an ``Independent`` over one action dimension), maps ``action`` back
    to the base's space and returns the base's elementwise log-density there. The transforms'
    log-Jacobians are left out: they depend on the action alone, so they cancel in any ratio of two
    such distributions at the same action, which is all PPO needs.
    """
    base, value = distribution, action
    while isinstance(base, D.TransformedDistribution):
        for transform in reversed(base.transforms):
            value = transform.inv(value)
        base = base.base_dist
    if isinstance(base, D.Independent):
        if base.reinterpreted_batch_ndims != 1:
            raise TypeError(f"per_dimension_log_prob: an Independent over {base.reinterpreted_batch_ndims} "
                            f"dimensions; only one (the action dimension) is supported")
        base = base.base_dist
    if base.event_shape != torch.Size([]):
        raise TypeError(f"per_dimension_log_prob: the base distribution {type(base).__name__} has event shape "
                        f"{tuple(base.event_shape)}; it must factorize over the action dimensions")
    return base.log_prob(value)


class AdvantageMixingPPOLoss(ClipPPOLoss):
    """``ClipPPOLoss`` with one clipped ratio per action group and mixed per-objective advantages.

    ``action_groups[g]`` lists the action dimensions (last axis) of group ``g``, whose own objective
    is column ``g`` of the advantage and of the critic's value (``[..., num_groups]``, e.g. from
    :class:`MultiObjectiveGAE`); together the groups cover every action dimension. Group ``g`` is
    weighted by ``A_g + beta * sum_{o != g} A_o`` and its ratio is ``pi(a_g | s) / pi_behaviour(a_g | s)``
    over its own dimensions. The surrogates of the groups add up (so each group's gradient has the scale
    of plain PPO's). With ``normalize_advantage`` (per minibatch) ``standardize`` says what is
    standardized:

    * ``"groups"`` (the default): the mixed advantages, each group's column. At ``beta = 1`` every group
      is weighted by plain PPO's standardized advantage of the summed reward; at ``beta = 0`` by its own
      objective's, standardized.
    * ``"objectives"``: each objective's advantage before the mix. The objectives then weigh alike
      whatever their reward scales: at ``beta = 1`` a group sees ``A_1 / std_1 + A_2 / std_2``, which
      favours the objective of smaller spread over the summed reward (identical to ``"groups"`` at 0).

    The behaviour policy's per-group log-probabilities come from ``sample_group_log_prob``
    (``[..., num_groups]``; :meth:`group_log_prob` of the collecting policy's distribution parameters);
    where the input lacks it they are computed from the input's distribution parameters, which must
    then be the collecting policy's (an on-policy batch). The critic loss and value clipping act on every
    column (the loss is their mean: each objective's critic term weighs half of a one-value critic's with two
    objectives); ``delay_actor``, ``max_importance_ratio`` and ``advantage_norm`` are not supported.
    """

    #: What ``normalize_advantage`` standardizes (see the class docstring).
    STANDARDIZE_MODES = ("groups", "objectives")

    @dataclasses.dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """Keys of :class:`ClipPPOLoss` plus ``sample_group_log_prob``."""

        sample_group_log_prob: NestedKey = "sample_group_log_prob"

    default_keys = _AcceptedKeys

    def __init__(self, actor_network, critic_network, *, action_groups: Sequence[Sequence[int]],
                 beta: float = 0.0, standardize: str = "groups", **kwargs) -> None:
        """``action_groups``: disjoint, non-empty lists of action dimensions, one per objective."""
        if standardize not in self.STANDARDIZE_MODES:
            raise ValueError(f"standardize={standardize!r}; valid: {list(self.STANDARDIZE_MODES)}")
        for unsupported in ("normalize_advantage_exclude_dims", "delay_actor", "max_importance_ratio", "advantage_norm"):
            if kwargs.get(unsupported) not in (None, False, ()):
                raise ValueError(f"AdvantageMixingPPOLoss does not support {unsupported}={kwargs[unsupported]!r}")
            kwargs.pop(unsupported, None)
        if kwargs.get("reduction") not in (None, "mean"):
            raise ValueError(f"AdvantageMixingPPOLoss needs reduction='mean', got {kwargs['reduction']!r}")
        groups = [[int(i) for i in group] for group in action_groups]
        flat = [i for group in groups for i in group]
        if len(groups) < 2 or any(not group for group in groups) or len(set(flat)) != len(flat) or min(flat) < 0:
            raise ValueError(f"action_groups={action_groups!r}: need at least two disjoint, non-empty lists of "
                             f"non-negative action dimensions")
        # Standardize each objective's column on its own (TorchRL: the excluded dims keep separate statistics).
        super().__init__(actor_network, critic_network, normalize_advantage_exclude_dims=(-1,), **kwargs)
        self.action_groups = groups
        self.standardize = standardize
        self.register_buffer("_beta", torch.zeros(()))
        self.set_beta(beta)

    @property
    def num_groups(self) -> int:
        """Action groups (= objectives)."""
        return len(self.action_groups)

    @property
    def beta(self) -> float:
        """The weight of the other objectives' advantages in each group's."""
        return float(self._beta)

    def set_beta(self, beta: float) -> None:
        """Sets ``beta`` (in [0, 1]); a curriculum raises it from ~0 to 1 over training."""
        if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta={beta!r} must be a number in [0, 1]")
        self._beta.fill_(float(beta))

    def mixing_matrix(self, device: torch.device | str | None = None) -> torch.Tensor:
        """``M[g, o]``: the weight of objective ``o``'s advantage in group ``g``'s."""
        eye = torch.eye(self.num_groups, device=device)
        return eye + self._beta.to(eye.device) * (1.0 - eye)

    def group_log_prob(self, distribution: D.Distribution, action: torch.Tensor) -> torch.Tensor:
        """Per-group log-probabilities ``[..., num_groups]`` of ``action`` (up to action-only terms)."""
        per_dimension = per_dimension_log_prob(distribution, action)
        covered = sorted(i for group in self.action_groups for i in group)
        if covered != list(range(per_dimension.shape[-1])):
            raise ValueError(f"action_groups={self.action_groups} must cover the action's dimensions "
                             f"0..{per_dimension.shape[-1] - 1} exactly (a dimension in no group gets no gradient)")
        return torch.stack([per_dimension[..., group].sum(-1) for group in self.action_groups], dim=-1)

    def behaviour_group_log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """:meth:`group_log_prob` of the distribution built from ``tensordict``'s parameters (no network call)."""
        with torch.no_grad():
            distribution = self.actor_network.build_dist_from_params(tensordict)
            return self.group_log_prob(distribution, tensordict.get(self.tensor_keys.action))

    def _maybe_normalize_advantage(self, advantage: torch.Tensor, tensordict: TensorDictBase, *,
                                   update_norm: bool) -> torch.Tensor:
        if advantage.shape[-1] != self.num_groups:
            raise ValueError(f"AdvantageMixingPPOLoss: the advantage {self.tensor_keys.advantage!r} has shape "
                             f"{tuple(advantage.shape)}; its last dimension must be the {self.num_groups} objectives")
        mixing = self.mixing_matrix(advantage.device).to(advantage.dtype)
        if self.standardize == "objectives":
            advantage = super()._maybe_normalize_advantage(advantage, tensordict, update_norm=update_norm) @ mixing.T
        else:
            advantage = super()._maybe_normalize_advantage(advantage @ mixing.T, tensordict, update_norm=update_norm)
        # x num_groups: ClipPPOLoss averages the objective over groups too; the groups' surrogates should add.
        return advantage * self.num_groups

    def _log_weight(self, tensordict: TensorDictBase, adv_shape: torch.Size):
        # Before the current policy runs: it writes its own distribution parameters into the tensordict.
        behaviour = tensordict.get(self.tensor_keys.sample_group_log_prob, None)
        if behaviour is None:
            behaviour = self.behaviour_group_log_prob(tensordict)
        if behaviour.requires_grad:
            raise RuntimeError(f"{self.tensor_keys.sample_group_log_prob!r} requires grad")
        _, distribution, _ = self._get_cur_log_prob(tensordict)
        current = self.group_log_prob(distribution, tensordict.get(self.tensor_keys.action))
        log_weight = current - behaviour
        kl_approx = -log_weight.sum(-1, keepdim=True)
        return log_weight, distribution, kl_approx, None

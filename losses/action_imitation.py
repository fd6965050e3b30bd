"""Action imitation: pull some of a policy's deterministic actions towards a teacher's, next to PPO.

A scaffold that acts for the policy (stage 1's arm IK, ``LocomotionConfig.arm_ik_share``) leaves the policy's own
actions little gradient while it acts: the joints go mostly where the scaffold sends them, whatever the policy's
actions are. This loss adds one. It is the mean squared distance between the policy's deterministic action (its
distribution's ``deterministic_sample``: for a ``TanhNormal``, ``tanh(loc)`` mapped into the box) on the chosen
action dimensions and a teacher's action stored in the batch, times ``coeff``; it is added to ``ClipPPOLoss``'s
losses before the backward pass, through the same actor parameters and optimizer.

The module depends on torch, tensordict and torchrl only (no MuJoCo, no ``pamp``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey

from losses.weighted import WeightedAuxiliaryLoss, check_coeff

__all__ = ["ActionImitationLoss", "check_coeff"]


class ActionImitationLoss(WeightedAuxiliaryLoss):
    """``coeff`` x the mean squared error between a policy's deterministic actions (some dimensions) and a target.

    Args:
        actor_network: the PPO actor (a probabilistic actor whose distribution has ``deterministic_sample``);
            the loss runs it on the batch, so its gradient reaches the very parameters PPO trains.
        action_dims: the action dimensions imitated, in the order of the target's last axis.
        coeff: the loss's weight (>= 0); :meth:`set_coeff` anneals it between updates.

    Reads ``target_action`` (``[..., len(action_dims)]``) and the actor's inputs; returns
    ``loss_action_imitation`` and, for logging, the root-mean-square action error ``action_imitation_rmse``.

    The actor is held as is (not as functional parameters): ``parameters()`` are then the actor's own, which the
    PPO loss's optimizer already updates. Do not add them to an optimizer a second time.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads; change them with :meth:`set_keys`.

        Attributes:
            target_action: the teacher's actions on ``action_dims``. Default ``"target_action"``.
        """

        target_action: NestedKey = "target_action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, action_dims: Sequence[int],
                 coeff: float = 1.0) -> None:
        """Imitates ``action_dims`` of ``actor_network``'s actions with weight ``coeff``."""
        super().__init__()
        dims = list(action_dims)
        if not all(isinstance(dim, int) and not isinstance(dim, bool) for dim in dims):
            raise TypeError(f"action_dims={dims!r} must be ints")
        if not dims or len(set(dims)) != len(dims) or min(dims) < 0:
            raise ValueError(f"action_dims={list(action_dims)!r} must be distinct, non-negative and not empty")
        self.actor_network = actor_network
        self.register_buffer("_action_dims", torch.tensor(dims, dtype=torch.long))
        self.set_coeff(coeff)

    @property
    def in_keys(self) -> list[NestedKey]:
        """The actor's inputs and the target."""
        return [*self.actor_network.in_keys, self.tensor_keys.target_action]

    @property
    def out_keys(self) -> list[str]:
        """The loss and its logged error."""
        return ["loss_action_imitation", "action_imitation_rmse"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The weighted loss (differentiable through the actor) and the unweighted RMSE (detached)."""
        target = tensordict.get(self.tensor_keys.target_action)
        actions = self.actor_network.get_dist(tensordict.select(*self.actor_network.in_keys)).deterministic_sample
        if int(self._action_dims.max()) >= actions.shape[-1]:
            raise ValueError(f"action_dims={self._action_dims.tolist()} exceed the policy's "
                             f"{actions.shape[-1]} action dimensions")
        expected = (*actions.shape[:-1], self._action_dims.numel())
        if tuple(target.shape) != expected:
            raise ValueError(f"{self.tensor_keys.target_action!r} has shape {tuple(target.shape)}, expected {expected} "
                             f"(the batch's, then one entry per action dimension in action_dims)")
        squared_error = (actions.index_select(-1, self._action_dims) - target.to(actions.dtype)).pow(2).mean()
        return TensorDict(
            loss_action_imitation=self._coeff * squared_error,
            action_imitation_rmse=squared_error.detach().sqrt(),
            batch_size=[],
        )

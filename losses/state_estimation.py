"""State estimation: a supervised regression loss for an estimator that feeds a policy, next to PPO.

A blind locomotion policy does not observe its own linear velocity, yet its reward tracks one; it can only learn an
average gait per command, which overshoots on easy ground and undershoots on hard ground. An estimator (an MLP on the
policy's observation) trained to regress a privileged quantity of the simulator (the trunk's velocity) gives the
policy that signal, as in concurrent state estimation (Ji et al., 2022, "Concurrent Training of a Control Policy and
a State Estimator for Dynamic and Robust Legged Locomotion"). This loss is the regression: ``coeff`` times the mean
squared error between the estimator's output and the privileged target stored in the batch. It is added to
``ClipPPOLoss``'s losses before the backward pass; the policy reads the estimate detached, so PPO's gradient never
reaches the estimator and this loss's never reaches the policy.

The module depends on torch, tensordict and torchrl only (no MuJoCo, no ``pamp``).
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from losses.weighted import WeightedAuxiliaryLoss

__all__ = ["StateEstimationLoss"]


class StateEstimationLoss(WeightedAuxiliaryLoss):
    """``coeff`` x the mean squared error between an estimator's output and a privileged target in the batch.

    Args:
        estimator: a TensorDict module that reads its ``in_keys`` (the policy's observation, say) and writes the
            ``estimate`` key; the loss runs it on the batch, so its gradient reaches the estimator's own parameters.
            Typically a subsequence of the actor (``TensorDictSequential.select_subsequence``), sharing its modules.
        coeff: the loss's weight (>= 0).

    Reads the estimator's inputs and ``target`` (the estimate's shape); returns ``loss_state_estimation`` and, for
    logging, the root-mean-square error ``state_estimation_rmse`` and the mean absolute error per estimated entry
    ``state_estimation_mae`` (both detached).

    The estimator is held as is (not as functional parameters): ``parameters()`` are the estimator's own. When it is
    part of the PPO actor, the PPO loss's optimizer already updates them: do not add them a second time.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads; change them with :meth:`set_keys`.

        Attributes:
            estimate: what the estimator writes. Default ``"estimated_state"``.
            target: the privileged quantity it regresses. Default ``"target_state"``.
        """

        estimate: NestedKey = "estimated_state"
        target: NestedKey = "target_state"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, estimator: TensorDictModuleBase, coeff: float = 1.0) -> None:
        """Regresses ``estimator``'s output on the batch's target with weight ``coeff``."""
        super().__init__()
        if not isinstance(estimator, TensorDictModuleBase):
            raise TypeError(f"estimator must be a TensorDict module, got {type(estimator).__name__}")
        self.estimator = estimator
        self.set_coeff(coeff)

    @property
    def in_keys(self) -> list[NestedKey]:
        """The estimator's inputs and the target."""
        return [*self.estimator.in_keys, self.tensor_keys.target]

    @property
    def out_keys(self) -> list[str]:
        """The loss and its logged errors."""
        return ["loss_state_estimation", "state_estimation_rmse", "state_estimation_mae"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The weighted loss (differentiable through the estimator) and the unweighted errors (detached)."""
        if self.tensor_keys.estimate not in self.estimator.out_keys:
            raise KeyError(f"the estimator writes {self.estimator.out_keys}, not the estimate key "
                           f"{self.tensor_keys.estimate!r} (set it with set_keys(estimate=...))")
        estimate = self.estimator(tensordict.select(*self.estimator.in_keys)).get(self.tensor_keys.estimate)
        target = tensordict.get(self.tensor_keys.target)
        if target.shape != estimate.shape:
            raise ValueError(f"{self.tensor_keys.target!r} has shape {tuple(target.shape)}, the estimate "
                             f"{self.tensor_keys.estimate!r} {tuple(estimate.shape)}")
        error = estimate - target.to(estimate.dtype)
        squared_error = error.pow(2).mean()
        return TensorDict(
            loss_state_estimation=self._coeff * squared_error,
            state_estimation_rmse=squared_error.detach().sqrt(),
            state_estimation_mae=error.detach().abs().reshape(-1, error.shape[-1]).mean(0),
            batch_size=[],
        )

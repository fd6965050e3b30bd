"""What pamp's losses beside PPO share: a weight (set between updates) and the parameters of a module they run as is.

The module depends on torch and torchrl only (no MuJoCo, no ``pamp``).
"""

from __future__ import annotations

import math

from torchrl.objectives import LossModule

__all__ = ["WeightedAuxiliaryLoss", "check_coeff"]


def check_coeff(coeff: object, name: str = "coeff") -> None:
    """Raises ValueError naming ``name`` unless ``coeff`` is a finite real number (not a bool) >= 0."""
    if isinstance(coeff, bool) or not isinstance(coeff, (int, float)) or not (0 <= coeff < math.inf):
        raise ValueError(f"{name}={coeff!r} must be a finite number >= 0")


class WeightedAuxiliaryLoss(LossModule):
    """A loss added to PPO's with a weight ``coeff`` (>= 0), running a module of the PPO actor with its own parameters.

    Not functional: ``parameters()`` are the module's own, which the PPO loss's optimizer already updates (do not add
    them to an optimizer a second time). Subclasses call :meth:`set_coeff` in ``__init__``.
    """

    @property
    def functional(self) -> bool:
        """False: the loss runs its module with the module's own parameters (see the class docstring)."""
        return False

    @property
    def coeff(self) -> float:
        """The loss's current weight."""
        return self._coeff

    def set_coeff(self, coeff: float) -> None:
        """Sets the weight of the next forward passes (>= 0, finite)."""
        check_coeff(coeff)
        self._coeff = float(coeff)

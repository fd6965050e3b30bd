"""Partial AMP: a least-squares AMP discriminator and its TorchRL loss module.

* :class:`AMPDiscriminator` -- an MLP D(phi(s), phi(s')) with an input normaliser fitted once on
  reference data (its mean/std are buffers, saved in the ``state_dict``).
* :class:`PartialAMPLoss` -- a :class:`~torchrl.objectives.LossModule` with the paper's objective

  .. math::

      \\min_\\psi\\; E_{ref}[(D - 1)^2] + E_{\\pi}[(D + 1)^2] + \\frac{w_{gp}}{2} E_{ref}[\\lVert\\nabla D\\rVert^2],

  the style reward :math:`r_{style} = \\max(0, 1 - 0.25 (D - 1)^2)` and the reward combiner
  :math:`r = w_{task} r_{task} + w_{style} r_{style}` (paper weights 1.0 and 1.75).

The "partial" part lives in the projection phi (see ``transforms.StateProjection``); this module
only sees projected states and works for any TorchRL project.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.objectives.common import LossModule

from losses.reference_storage import ReferenceTransitions, check_projection_spec, normalize_projection_spec

__all__ = ["AMPDiscriminator", "PartialAMPLoss", "least_squares_style_reward", "GRADIENT_PENALTY_MODES"]

#: ``"input"``: gradient w.r.t. the (normalised) discriminator input, as in AMP (Peng et al. 2021)
#: and the R1 penalty of Mescheder et al. 2018. ``"parameter"``: gradient w.r.t. the
#: discriminator parameters, as the partial-AMP paper's text states.
GRADIENT_PENALTY_MODES = ("input", "parameter")

# Default discriminator widths: AMP (Peng et al. 2021) uses two hidden layers of 1024 and 512 ReLU units.
_AMP_HIDDEN_SIZES = (1024, 512)


def least_squares_style_reward(discriminator_output: torch.Tensor) -> torch.Tensor:
    """``max(0, 1 - 0.25 (D - 1)^2)``: 1 at D = 1 (reference-like), 0 for D <= -1 or D >= 3."""
    return torch.clamp(1.0 - 0.25 * (discriminator_output - 1.0) ** 2, min=0.0)


class AMPDiscriminator(nn.Module):
    """MLP discriminator on a projected transition (phi(s), phi(s')) with a fitted input normaliser.

    Args:
        state_dim: length of phi(s); the network input is ``2 * state_dim``.

    Keyword Args:
        hidden_sizes: hidden layer widths (AMP default ``(1024, 512)``).
        activation_class: parameter-free activation between layers (default ``nn.ReLU``).
        projection_spec: the ``StateProjection.spec`` of phi; saved in the ``state_dict`` and
            checked against reference data.
        min_std: floor on the fitted std, so a feature constant in the reference data does not
            divide by zero.

    The normaliser standardises phi(s) and phi(s') with the same per-feature mean/std (both
    halves come from the same state distribution). It is fitted once, on raw reference data, by
    :meth:`fit_normalizer`; :meth:`forward` always receives raw projected states and normalises
    them itself, so data is never normalised twice and the statistics never move during training.
    """

    def __init__(
        self,
        state_dim: int,
        *,
        hidden_sizes: Sequence[int] = _AMP_HIDDEN_SIZES,
        activation_class: type[nn.Module] = nn.ReLU,
        projection_spec: Mapping[str, Any] | None = None,
        min_std: float = 1e-3,
    ) -> None:
        super().__init__()
        if not isinstance(state_dim, int) or state_dim <= 0:
            raise ValueError(f"state_dim must be a positive int, got {state_dim!r}")
        hidden_sizes = tuple(int(h) for h in hidden_sizes)
        if any(h <= 0 for h in hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive, got {hidden_sizes}")
        if min_std <= 0:
            raise ValueError(f"min_std must be positive, got {min_std}")
        self.activation = activation_class()
        if any(True for _ in self.activation.parameters()):
            # The parameter gradient penalty counts Linear parameters only.
            raise ValueError(f"activation_class {activation_class.__name__} has parameters; use a parameter-free one")
        self.state_dim = state_dim
        self.hidden_sizes = hidden_sizes
        self.min_std = float(min_std)
        widths = (2 * state_dim, *hidden_sizes)
        self.hidden_layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(widths[:-1], widths[1:]))
        self.output_layer = nn.Linear(widths[-1], 1)
        self.register_buffer("normalizer_mean", torch.zeros(state_dim))
        self.register_buffer("normalizer_std", torch.ones(state_dim))
        self.register_buffer("normalizer_fitted", torch.tensor(False))
        self.projection_spec = None if projection_spec is None else normalize_projection_spec(projection_spec)
        if self.projection_spec is not None and self.projection_spec["out_size"] != state_dim:
            raise ValueError(
                f"projection_spec out_size {self.projection_spec['out_size']} differs from state_dim {state_dim}"
            )

    # ------------------------------------------------------------------ normaliser

    @torch.no_grad()
    def fit_normalizer(self, reference: ReferenceTransitions | torch.Tensor, *, refit: bool = False) -> None:
        """Sets the normaliser mean/std from *raw* reference states (a ReferenceTransitions or ``(N, state_dim)``).

        A :class:`ReferenceTransitions` is read whole (:meth:`ReferenceTransitions.all_states`), memory-mapped data
        included: for a data set larger than memory pass a random subset as a tensor instead.
        """
        if bool(self.normalizer_fitted) and not refit:
            raise RuntimeError(
                "the normaliser is already fitted; it is fitted once on raw reference data "
                "(pass refit=True to replace the statistics on purpose)"
            )
        if isinstance(reference, ReferenceTransitions):
            if self.projection_spec is not None:
                check_projection_spec(self.projection_spec, reference.projection_spec, context="fit_normalizer")
            states = reference.all_states()
        elif isinstance(reference, torch.Tensor):
            states = reference
        else:
            raise TypeError(f"fit_normalizer needs ReferenceTransitions or a Tensor, got {type(reference).__name__}")
        if states.ndim != 2 or states.shape[-1] != self.state_dim:
            raise ValueError(f"reference states have shape {tuple(states.shape)}, expected (N, {self.state_dim})")
        if states.shape[0] < 2:
            raise ValueError(f"need at least 2 reference states to fit the normaliser, got {states.shape[0]}")
        states = states.to(self.normalizer_mean)
        # In-place copies keep the buffers shared with a loss module's functional parameters.
        self.normalizer_mean.copy_(states.mean(0))
        self.normalizer_std.copy_(states.std(0, correction=0).clamp_min(self.min_std))
        self.normalizer_fitted.fill_(True)

    def normalize(self, state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """The network input: standardised ``cat(phi(s), phi(s'))``, shape ``(..., 2 * state_dim)``."""
        if not bool(self.normalizer_fitted):
            raise RuntimeError("AMPDiscriminator: call fit_normalizer(reference_data) before using the discriminator")
        for name, value in (("state", state), ("next_state", next_state)):
            if value.ndim == 0 or value.shape[-1] != self.state_dim:
                raise ValueError(
                    f"AMPDiscriminator: {name} has shape {tuple(value.shape)}, expected (..., {self.state_dim})"
                )
        if state.shape != next_state.shape:
            raise ValueError(
                f"state shape {tuple(state.shape)} differs from next_state shape {tuple(next_state.shape)}"
            )
        x = torch.cat([state, next_state], dim=-1)
        mean = self.normalizer_mean.repeat(2)
        std = self.normalizer_std.repeat(2)
        return (x - mean) / std

    # ------------------------------------------------------------------ network

    def score(self, normalized_input: torch.Tensor) -> torch.Tensor:
        """D on an already-normalised input (see :meth:`normalize`), shape ``(..., 1)``."""
        return self._layer_pass(normalized_input)[0]

    def forward(self, state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """D(phi(s), phi(s')) from raw projected states, shape ``(..., 1)``."""
        return self.score(self.normalize(state, next_state))

    def input_gradient_sq_norm(self, state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """Per-sample ``||dD/dx||^2`` w.r.t. the *normalised* input x (differentiable), shape ``(...,)``."""
        # Penalise the gradient on the input the network actually sees: a gradient taken w.r.t.
        # raw states would be scaled by 1/std per feature and weight features unevenly.
        x = self.normalize(state, next_state).detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(self.score(x).sum(), x, create_graph=True)
        return grad.pow(2).sum(-1)

    def parameter_gradient_sq_norm(self, state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """Per-sample ``||dD/dpsi||^2`` over all network parameters (differentiable), shape ``(...,)``."""
        # For a Linear layer z = W a + b the per-sample gradient is dD/dW = delta a^T and dD/db = delta
        # with delta = dD/dz, so ||dD/dW||^2 + ||dD/db||^2 = ||delta||^2 (||a||^2 + 1). One backward
        # pass gives every delta (samples are independent), avoiding per-sample parameter copies.
        output, layer_inputs, layer_outputs = self._layer_pass(self.normalize(state, next_state))
        deltas = torch.autograd.grad(output.sum(), layer_outputs, create_graph=True)
        return sum(
            delta.pow(2).sum(-1) * (layer_input.pow(2).sum(-1) + 1.0)
            for delta, layer_input in zip(deltas, layer_inputs)
        )

    def _layer_pass(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        layer_inputs, layer_outputs = [], []
        for layer in self.hidden_layers:
            layer_inputs.append(x)
            z = layer(x)
            layer_outputs.append(z)
            x = self.activation(z)
        layer_inputs.append(x)
        output = self.output_layer(x)
        layer_outputs.append(output)
        return output, layer_inputs, layer_outputs

    # ------------------------------------------------------------------ TorchRL glue

    def as_tensordict_module(
        self,
        in_keys: Sequence[NestedKey] = ("amp_state", ("next", "amp_state")),
        out_key: NestedKey = "discriminator_output",
    ) -> TensorDictModule:
        """This discriminator as a :class:`~tensordict.nn.TensorDictModule` reading ``(phi(s), phi(s'))``."""
        if len(in_keys) != 2:
            raise ValueError(f"the discriminator reads two keys (phi(s), phi(s')), got in_keys={list(in_keys)}")
        return TensorDictModule(self, in_keys=list(in_keys), out_keys=[out_key])

    def get_extra_state(self) -> dict[str, Any]:
        """Saves the projection spec with the weights."""
        return {"projection_spec": None if self.projection_spec is None else json.dumps(self.projection_spec)}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Checks that a loaded checkpoint was trained on the same projection."""
        stored = state.get("projection_spec")
        stored = None if stored is None else json.loads(stored)
        if self.projection_spec is not None and stored is not None:
            check_projection_spec(self.projection_spec, stored, context="loading discriminator state_dict")
        if self.projection_spec is None:
            self.projection_spec = stored


class PartialAMPLoss(LossModule):
    r"""Least-squares (partial) AMP discriminator loss with style reward and reward combiner.

    Args:
        discriminator_network: an :class:`AMPDiscriminator`, or a
            :class:`~tensordict.nn.TensorDictModule` wrapping one (two in_keys, one out_key).

    Keyword Args:
        gradient_penalty_weight (float): :math:`w_{gp}`; the penalty is
            :math:`\frac{w_{gp}}{2} E_{ref}\lVert\nabla D\rVert^2`. Default ``10.0`` (AMP, Peng et al. 2021).
        gradient_penalty (str): ``"input"`` (default) or ``"parameter"``. ``"input"`` penalises the
            gradient w.r.t. the normalised discriminator input on reference transitions: the R1
            penalty of Mescheder et al. 2018 that AMP uses, for which they show local convergence
            of the adversarial game; it keeps D smooth around the reference data, so the style
            reward gives the policy a usable slope. ``"parameter"`` penalises the per-sample gradient
            w.r.t. the discriminator parameters, as the partial-AMP paper's text describes.
        output_weight_decay (float): weight of :math:`\lVert W_{out}\rVert^2` on the output layer
            (logit regularisation against a saturating discriminator; 0.05 in IsaacGymEnvs' AMP).
            Default ``0.0`` (the paper's objective).
        task_reward_weight (float): :math:`w_{task}`, default ``1.0`` (paper).
        style_reward_weight (float): :math:`w_{style}`, default ``1.75`` (paper).
        reduction (str): ``"none"`` | ``"mean"`` | ``"sum"``. Default ``"mean"``.

    The input tensordict holds policy transitions at ``amp_state`` / ``("next", "amp_state")``
    and a reference minibatch of the same batch size under ``"reference"`` (keys configurable
    with :meth:`set_keys`), e.g. ``batch.set("reference", reference.sample(len(batch)))``.
    The output holds ``loss_discriminator``, ``loss_gradient_penalty`` and
    ``loss_output_weight_decay`` (sum the ``loss_*`` entries to train) and detached diagnostics:
    ``d_reference_mean``, ``d_policy_mean``, ``discriminator_accuracy``, ``gradient_penalty``
    (unweighted), ``style_reward_mean``, ``style_reward_zero_fraction`` (share of policy
    transitions with D <= -1, i.e. a saturated discriminator) and ``output_weight_norm``.
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        Attributes:
            amp_state (NestedKey): phi(s) of policy transitions. Defaults to ``"amp_state"``.
            next_amp_state (NestedKey): phi(s') of policy transitions. Defaults to ``("next", "amp_state")``.
            reference_amp_state (NestedKey): phi(s) of reference transitions.
                Defaults to ``("reference", "amp_state")``.
            reference_next_amp_state (NestedKey): phi(s') of reference transitions.
                Defaults to ``("reference", "next", "amp_state")``.
            reward (NestedKey): the reward the advantage estimator reads; the task reward on input
                of :meth:`combine_rewards`, the combined reward on output. Defaults to ``("next", "reward")``.
            task_reward (NestedKey): where the task reward is kept. Defaults to ``("next", "task_reward")``.
            style_reward (NestedKey): where the style reward is written. Defaults to ``("next", "style_reward")``.
        """

        amp_state: NestedKey = "amp_state"
        next_amp_state: NestedKey = ("next", "amp_state")
        reference_amp_state: NestedKey = ("reference", "amp_state")
        reference_next_amp_state: NestedKey = ("reference", "next", "amp_state")
        reward: NestedKey = ("next", "reward")
        task_reward: NestedKey = ("next", "task_reward")
        style_reward: NestedKey = ("next", "style_reward")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    discriminator_network: TensorDictModule
    discriminator_network_params: TensorDictParams
    target_discriminator_network_params: TensorDictParams

    def __init__(
        self,
        discriminator_network: AMPDiscriminator | TensorDictModule,
        *,
        gradient_penalty_weight: float = 10.0,
        gradient_penalty: str = "input",
        output_weight_decay: float = 0.0,
        task_reward_weight: float = 1.0,
        style_reward_weight: float = 1.75,
        reduction: str | None = None,
    ) -> None:
        self._in_keys = None
        self._out_keys = None
        if reduction is None:
            reduction = "mean"
        if reduction not in ("none", "mean", "sum"):
            raise ValueError(f"reduction must be 'none', 'mean' or 'sum', got {reduction!r}")
        if gradient_penalty not in GRADIENT_PENALTY_MODES:
            raise ValueError(f"gradient_penalty must be one of {GRADIENT_PENALTY_MODES}, got {gradient_penalty!r}")
        for name, value in (
            ("gradient_penalty_weight", gradient_penalty_weight),
            ("output_weight_decay", output_weight_decay),
            ("task_reward_weight", task_reward_weight),
            ("style_reward_weight", style_reward_weight),
        ):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value >= 0:
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        super().__init__()
        if isinstance(discriminator_network, AMPDiscriminator):
            discriminator_network = discriminator_network.as_tensordict_module()
        if not isinstance(discriminator_network, TensorDictModule) or not isinstance(
            discriminator_network.module, AMPDiscriminator
        ):
            raise TypeError(
                "discriminator_network must be an AMPDiscriminator or a TensorDictModule wrapping one, "
                f"got {type(discriminator_network).__name__}"
            )
        if len(discriminator_network.in_keys) != 2 or len(discriminator_network.out_keys) != 1:
            raise ValueError(
                "the discriminator TensorDictModule must read (phi(s), phi(s')) and write one output, got "
                f"in_keys={discriminator_network.in_keys}, out_keys={discriminator_network.out_keys}"
            )
        self.convert_to_functional(discriminator_network, "discriminator_network", create_target_params=False)
        self.gradient_penalty_weight = float(gradient_penalty_weight)
        self.gradient_penalty = gradient_penalty
        self.output_weight_decay = float(output_weight_decay)
        self.task_reward_weight = float(task_reward_weight)
        self.style_reward_weight = float(style_reward_weight)
        self.reduction = reduction

    # ------------------------------------------------------------------ keys

    @property
    def discriminator(self) -> AMPDiscriminator:
        """The wrapped :class:`AMPDiscriminator` (shares its parameters with this loss)."""
        return self.discriminator_network.module

    @property
    def projection_spec(self) -> dict[str, Any] | None:
        """The projection spec the discriminator was built for."""
        return self.discriminator.projection_spec

    # The discriminator module sits outside the loss's module tree (convert_to_functional keeps it in __dict__), so its
    # projection spec would not travel with ``loss.state_dict()``: the loss carries it itself.
    def get_extra_state(self) -> dict[str, Any]:
        """Saves the discriminator's projection spec with the loss's parameters."""
        return self.discriminator.get_extra_state()

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Checks that a loaded loss checkpoint was trained on this discriminator's projection."""
        self.discriminator.set_extra_state(state)

    def fit_normalizer(self, reference: ReferenceTransitions | torch.Tensor, *, refit: bool = False) -> None:
        """:meth:`AMPDiscriminator.fit_normalizer` on this loss's copy of the buffers (valid after ``.to()``)."""
        # After loss.to(device) the loss holds its own buffers; writing through to_module updates those.
        with self.discriminator_network_params.to_module(self.discriminator_network, preserve_module_state=False):
            self.discriminator.fit_normalizer(reference, refit=refit)

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        self._in_keys = [keys.amp_state, keys.next_amp_state, keys.reference_amp_state, keys.reference_next_amp_state]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: the keys only change what forward reads.
        self._set_in_keys()

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys forward reads."""
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        """Entries of forward's output tensordict."""
        if self._out_keys is None:
            self._out_keys = [
                "loss_discriminator",
                "loss_gradient_penalty",
                "loss_output_weight_decay",
                "d_reference_mean",
                "d_policy_mean",
                "discriminator_accuracy",
                "gradient_penalty",
                "style_reward_mean",
                "style_reward_zero_fraction",
                "output_weight_norm",
            ]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    # ------------------------------------------------------------------ loss

    # No automatic batch size: the four state entries share their shape, so it would take the feature dimension for a
    # batch dimension; the batch shape is read from the states themselves.
    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Discriminator loss terms and diagnostics on a policy batch with a reference minibatch."""
        keys = self.tensor_keys
        batch_shape = self._batch_shape(tensordict)
        policy_state = self._get_states(tensordict, keys.amp_state, batch_shape)
        policy_next = self._get_states(tensordict, keys.next_amp_state, batch_shape)
        reference_state = self._get_states(tensordict, keys.reference_amp_state, batch_shape)
        reference_next = self._get_states(tensordict, keys.reference_next_amp_state, batch_shape)
        num = policy_state.shape[0]
        if num == 0:
            raise ValueError(f"PartialAMPLoss: the batch is empty (batch shape {tuple(batch_shape)})")

        discriminator = self.discriminator
        with self.discriminator_network_params.to_module(self.discriminator_network, preserve_module_state=False):
            in_keys = self.discriminator_network.in_keys
            combined = TensorDict(
                {
                    in_keys[0]: torch.cat([reference_state, policy_state], dim=0),
                    in_keys[1]: torch.cat([reference_next, policy_next], dim=0),
                },
                batch_size=[2 * num],
            )
            d_values = self.discriminator_network(combined).get(self.discriminator_network.out_keys[0])
            d_reference, d_policy = d_values.squeeze(-1).split([num, num])
            if self.gradient_penalty == "input":
                grad_sq_norm = discriminator.input_gradient_sq_norm(reference_state, reference_next)
            else:
                grad_sq_norm = discriminator.parameter_gradient_sq_norm(reference_state, reference_next)
            output_weight_sq_norm = discriminator.output_layer.weight.pow(2).sum()

        # Least-squares GAN objective (Mao et al. 2017) as in the paper: reference -> +1, policy -> -1.
        loss_discriminator = (d_reference - 1.0).pow(2) + (d_policy + 1.0).pow(2)
        loss_gradient_penalty = 0.5 * self.gradient_penalty_weight * grad_sq_norm
        loss_output_weight_decay = self.output_weight_decay * output_weight_sq_norm

        with torch.no_grad():
            style = least_squares_style_reward(d_policy)
            accuracy = 0.5 * ((d_reference > 0).float().mean() + (d_policy < 0).float().mean())
            diagnostics = {
                "d_reference_mean": d_reference.mean(),
                "d_policy_mean": d_policy.mean(),
                "discriminator_accuracy": accuracy,
                "gradient_penalty": grad_sq_norm.mean(),
                "style_reward_mean": style.mean(),
                "style_reward_zero_fraction": (style == 0).float().mean(),
                "output_weight_norm": output_weight_sq_norm.sqrt(),
            }

        td_out = TensorDict(
            {
                "loss_discriminator": self._reduce(loss_discriminator, batch_shape),
                "loss_gradient_penalty": self._reduce(loss_gradient_penalty, batch_shape),
                "loss_output_weight_decay": loss_output_weight_decay,
                **diagnostics,
            }
        )
        self._clear_weakrefs(
            tensordict, td_out, "discriminator_network_params", "target_discriminator_network_params"
        )
        return td_out

    def _reduce(self, per_sample: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
        if self.reduction == "none":
            return per_sample.reshape(batch_shape)
        return self._reduce_loss(per_sample)

    def _batch_shape(self, tensordict: TensorDictBase) -> torch.Size:
        """The tensordict's batch size, or, when it has none (keyword arguments through ``dispatch``), the leading
        dimensions of its policy state."""
        if tensordict.batch_dims:
            return tensordict.batch_size
        return self._entry(tensordict, self.tensor_keys.amp_state).shape[:-1]

    @staticmethod
    def _entry(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"PartialAMPLoss: the input tensordict has no entry {unravel_key(key)!r} "
                f"(keys: {sorted(tensordict.keys(True, True), key=str)}); see set_keys"
            )
        return value

    def _get_states(self, tensordict: TensorDictBase, key: NestedKey, batch_shape: torch.Size) -> torch.Tensor:
        """The entry at ``key`` flattened to ``(N, state_dim)``, checked against the discriminator and ``batch_shape``."""
        value = self._entry(tensordict, key)
        state_dim = self.discriminator.state_dim
        if value.ndim == 0 or value.shape[:-1] != batch_shape or value.shape[-1] != state_dim:
            raise ValueError(
                f"PartialAMPLoss: {unravel_key(key)!r} has shape {tuple(value.shape)}, expected "
                f"(*{tuple(batch_shape)}, {state_dim}) for a discriminator with state_dim={state_dim}"
            )
        dtype = self.discriminator_network_params.get(("module", "normalizer_mean")).dtype  # .to() moves these
        if value.dtype != dtype:
            # Composer and other float64 envs: cast once in the env (DoubleToFloat before the projection).
            raise ValueError(
                f"PartialAMPLoss: {unravel_key(key)!r} is {value.dtype}, the discriminator {dtype}; cast the "
                "observations before the projection (e.g. torchrl's DoubleToFloat) or move the loss with .to(dtype)"
            )
        return value.reshape(-1, state_dim)

    # ------------------------------------------------------------------ rewards

    @torch.no_grad()
    def style_reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``max(0, 1 - 0.25 (D - 1)^2)`` for the policy transitions of ``tensordict``, shape ``(*batch, 1)``."""
        keys = self.tensor_keys
        batch_shape = self._batch_shape(tensordict)
        state = self._get_states(tensordict, keys.amp_state, batch_shape)
        next_state = self._get_states(tensordict, keys.next_amp_state, batch_shape)
        with self.discriminator_network_params.to_module(self.discriminator_network, preserve_module_state=False):
            d_values = self.discriminator(state, next_state)
        return least_squares_style_reward(d_values).reshape(*batch_shape, 1)

    @torch.no_grad()
    def combine_rewards(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes ``w_task * r_task + w_style * r_style`` at the reward key, keeping both parts.

        The task reward is read from the ``task_reward`` key if present (so the call can be
        repeated after discriminator updates), otherwise from the ``reward`` key, and stored at
        ``task_reward``; the style reward is stored at ``style_reward``. Call it on collected data
        before advantage estimation.
        """
        keys = self.tensor_keys
        task_reward = tensordict.get(keys.task_reward, None)
        if task_reward is None:
            task_reward = tensordict.get(keys.reward, None)
            if task_reward is None:
                raise KeyError(
                    f"combine_rewards: neither {unravel_key(keys.task_reward)!r} nor {unravel_key(keys.reward)!r} "
                    "is in the tensordict"
                )
        style = self.style_reward(tensordict)
        if task_reward.shape != style.shape:
            raise ValueError(
                f"combine_rewards: task reward has shape {tuple(task_reward.shape)}, style reward "
                f"{tuple(style.shape)}; rewards must be (*batch, 1)"
            )
        style = style.to(task_reward.dtype)
        tensordict.set(keys.task_reward, task_reward.clone())
        tensordict.set(keys.style_reward, style)
        tensordict.set(keys.reward, self.task_reward_weight * task_reward + self.style_reward_weight * style)
        return tensordict

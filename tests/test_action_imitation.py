"""ActionImitationLoss on the recipe's real PPO actor: its value, its gradient, and bad input."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from losses import ActionImitationLoss
from pamp.robots import layout
from recipes import _common

from tests.test_advantage_mixing import _models

ARM = list(layout.ARM_ACTUATORS)


def _actor() -> torch.nn.Module:
    torch.manual_seed(0)
    return _models(value_size=1).actor


def _batch(size: int = 64, seed: int = 0) -> TensorDict:
    generator = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(size, 77, generator=generator),
                       "teacher": torch.rand(size, len(ARM), generator=generator) * 1.6 - 0.8}, [size])


def test_loss_is_the_weighted_squared_error_of_the_deterministic_actions():
    actor = _actor()
    loss = ActionImitationLoss(actor, action_dims=ARM, coeff=0.5)
    loss.set_keys(target_action="teacher")
    batch = _batch()
    out = loss(batch)
    with torch.no_grad():
        mode = _common.DeterministicPolicy(actor)(batch.clone())["action"][:, ARM]  # what the env receives
    expected = (mode - batch["teacher"]).pow(2).mean()
    torch.testing.assert_close(out["loss_action_imitation"], 0.5 * expected)
    torch.testing.assert_close(out["action_imitation_rmse"], expected.sqrt())
    assert set(loss.in_keys) == {"observation", "teacher"} and "loc" not in batch.keys()  # the input is left as it was
    assert not loss.functional and {id(p) for p in loss.parameters()} <= {id(p) for p in actor.parameters()}
    out["loss_action_imitation"].backward()
    has_grad = {name: parameter.grad is not None for name, parameter in actor.named_parameters()}
    std = [name for name in has_grad if name.endswith(_common.ACTION_STD_PARAMETER)]
    assert len(std) == 1 and not has_grad.pop(std[0])  # the mode does not depend on the std
    assert has_grad and all(has_grad.values())  # every weight of the mean's MLP does
    loss.set_coeff(0.0)
    assert loss(batch)["loss_action_imitation"].item() == 0.0 and loss.coeff == 0.0


def test_minimizing_it_moves_the_policy_to_the_teacher_on_its_dimensions():
    actor = _actor()
    loss = ActionImitationLoss(actor, action_dims=ARM)
    loss.set_keys(target_action="teacher")
    batch = _batch(size=256)
    optimizer = torch.optim.Adam(actor.parameters(), lr=1e-3)
    first = loss(batch)["action_imitation_rmse"].item()
    for _ in range(300):
        optimizer.zero_grad()
        loss(batch)["loss_action_imitation"].backward()
        optimizer.step()
    last = loss(batch)["action_imitation_rmse"].item()
    assert first > 0.4 and last < 0.1 * first, (first, last)
    held_out = _batch(size=256, seed=1)  # random teachers of random inputs: nothing to generalize
    assert loss(held_out)["action_imitation_rmse"].item() > 3 * last


def test_bad_input_is_named():
    actor = _actor()
    for dims in ([], [12, 12], [-1]):
        with pytest.raises(ValueError, match=r"action_dims=.* must be distinct"):
            ActionImitationLoss(actor, action_dims=dims)
    for coeff in (-1.0, math.nan, math.inf, True):
        with pytest.raises(ValueError, match=r"coeff=.* must be a finite number >= 0"):
            ActionImitationLoss(actor, action_dims=ARM, coeff=coeff)
    loss = ActionImitationLoss(actor, action_dims=ARM)
    batch = _batch().rename_key_("teacher", "target_action")
    with pytest.raises(TypeError, match=r"action_dims=\[12, 13\.5\] must be ints"):
        ActionImitationLoss(actor, action_dims=[12, 13.5])
    with pytest.raises(ValueError, match=r"'target_action' has shape \(64, 5\), expected \(64, 6\)"):
        loss(batch.set("target_action", batch["target_action"][:, :5]))
    with pytest.raises(ValueError, match=r"action_dims=\[30\] exceed the policy's 19 action dimensions"):
        ActionImitationLoss(actor, action_dims=[30])(batch.set("target_action", batch["target_action"][:, :1]))

"""Tests of losses.AMPDiscriminator and losses.PartialAMPLoss.

Loss values and both gradient penalties are checked against independent computations (NumPy
closed forms and per-sample autograd); the integration test trains PPO with the style reward on a
toy TorchRL env and compares against style weight 0 with the same seeds.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import (
    Bounded,
    Composite,
    LazyTensorStorage,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from losses import (
    AMPDiscriminator,
    PartialAMPLoss,
    ReferenceProvenance,
    ReferenceTransitions,
    least_squares_style_reward,
)
from transforms import StateProjection

STATE_DIM = 2


@pytest.fixture(autouse=True)
def single_thread():
    """Tiny networks: intra-op threads only add overhead on the shared CPU (and cost determinism)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def fitted_discriminator(reference_states: torch.Tensor, **kwargs) -> AMPDiscriminator:
    discriminator = AMPDiscriminator(reference_states.shape[-1], **kwargs)
    discriminator.fit_normalizer(reference_states)
    return discriminator


def linear_discriminator(reference_states: torch.Tensor, weight, bias: float) -> AMPDiscriminator:
    """D(x) = w . x_hat + b (no hidden layer), with the normaliser fitted on ``reference_states``."""
    discriminator = fitted_discriminator(reference_states, hidden_sizes=())
    with torch.no_grad():
        discriminator.output_layer.weight.copy_(torch.as_tensor(weight, dtype=torch.float32).reshape(1, -1))
        discriminator.output_layer.bias.fill_(bias)
    return discriminator


def make_batch(policy_state, policy_next, reference_state, reference_next) -> TensorDict:
    batch = TensorDict({"amp_state": policy_state, "next": {"amp_state": policy_next}}, [policy_state.shape[0]])
    batch.set("reference", TensorDict({"amp_state": reference_state, "next": {"amp_state": reference_next}},
                                      [reference_state.shape[0]]))
    return batch


@pytest.fixture
def tiny():
    """Reference data with a non-trivial mean/std, and a 3-transition batch."""
    generator = torch.Generator().manual_seed(1)
    scale, offset = torch.tensor([3.0, 0.5]), torch.tensor([1.0, -2.0])
    normalizer_data = torch.randn(50, STATE_DIM, generator=generator) * scale + offset
    batch = make_batch(*(torch.randn(3, STATE_DIM, generator=generator) * 2 for _ in range(4)))
    return normalizer_data, batch


def numpy_normalized(batch, prefix, normalizer_data):
    data = normalizer_data.double().numpy()
    mean, std = data.mean(0), data.std(0)  # population std, as documented
    state = batch[(*prefix, "amp_state")].double().numpy()
    next_state = batch[(*prefix, "next", "amp_state")].double().numpy()
    return np.concatenate([(state - mean) / std, (next_state - mean) / std], axis=-1)


# ---------------------------------------------------------------------- loss values


@pytest.mark.parametrize("mode", ["input", "parameter"])
def test_loss_matches_hand_computation_for_a_linear_discriminator(tiny, mode):
    normalizer_data, batch = tiny
    w, b = np.array([0.7, -1.2, 0.4, 2.0]), 0.3
    w_gp, decay = 4.0, 0.05
    loss = PartialAMPLoss(linear_discriminator(normalizer_data, w, b), gradient_penalty=mode,
                          gradient_penalty_weight=w_gp, output_weight_decay=decay)
    out = loss(batch)

    x_ref = numpy_normalized(batch, ("reference",), normalizer_data)
    x_pol = numpy_normalized(batch, (), normalizer_data)
    d_ref, d_pol = x_ref @ w + b, x_pol @ w + b
    expected_ls = np.mean((d_ref - 1) ** 2 + (d_pol + 1) ** 2)
    # Linear D: dD/dx_hat = w, and dD/d(w, b) = (x_hat, 1).
    grad_sq = np.full(3, w @ w) if mode == "input" else (x_ref**2).sum(-1) + 1.0
    style = np.maximum(0.0, 1 - 0.25 * (d_pol - 1) ** 2)
    accuracy = 0.5 * ((d_ref > 0).mean() + (d_pol < 0).mean())

    def close(key, value):
        np.testing.assert_allclose(out[key].item(), value, rtol=1e-5, atol=1e-6, err_msg=key)

    close("loss_discriminator", expected_ls)
    close("loss_gradient_penalty", 0.5 * w_gp * grad_sq.mean())
    close("gradient_penalty", grad_sq.mean())
    close("loss_output_weight_decay", decay * (w @ w))
    close("output_weight_norm", np.sqrt(w @ w))
    close("d_reference_mean", d_ref.mean())
    close("d_policy_mean", d_pol.mean())
    close("discriminator_accuracy", accuracy)
    close("style_reward_mean", style.mean())
    close("style_reward_zero_fraction", (style == 0).mean())


def test_reduction_none_and_sum(tiny):
    normalizer_data, batch = tiny
    discriminator = linear_discriminator(normalizer_data, [0.7, -1.2, 0.4, 2.0], 0.3)
    per_sample = PartialAMPLoss(discriminator, reduction="none")(batch)
    summed = PartialAMPLoss(discriminator, reduction="sum")(batch)
    mean = PartialAMPLoss(discriminator)(batch)
    assert per_sample["loss_discriminator"].shape == (3,)
    assert per_sample["loss_gradient_penalty"].shape == (3,)
    for key in ("loss_discriminator", "loss_gradient_penalty"):
        torch.testing.assert_close(per_sample[key].sum(), summed[key])
        torch.testing.assert_close(per_sample[key].mean(), mean[key])


# ---------------------------------------------------------------------- gradient penalties


def tanh_discriminator(normalizer_data, hidden=5, seed=3):
    torch.manual_seed(seed)
    return fitted_discriminator(normalizer_data, hidden_sizes=(hidden,), activation_class=nn.Tanh)


def test_penalties_match_the_closed_form_of_a_one_hidden_layer_tanh_network(tiny):
    normalizer_data, batch = tiny
    discriminator = tanh_discriminator(normalizer_data)
    w1 = discriminator.hidden_layers[0].weight.detach().double().numpy()
    b1 = discriminator.hidden_layers[0].bias.detach().double().numpy()
    w2 = discriminator.output_layer.weight.detach().double().numpy()[0]
    x = numpy_normalized(batch, ("reference",), normalizer_data)
    hidden = np.tanh(x @ w1.T + b1)
    delta = w2 * (1 - hidden**2)  # dD/d(pre-activation)
    input_sq = ((delta @ w1) ** 2).sum(-1)
    parameter_sq = (hidden**2).sum(-1) + 1.0 + (delta**2).sum(-1) * ((x**2).sum(-1) + 1.0)

    states = (batch["reference", "amp_state"], batch["reference", "next", "amp_state"])
    np.testing.assert_allclose(discriminator.input_gradient_sq_norm(*states).detach().numpy(), input_sq, rtol=1e-5)
    np.testing.assert_allclose(discriminator.parameter_gradient_sq_norm(*states).detach().numpy(), parameter_sq,
                               rtol=1e-5)
    for mode, expected in (("input", input_sq), ("parameter", parameter_sq)):
        out = PartialAMPLoss(discriminator, gradient_penalty=mode, gradient_penalty_weight=2.0)(batch)
        np.testing.assert_allclose(out["loss_gradient_penalty"].item(), expected.mean(), rtol=1e-5)


def test_parameter_penalty_matches_per_sample_autograd_on_a_relu_network(tiny):
    normalizer_data, batch = tiny
    torch.manual_seed(0)
    discriminator = fitted_discriminator(normalizer_data, hidden_sizes=(8, 6))
    states = (batch["reference", "amp_state"], batch["reference", "next", "amp_state"])
    expected = []
    for i in range(3):  # independent: full parameter gradient of one sample at a time
        d = discriminator(states[0][i : i + 1], states[1][i : i + 1]).sum()
        grads = torch.autograd.grad(d, list(discriminator.parameters()))
        expected.append(sum(g.pow(2).sum() for g in grads))
    torch.testing.assert_close(discriminator.parameter_gradient_sq_norm(*states), torch.stack(expected))


def test_input_penalty_uses_the_normalised_input(tiny):
    """Pitfall: a penalty on raw states would be ||w / std||^2, not ||w||^2."""
    normalizer_data, batch = tiny
    w = torch.tensor([0.7, -1.2, 0.4, 2.0])
    discriminator = linear_discriminator(normalizer_data, w, 0.0)
    std = normalizer_data.std(0, correction=0).repeat(2)
    penalty = PartialAMPLoss(discriminator, gradient_penalty_weight=2.0)(batch)["gradient_penalty"]
    torch.testing.assert_close(penalty, w.pow(2).sum())
    raw_input_penalty = (w / std).pow(2).sum()
    assert abs(penalty.item() - raw_input_penalty.item()) > 0.5  # the two are distinguishable here


@pytest.mark.parametrize("mode", ["input", "parameter"])
def test_penalty_is_differentiable_and_weighted(tiny, mode):
    normalizer_data, batch = tiny
    discriminator = tanh_discriminator(normalizer_data)
    grads = []
    for weight in (0.0, 10.0):
        loss = PartialAMPLoss(discriminator, gradient_penalty=mode, gradient_penalty_weight=weight)
        out = loss(batch)
        discriminator.zero_grad()
        (out["loss_discriminator"] + out["loss_gradient_penalty"]).backward()
        grads.append(discriminator.hidden_layers[0].weight.grad.clone())
    assert not torch.allclose(grads[0], grads[1])


def test_linear_input_penalty_gradient_is_w_gp_times_w(tiny):
    normalizer_data, batch = tiny
    w = torch.tensor([0.7, -1.2, 0.4, 2.0])
    discriminator = linear_discriminator(normalizer_data, w, 0.0)
    out = PartialAMPLoss(discriminator, gradient_penalty_weight=3.0)(batch)
    out["loss_gradient_penalty"].backward()  # d/dw (w_gp / 2 ||w||^2) = w_gp w
    torch.testing.assert_close(discriminator.output_layer.weight.grad[0], 3.0 * w)


# ---------------------------------------------------------------------- style reward and rewards


def test_style_reward_bounds_peak_and_monotonicity():
    d = torch.linspace(-5.0, 7.0, 1201)
    r = least_squares_style_reward(d)
    assert r.min() >= 0 and r.max() <= 1
    assert least_squares_style_reward(torch.tensor(1.0)) == 1.0
    assert torch.all(r[d <= -1] == 0) and torch.all(r[d >= 3] == 0)
    rising, falling = r[d <= 1], r[d >= 1]
    assert torch.all(rising[1:] >= rising[:-1]) and torch.all(falling[1:] <= falling[:-1])
    inside = r[(d > -1) & (d <= 1)]
    assert torch.all(inside[1:] > inside[:-1])  # strictly increasing where it is informative


def test_style_reward_method_has_no_grad_and_matches_formula(tiny):
    normalizer_data, batch = tiny
    discriminator = tanh_discriminator(normalizer_data)
    loss = PartialAMPLoss(discriminator)
    rollout = TensorDict(
        {"amp_state": torch.randn(4, 5, STATE_DIM), "next": {"amp_state": torch.randn(4, 5, STATE_DIM)}}, [4, 5]
    )
    reward = loss.style_reward(rollout)
    assert reward.shape == (4, 5, 1) and not reward.requires_grad
    expected = least_squares_style_reward(discriminator(rollout["amp_state"], rollout["next", "amp_state"]))
    torch.testing.assert_close(reward, expected.detach())


def test_combine_rewards_writes_weighted_sum_and_keeps_both_parts(tiny):
    normalizer_data, _ = tiny
    loss = PartialAMPLoss(tanh_discriminator(normalizer_data), task_reward_weight=0.5, style_reward_weight=2.0)
    task = torch.randn(4, 5, 1)
    rollout = TensorDict({"amp_state": torch.randn(4, 5, STATE_DIM),
                          "next": {"amp_state": torch.randn(4, 5, STATE_DIM), "reward": task.clone()}}, [4, 5])
    loss.combine_rewards(rollout)
    style = loss.style_reward(rollout)
    torch.testing.assert_close(rollout["next", "task_reward"], task)
    torch.testing.assert_close(rollout["next", "style_reward"], style)
    torch.testing.assert_close(rollout["next", "reward"], 0.5 * task + 2.0 * style)
    loss.combine_rewards(rollout)  # repeating reads the kept task reward, it does not compound
    torch.testing.assert_close(rollout["next", "reward"], 0.5 * task + 2.0 * style)
    default = PartialAMPLoss(tanh_discriminator(normalizer_data))
    assert (default.task_reward_weight, default.style_reward_weight) == (1.0, 1.75)  # the paper's weights


def test_set_keys_redirects_every_entry(tiny):
    normalizer_data, batch = tiny
    discriminator = tanh_discriminator(normalizer_data)
    default_out = PartialAMPLoss(discriminator)(batch)
    loss = PartialAMPLoss(discriminator)
    loss.set_keys(amp_state="phi", next_amp_state=("next", "phi"), reference_amp_state=("expert", "phi"),
                  reference_next_amp_state=("expert", "next", "phi"), reward=("next", "r"),
                  task_reward=("next", "r_task"), style_reward=("next", "r_style"))
    renamed = TensorDict({"phi": batch["amp_state"], "next": {"phi": batch["next", "amp_state"], "r": torch.ones(3, 1)},
                          "expert": {"phi": batch["reference", "amp_state"],
                                     "next": {"phi": batch["reference", "next", "amp_state"]}}}, [3])
    torch.testing.assert_close(loss(renamed)["loss_discriminator"], default_out["loss_discriminator"])
    assert ("expert", "phi") in loss.in_keys
    loss.combine_rewards(renamed)
    assert {("next", "r_task"), ("next", "r_style")} <= set(renamed.keys(True, True))
    with pytest.raises(ValueError, match="not_a_key"):
        loss.set_keys(not_a_key="x")


# ---------------------------------------------------------------------- normaliser (pitfall 2)


def test_normaliser_is_fitted_once_on_raw_reference_data_and_never_moves(tiny):
    normalizer_data, batch = tiny
    discriminator = tanh_discriminator(normalizer_data, hidden=16)
    torch.testing.assert_close(discriminator.normalizer_mean, normalizer_data.mean(0))
    torch.testing.assert_close(discriminator.normalizer_std, normalizer_data.std(0, correction=0))
    assert "normalizer_mean" not in dict(discriminator.named_parameters())
    assert {"normalizer_mean", "normalizer_std", "normalizer_fitted"} <= set(discriminator.state_dict())

    # The first layer sees standardised reference data: normalised exactly once.
    seen = []
    hook = discriminator.hidden_layers[0].register_forward_hook(lambda module, args, out: seen.append(args[0]))
    discriminator(normalizer_data, normalizer_data)
    hook.remove()
    torch.testing.assert_close(seen[0].mean(0), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(seen[0].std(0, correction=0), torch.ones(4), atol=1e-5, rtol=0)

    mean, std = discriminator.normalizer_mean.clone(), discriminator.normalizer_std.clone()
    loss = PartialAMPLoss(discriminator)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=1e-2, weight_decay=0.1)
    for _ in range(5):
        out = loss(batch)
        (out["loss_discriminator"] + out["loss_gradient_penalty"]).backward()
        optimizer.step()
        optimizer.zero_grad()
        loss.style_reward(batch)
    torch.testing.assert_close(discriminator.normalizer_mean, mean, rtol=0, atol=0)
    torch.testing.assert_close(discriminator.normalizer_std, std, rtol=0, atol=0)

    with pytest.raises(RuntimeError, match="already fitted"):
        discriminator.fit_normalizer(normalizer_data)
    discriminator.fit_normalizer(normalizer_data * 2, refit=True)
    # The loss shares the buffers, so a refit is seen through the loss too.
    torch.testing.assert_close(loss.discriminator_network_params["module", "normalizer_mean"], 2 * mean)


def test_loss_fit_normalizer_writes_the_loss_buffers_after_a_cast(tiny):
    """After ``loss.to(...)`` the loss owns its buffers; fitting through the loss updates those."""
    normalizer_data, batch = tiny
    torch.manual_seed(0)
    discriminator = fitted_discriminator(torch.randn(10, STATE_DIM), hidden_sizes=(4,))
    loss = PartialAMPLoss(discriminator).double()
    loss.fit_normalizer(normalizer_data.double(), refit=True)
    torch.testing.assert_close(loss.discriminator_network_params["module", "normalizer_mean"],
                               normalizer_data.double().mean(0))
    reference = AMPDiscriminator(STATE_DIM, hidden_sizes=(4,)).double()
    reference.load_state_dict(discriminator.state_dict())
    reference.fit_normalizer(normalizer_data.double(), refit=True)
    torch.testing.assert_close(loss(batch.double())["d_policy_mean"],
                               reference(batch["amp_state"].double(), batch["next", "amp_state"].double()).mean())


def test_unfitted_discriminator_is_an_error():
    with pytest.raises(RuntimeError, match="fit_normalizer"):
        AMPDiscriminator(3)(torch.zeros(1, 3), torch.zeros(1, 3))


def test_discriminator_defaults_and_tensordict_module():
    discriminator = AMPDiscriminator(27)
    assert discriminator.hidden_sizes == (1024, 512)
    assert discriminator.hidden_layers[0].in_features == 54
    module = discriminator.as_tensordict_module(in_keys=["s", ("next", "s")], out_key="d")
    assert module.in_keys == ["s", ("next", "s")] and module.out_keys == ["d"]
    loss = PartialAMPLoss(module)
    assert loss.discriminator is discriminator
    # The loss trains the very parameters of the discriminator.
    assert {id(p) for p in loss.parameters()} == {id(p) for p in discriminator.parameters()}


def test_state_dict_keeps_the_projection_spec():
    spec = {"keys": [["obs"]], "indices": [[0, 2]], "entry_names": None, "out_size": 2}
    trained = AMPDiscriminator(2, hidden_sizes=(4,), projection_spec=spec)
    trained.fit_normalizer(torch.randn(10, 2))
    restored = AMPDiscriminator(2, hidden_sizes=(4,))
    restored.load_state_dict(trained.state_dict())
    assert restored.projection_spec == spec and bool(restored.normalizer_fitted)
    other = AMPDiscriminator(2, hidden_sizes=(4,), projection_spec={**spec, "indices": [[0, 1]]})
    with pytest.raises(ValueError, match="projection spec mismatch"):
        other.load_state_dict(trained.state_dict())


# ---------------------------------------------------------------------- bad input


def test_bad_constructor_arguments_are_named(tiny):
    normalizer_data, _ = tiny
    discriminator = tanh_discriminator(normalizer_data)
    for name in ("gradient_penalty_weight", "output_weight_decay", "task_reward_weight", "style_reward_weight"):
        with pytest.raises(ValueError, match=name):
            PartialAMPLoss(discriminator, **{name: -1.0})
    with pytest.raises(ValueError, match="'gradient'"):
        PartialAMPLoss(discriminator, gradient_penalty="gradient")
    with pytest.raises(ValueError, match="'median'"):
        PartialAMPLoss(discriminator, reduction="median")
    with pytest.raises(TypeError, match="Linear"):
        PartialAMPLoss(nn.Linear(4, 1))
    with pytest.raises(ValueError, match="PReLU"):
        AMPDiscriminator(2, activation_class=nn.PReLU)
    with pytest.raises(ValueError, match="out_size 3 differs from state_dim 2"):
        AMPDiscriminator(2, projection_spec={"out_size": 3})


def test_mismatched_shapes_and_missing_reference_keys_are_named(tiny):
    normalizer_data, batch = tiny
    loss = PartialAMPLoss(tanh_discriminator(normalizer_data))
    wrong = batch.clone()
    wrong.set(("reference", "next", "amp_state"), torch.zeros(3, STATE_DIM + 1))
    with pytest.raises(ValueError, match=r"\('reference', 'next', 'amp_state'\).*\(3, 3\).*state_dim=2"):
        loss(wrong)
    missing = batch.exclude(("reference", "next", "amp_state"))
    with pytest.raises(KeyError, match=r"\('reference', 'next', 'amp_state'\)"):
        loss(missing)
    with pytest.raises(KeyError, match="'amp_state'"):
        loss.style_reward(TensorDict({"next": {"amp_state": torch.zeros(3, 2)}}, [3]))
    no_reward = TensorDict({"amp_state": torch.zeros(3, 2), "next": {"amp_state": torch.zeros(3, 2)}}, [3])
    with pytest.raises(KeyError, match="reward"):
        loss.combine_rewards(no_reward)
    no_reward.set(("next", "reward"), torch.zeros(3))
    with pytest.raises(ValueError, match=r"\(3,\)"):
        loss.combine_rewards(no_reward)


def test_float64_states_and_an_empty_batch_are_refused_by_name(tiny):
    normalizer_data, batch = tiny
    loss = PartialAMPLoss(tanh_discriminator(normalizer_data))
    double = batch.clone()
    double.set("amp_state", batch["amp_state"].double())
    with pytest.raises(ValueError, match=r"'amp_state' is torch.float64, the discriminator torch.float32.*DoubleToFloat"):
        loss(double)
    double.set(("next", "reward"), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="'amp_state' is torch.float64"):
        loss.combine_rewards(double)
    with pytest.raises(ValueError, match=r"the batch is empty \(batch shape \(0,\)\)"):
        loss(batch[:0])
    # A loss moved to float64 takes float64 states (the dtype is its parameters', not the module's).
    loss64 = PartialAMPLoss(tanh_discriminator(normalizer_data)).to(torch.float64)
    out = loss64(batch.apply(lambda x: x.double()))
    assert out["loss_discriminator"].dtype == torch.float64


def test_keyword_call_gives_the_tensordict_calls_losses(tiny):
    """``dispatch``: the four states as keyword arguments, the loss entries back in ``out_keys`` order."""
    normalizer_data, batch = tiny
    loss = PartialAMPLoss(tanh_discriminator(normalizer_data), reduction="none")
    from_tensordict = loss(batch)
    from_keywords = loss(amp_state=batch["amp_state"], next_amp_state=batch["next", "amp_state"],
                         reference_amp_state=batch["reference", "amp_state"],
                         reference_next_amp_state=batch["reference", "next", "amp_state"])
    assert len(from_keywords) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, from_keywords):
        torch.testing.assert_close(value, from_tensordict[key], rtol=0, atol=0)
    assert from_keywords[0].shape == (3,)


def test_the_losss_state_dict_keeps_the_projection_spec(tiny):
    """The discriminator lives outside the loss's module tree; ``loss.state_dict()`` still carries its spec."""
    normalizer_data, _ = tiny
    spec = {"keys": [["obs"]], "indices": [[0, 2]], "entry_names": None, "out_size": 2}
    trained = PartialAMPLoss(fitted_discriminator(normalizer_data, hidden_sizes=(4,), projection_spec=spec))
    restored = PartialAMPLoss(AMPDiscriminator(2, hidden_sizes=(4,)))
    restored.load_state_dict(trained.state_dict())
    assert restored.projection_spec == spec
    assert bool(restored.discriminator_network_params["module", "normalizer_fitted"])
    other = PartialAMPLoss(AMPDiscriminator(2, hidden_sizes=(4,), projection_spec={**spec, "indices": [[0, 1]]}))
    with pytest.raises(ValueError, match="projection spec mismatch"):
        other.load_state_dict(trained.state_dict())


# ---------------------------------------------------------------------- learning


def test_discriminator_learns_to_separate_two_transition_distributions():
    torch.manual_seed(0)

    def transitions(n, drift):  # s ~ N(0, I), s' = s + drift (+ noise)
        s = torch.randn(n, 3)
        return s, s + drift + 0.1 * torch.randn(n, 3)

    reference, policy = transitions(2048, 0.3), transitions(2048, -0.3)
    discriminator = fitted_discriminator(torch.cat(reference), hidden_sizes=(32, 32))
    loss = PartialAMPLoss(discriminator, gradient_penalty_weight=1.0)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for step in range(150):
        index = torch.randint(0, 2048, (256,))
        out = loss(make_batch(policy[0][index], policy[1][index], reference[0][index], reference[1][index]))
        (out["loss_discriminator"] + out["loss_gradient_penalty"]).backward()
        optimizer.step()
        optimizer.zero_grad()
    test_reference, test_policy = transitions(1000, 0.3), transitions(1000, -0.3)
    out = loss(make_batch(*test_policy, *test_reference))
    assert out["discriminator_accuracy"] > 0.95
    assert out["d_reference_mean"] > 0.25 and out["d_policy_mean"] < -0.25
    reference_td = TensorDict({"amp_state": test_reference[0], "next": {"amp_state": test_reference[1]}}, [1000])
    reference_reward = loss.style_reward(reference_td)
    assert reference_reward.mean() > out["style_reward_mean"] + 0.3


# ---------------------------------------------------------------------- PPO integration

TARGET_VELOCITY = 0.6  # the reference "gait": a first-order velocity held at 0.6


class LegArmEnv(EnvBase):
    """Toy two-part body: a "leg" velocity v (imitated) and an "arm" coordinate y (task: reach y = 1).

    v' = 0.5 v + 0.5 a_0,  y' = clip(y + 0.25 a_1, -2, 2),  r_task = -|y' - 1|. The task reward does
    not depend on v, so only the style reward can shape the leg behaviour.
    """

    def __init__(self, num_envs: int, seed: int):
        super().__init__(batch_size=[num_envs])
        self.observation_spec = Composite(observation=Unbounded((num_envs, 2)), shape=(num_envs,))
        self.action_spec = Bounded(-1.0, 1.0, (num_envs, 2))
        self.reward_spec = Unbounded((num_envs, 1))
        self.generator = torch.Generator().manual_seed(seed)

    def _reset(self, tensordict):
        return TensorDict({"observation": torch.rand(*self.batch_size, 2, generator=self.generator) * 2 - 1},
                          self.batch_size)

    def _step(self, tensordict):
        observation, action = tensordict["observation"], tensordict["action"].clamp(-1, 1)
        velocity = 0.5 * observation[..., 0] + 0.5 * action[..., 0]
        arm = (observation[..., 1] + 0.25 * action[..., 1]).clamp(-2, 2)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict({"observation": torch.stack([velocity, arm], -1), "reward": -(arm - 1).abs().unsqueeze(-1),
                           "done": done, "terminated": done.clone()}, self.batch_size)

    def _set_seed(self, seed):
        self.generator.manual_seed(seed)


def make_toy_env(num_envs: int, seed: int) -> TransformedEnv:
    # Partial projection: the leg velocity only; the arm is free to serve the task.
    return TransformedEnv(LegArmEnv(num_envs, seed), StateProjection({"observation": [0]}, out_key="amp_state"))


def scripted_expert(tensordict):
    leg = torch.full((*tensordict.batch_size, 1), TARGET_VELOCITY) + 0.05 * torch.randn(*tensordict.batch_size, 1)
    arm = torch.rand(*tensordict.batch_size, 1) * 2 - 1  # the reference arm does something unrelated
    tensordict["action"] = torch.cat([leg, arm], -1)
    return tensordict


def train_ppo_with_style(style_reward_weight: float, iterations: int = 20, seed: int = 0) -> dict[str, float]:
    torch.manual_seed(seed)
    reference_env = make_toy_env(64, seed + 100)
    projection = reference_env.transform
    reference_rollout = reference_env.rollout(32, scripted_expert)
    reference = ReferenceTransitions(projection.spec, ReferenceProvenance("scripted", "LegArmEnv", 64 * 32),
                                     max_size=64 * 32)
    reference.extend(reference_rollout)

    env = make_toy_env(256, seed)
    actor = ProbabilisticActor(
        TensorDictModule(nn.Sequential(MLP(in_features=2, out_features=4, num_cells=[32, 32], activation_class=nn.Tanh),
                                       NormalParamExtractor()), ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True,
    )
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[32, 32], activation_class=nn.Tanh),
                           in_keys=["observation"])
    ppo_loss = ClipPPOLoss(actor, critic, entropy_coeff=0.0)
    advantage = GAE(gamma=0.9, lmbda=0.95, value_network=critic, average_gae=True)
    ppo_optimizer = torch.optim.Adam(ppo_loss.parameters(), lr=3e-3)

    discriminator = AMPDiscriminator(projection.out_size, hidden_sizes=(32, 32), projection_spec=projection.spec)
    discriminator.fit_normalizer(reference)
    amp_loss = PartialAMPLoss(discriminator, gradient_penalty_weight=1.0, style_reward_weight=style_reward_weight)
    discriminator_optimizer = torch.optim.Adam(amp_loss.parameters(), lr=1e-3)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(256 * 8), sampler=SamplerWithoutReplacement(),
                                    batch_size=512)
    for _ in range(iterations):
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            data = env.rollout(8, actor, break_when_any_done=False)
        amp_loss.combine_rewards(data)
        with torch.no_grad():
            advantage(data)
        buffer.empty()
        buffer.extend(data.reshape(-1))
        for _ in range(4):
            for batch in buffer:
                out = ppo_loss(batch)
                (out["loss_objective"] + out["loss_critic"]).backward()
                ppo_optimizer.step()
                ppo_optimizer.zero_grad()
            for _ in range(2):
                batch = buffer.sample()
                batch.set("reference", reference.sample(batch.shape[0]))
                out = amp_loss(batch)
                sum(v for k, v in out.items() if k.startswith("loss_")).backward()
                discriminator_optimizer.step()
                discriminator_optimizer.zero_grad()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        evaluation = make_toy_env(256, seed + 999).rollout(8, actor, break_when_any_done=False)
    velocity, arm = evaluation["next", "observation"].unbind(-1)
    return {
        "leg_error": (velocity[:, 3:] - TARGET_VELOCITY).abs().mean().item(),  # after the reset transient
        "arm_error": (arm[:, 3:] - 1).abs().mean().item(),
    }


def test_ppo_with_style_reward_imitates_the_reference_leg_behaviour():
    with_style = train_ppo_with_style(1.75)
    without_style = train_ppo_with_style(0.0)
    print(f"with style {with_style}, without style {without_style}")
    # Measured (seeds 0-4): leg error 0.02-0.16 with style vs 0.29-0.94 without; arm error ~0.15 both.
    assert with_style["leg_error"] < 0.2
    assert without_style["leg_error"] > 3 * with_style["leg_error"]
    assert with_style["arm_error"] < without_style["arm_error"] + 0.2

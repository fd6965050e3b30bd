"""The velocity estimator: StateEstimationLoss, the actor that reads the estimate, training with it, and warm starts."""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from losses import StateEstimationLoss
from recipes import _common, evaluate_reference, train_reference
from recipes._common import load_checkpoint, load_policy

from tests.test_train_reference import (assert_same_training_state, fresh_models_and_batch, read_scalar,  # noqa: F401
                                        smoke_config, smoke_run, warm_start_without_updates)

ESTIMATOR = {"model.velocity_estimator_hidden_sizes": [32, 16]}
BOX = _common.bounded_action_spec([-1.0] * 19, [1.0] * 19)


def _models(observation_size: int = 77) -> _common.PPOModels:
    torch.manual_seed(0)
    config = dataclasses.replace(smoke_config("unused").model, velocity_estimator_hidden_sizes=(32, 16))
    return _common.make_ppo_models(config, observation_size, BOX)


def test_state_estimation_loss_is_the_weighted_squared_error_and_fits_a_linear_map():
    generator = torch.Generator().manual_seed(0)
    inputs = torch.randn(256, 6, generator=generator)
    truth = torch.randn(6, 2, generator=generator)
    batch = TensorDict({"obs": inputs, "velocity": inputs @ truth}, [256])
    torch.manual_seed(0)
    estimator = TensorDictModule(torch.nn.Linear(6, 2), in_keys=["obs"], out_keys=["estimate"])
    loss = StateEstimationLoss(estimator, coeff=0.5)
    loss.set_keys(estimate="estimate", target="velocity")
    out = loss(batch)
    with torch.no_grad():
        error = estimator.module(inputs) - batch["velocity"]
    torch.testing.assert_close(out["loss_state_estimation"], 0.5 * error.pow(2).mean())
    torch.testing.assert_close(out["state_estimation_rmse"], error.pow(2).mean().sqrt())
    torch.testing.assert_close(out["state_estimation_mae"], error.abs().mean(0))
    assert loss.in_keys == ["obs", "velocity"]
    optimizer = torch.optim.Adam(loss.parameters(), lr=0.05)
    first = out["state_estimation_rmse"].item()
    for _ in range(300):
        optimizer.zero_grad()
        loss(batch)["loss_state_estimation"].backward()
        optimizer.step()
    assert loss(batch)["state_estimation_rmse"].item() < 0.01 * first
    # Bad input names the value.
    with pytest.raises(ValueError, match=r"'velocity' has shape \(256, 3\), the estimate 'estimate' \(256, 2\)"):
        loss(batch.set("velocity", torch.zeros(256, 3)))
    with pytest.raises(ValueError, match=r"coeff=-1\.0 must be a finite number >= 0"):
        loss.set_coeff(-1.0)
    with pytest.raises(TypeError, match="estimator must be a TensorDict module, got Linear"):
        StateEstimationLoss(torch.nn.Linear(6, 2))
    with pytest.raises(KeyError, match=r"writes \['estimate'\], not the estimate key 'estimated_state'"):
        StateEstimationLoss(estimator)(batch)


def test_the_actor_reads_the_estimate_detached_and_the_estimator_shares_the_actors_modules():
    models = _models()
    observation = TensorDict({"observation": torch.randn(64, 77, generator=torch.Generator().manual_seed(1))}, [64])
    out = models.actor(observation.clone())
    estimate = out[_common.VELOCITY_ESTIMATE_KEY]
    assert estimate.shape == (64, 3)
    torch.testing.assert_close(out["actor_input"], torch.cat([out["observation_normalized"], estimate], -1))
    estimator = _common.velocity_estimator(models.actor)
    assert {id(p) for p in estimator.parameters()} < {id(p) for p in models.actor.parameters()}
    # PPO's gradient stops at the estimate: the actor's loc moves the MLP (its estimate columns too), not the estimator.
    models.actor(observation.clone())["loc"].sum().backward()
    assert all(p.grad is None for p in estimator.parameters())
    (mlp_input,) = [p for n, p in models.actor.named_parameters() if p.ndim == 2 and p.shape == (512, 80)]
    assert mlp_input.grad[:, 77:].abs().sum() > 0
    # ... and the estimate does reach the action.
    with torch.no_grad():
        for parameter in estimator.parameters():
            parameter.add_(0.5)
    assert not torch.allclose(models.actor(observation.clone())["loc"], out["loc"])
    assert _common.velocity_estimator(_common.make_ppo_models(smoke_config("unused").model, 77, BOX).actor) is None


def test_estimator_settings_are_checked():
    with pytest.raises(ValueError, match=r"model\.velocity_estimator_hidden_sizes=\[32, 0\] must be positive ints"):
        smoke_config("unused", **{"model.velocity_estimator_hidden_sizes": [32, 0]})
    with pytest.raises(ValueError, match=r"loss\.velocity_estimation_coeff=-0\.5 must be a finite number >= 0"):
        smoke_config("unused", **{"loss.velocity_estimation_coeff": -0.5})


def test_training_with_an_estimator_fits_it_in_the_learner_process_and_resumes_exactly(tmp_path):
    """An overlapped run (the learner process gets the env's trunk velocity) logs the estimator's loss and errors,
    moves the estimator and the actor, and resumes bit for bit."""
    overrides = {**ESTIMATOR, "collector.overlap_update": True, "collector.total_frames": 128}
    config = smoke_config(tmp_path / "run", **overrides)
    summary = train_reference.train(config, config_source="estimator")
    assert summary.counters.iterations == 4
    run = tmp_path / "run"
    losses = [v for _, v in read_scalar(run, "loss/loss_velocity_estimation")]
    rmse = [v for _, v in read_scalar(run, "train/velocity_estimate_rmse")]
    assert len(losses) == 4 and all(math.isfinite(v) and v > 0 for v in losses)
    assert all(0 < v < 5 for v in rmse) and len(read_scalar(run, "train/velocity_estimate_mae/x")) == 4
    assert all(v > 0 for _, v in read_scalar(run, "optim/velocity_estimator_grad_norm"))
    checkpoints = run / "checkpoints"
    final, at_2 = load_checkpoint(checkpoints / "latest.pt"), load_checkpoint(checkpoints / "iteration_000002.pt")
    estimator_weights = [n for n in final["actor"] if n.startswith("module.0.module.1.") and n.endswith("weight")]
    assert len(estimator_weights) == 3
    assert all(not torch.equal(final["actor"][n], at_2["actor"][n]) for n in estimator_weights)
    resumed = train_reference.main(["--resume", str(checkpoints / "iteration_000002.pt"),
                                    "--output-dir", str(tmp_path / "resumed")])
    assert resumed.counters.iterations == 4
    assert_same_training_state(load_checkpoint(resumed.checkpoint), final)
    # A checkpoint whose estimator shared the policy's param group (commit 244b8b9's) is refused by name.
    merged = copy.deepcopy(final)
    policy_group, estimator_group = merged["optimizer"]["param_groups"]
    policy_group["params"] = policy_group["params"] + estimator_group["params"]
    merged["optimizer"]["param_groups"] = [policy_group]
    torch.save(merged, tmp_path / "one_group.pt")
    with pytest.raises(ValueError, match=r"cannot resume .*one_group\.pt: its optimizer has 1 param group\(s\), "
                                         r"this config's 2"):
        train_reference.main(["--resume", str(tmp_path / "one_group.pt"), "--output-dir", str(tmp_path / "again")])
    # The policy loader rebuilds the estimator from the checkpoint's meta.model.
    policy = load_policy(checkpoints / "latest.pt")
    assert _common.VELOCITY_ESTIMATE_KEY in policy(TensorDict({"observation": torch.zeros(77)}, [])).keys()


def test_update_fits_the_estimator_and_leaves_ppos_step_as_it_was(tmp_path):
    """In ``ppo_update`` the regression loss moves the estimator only, and its gradient is clipped on its own: PPO's
    step on the actor and the critic is the same at weight 0 and at weight 1000 (one step: later steps see the moved
    estimate). Repeated updates fit the estimate."""
    config = smoke_config(tmp_path, **ESTIMATOR, **{"optim.lr_schedule": "fixed", "optim.lr": 1e-3,
                                                    "loss.ppo_epochs": 1, "loss.num_minibatches": 1})
    models, data = fresh_models_and_batch(config)
    estimator_names = {n for n in models.actor.state_dict() if n.startswith("module.0.module.1.")}
    states, estimation = {}, None
    for coeff in (0.0, 1000.0):
        copies = copy.deepcopy(models)
        advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, copies.actor, copies.critic)
        weighted = train_reference.with_overrides(config, **{"loss.velocity_estimation_coeff": coeff})
        estimation = train_reference.make_velocity_estimation_loss(weighted, copies.actor)
        torch.manual_seed(0)  # the minibatch permutations
        stats = train_reference.ppo_update(data.clone(), advantage, loss_module, optimizer,
                                           train_reference.optimized_parameters(optimizer), config,
                                           estimation=estimation)
        assert math.isfinite(stats["loss/loss_velocity_estimation"]) and stats["train/velocity_estimate_rmse"] > 0
        states[coeff] = (copies.actor.state_dict(), copies.critic.state_dict(), advantage, loss_module, optimizer)
    (still, critic_still, *_), (fitted, critic_fitted, advantage, loss_module, optimizer) = states[0.0], states[1000.0]
    initial = models.actor.state_dict()
    for name in initial:
        if name in estimator_names:
            assert torch.equal(still[name], initial[name]) and not torch.equal(fitted[name], initial[name]), name
        else:
            assert torch.equal(still[name], fitted[name]), name
    assert all(torch.equal(critic_still[n], critic_fitted[n]) for n in critic_still)
    # More updates on the same batch (weight 1000, each clipped to norm 1) fit the estimate.
    flat = data.reshape(-1)
    before = estimation(flat)["state_estimation_rmse"].item()
    for _ in range(40):
        train_reference.ppo_update(data.clone(), advantage, loss_module, optimizer,
                                   train_reference.optimized_parameters(optimizer), config, estimation=estimation)
    assert estimation(flat)["state_estimation_rmse"].item() < 0.5 * before


def test_the_estimator_learns_at_its_own_rate_outside_the_adaptive_schedule(tmp_path):
    config = smoke_config(tmp_path, **ESTIMATOR, **{"optim.lr_schedule": "adaptive", "optim.velocity_estimator_lr": 3e-3})
    models, data = fresh_models_and_batch(config)
    advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, models.actor, models.critic)
    policy_group, estimator_group = optimizer.param_groups
    estimator = _common.velocity_estimator(models.actor)
    assert {id(p) for p in estimator_group["params"]} == {id(p) for p in estimator.parameters()}
    assert not {id(p) for p in policy_group["params"]} & {id(p) for p in estimator.parameters()}
    stats = train_reference.ppo_update(data, advantage, loss_module, optimizer,
                                       train_reference.optimized_parameters(optimizer), config,
                                       estimation=train_reference.make_velocity_estimation_loss(config, models.actor))
    assert estimator_group["lr"] == 3e-3
    assert policy_group["lr"] == stats["optim/lr_end"] != config.optim.lr  # the schedule moved the policy's
    with pytest.raises(ValueError, match=r"optim\.velocity_estimator_lr=0\.0 must be positive"):
        smoke_config(tmp_path, **{"optim.velocity_estimator_lr": 0.0})


def test_in_process_training_with_an_estimator_logs_it(tmp_path):
    config = smoke_config(tmp_path, **ESTIMATOR)
    assert train_reference.train(config).counters.iterations == 3
    assert len(read_scalar(tmp_path, "loss/loss_velocity_estimation")) == 3


def test_init_from_adds_an_estimator_whose_estimate_starts_unread(smoke_run, tmp_path, monkeypatch):
    """A warm start switches the estimator on: the source's MLP gets zero columns for the estimate (the same
    actions), the estimator starts fresh, and the provenance says so; evaluation loads the new checkpoint."""
    source, warm = warm_start_without_updates(smoke_run, monkeypatch, tmp_path / "warm", **ESTIMATOR)
    assert warm["meta"]["init_from"]["velocity_estimator_added"] == [32, 16]
    (source_input,) = [n for n, v in source["actor"].items() if v.ndim == 2 and v.shape[1] == 77
                       and v.shape[0] == 512]
    warm_input = source_input.replace("module.0.module.1.", "module.0.module.3.")
    assert torch.equal(warm["actor"][warm_input][:, :77], source["actor"][source_input])
    assert torch.equal(warm["actor"][warm_input][:, 77:], torch.zeros(512, 3))
    observation = TensorDict({"observation": torch.randn(32, 77, generator=torch.Generator().manual_seed(2))}, [32])
    monkeypatch.undo()
    source_policy = load_policy(smoke_run[0] / "checkpoints" / "latest.pt")
    warm_path = tmp_path / "warm" / "checkpoints" / "latest.pt"
    warm_policy = load_policy(warm_path)
    # The warm run's one iteration moved only the normalizer's statistics: with the source's, the same actions.
    warm_policy.actor.module[0].module[0].module.load_state_dict(source["normalizer"])
    torch.testing.assert_close(warm_policy(observation.clone())["action"], source_policy(observation.clone())["action"],
                               rtol=1e-5, atol=1e-5)
    output = tmp_path / "eval.json"
    evaluate_reference.main([str(warm_path), "--episodes", "2", "--num-envs", "2", "--episode-length", "0.25",
                             "--terrains", "flat", "--output", str(output)])
    flat = json.loads(output.read_text())["results"]["flat"]
    assert flat["episodes"] == 2
    # The report has the estimate's error (its xy distance from the trunk's velocity) and forward bias.
    assert flat["velocity_estimate_error"]["mean"] > 0 and math.isfinite(flat["velocity_estimate_bias_x"]["mean"])
    # From an estimator checkpoint onto a history config: the MLP's new columns go between the observation's and the
    # estimate's, at 0; the estimator's input layer widens with zero columns too.
    marked = load_checkpoint(warm_path)
    marked["actor"][warm_input][:, 77:] = 0.5
    torch.save(marked, tmp_path / "marked.pt")
    monkeypatch.setattr(train_reference, "ppo_update", lambda *args, **kwargs: {})
    history = load_checkpoint(train_reference.train(
        smoke_config(tmp_path / "history", **ESTIMATOR, **{"task.observation_history": 1, "collector.total_frames": 32}),
        init_from=tmp_path / "marked.pt").checkpoint)
    monkeypatch.undo()
    widened = history["actor"][warm_input]
    assert widened.shape == (512, 110) and torch.equal(widened[:, :77], marked["actor"][warm_input][:, :77])
    assert torch.equal(widened[:, 77:107], torch.zeros(512, 30)) and torch.equal(widened[:, 107:], torch.full((512, 3), 0.5))
    estimator_input = "module.0.module.1.module.0.weight"
    assert torch.equal(history["actor"][estimator_input][:, :77], marked["actor"][estimator_input])
    assert torch.equal(history["actor"][estimator_input][:, 77:], torch.zeros(32, 30))
    # The other way round is refused: a warm start cannot drop an estimator.
    with pytest.raises(ValueError, match=r"velocity_estimator_hidden_sizes: checkpoint \[32, 16\] vs \[\].*switch "
                                         r"model\.velocity_estimator_hidden_sizes on"):
        train_reference.train(smoke_config(tmp_path / "back"), init_from=warm_path)


def test_add_velocity_estimator_refuses_an_actor_that_has_one():
    with_estimator = _models().actor.state_dict()
    with pytest.raises(ValueError, match="do not match an actor without a velocity estimator"):
        _common.add_velocity_estimator(with_estimator, with_estimator, 77)


def test_evaluation_pairs_each_estimate_with_the_velocity_of_its_own_step():
    """The estimate made from step t's observation is scored against step t's trunk velocity (the rollout's root),
    not the next step's."""
    policy = _common.DeterministicPolicy(_models().actor)
    env = evaluate_reference.make_eval_env("flat", 2, 0.25, "training", 0)
    try:
        with torch.no_grad():
            rollout = env.rollout(12, policy, break_when_any_done=False)
    finally:
        env.close()
    records = evaluate_reference.episode_records(rollout, None)
    assert all(r["velocity_estimate_error"] > 0 for r in records)  # an untrained estimator
    rollout[_common.VELOCITY_ESTIMATE_KEY] = rollout["robot", "base_lin_vel"].clone()
    assert all(r["velocity_estimate_error"] == 0 and r["velocity_estimate_bias_x"] == 0
               for r in evaluate_reference.episode_records(rollout, None))
    rollout[_common.VELOCITY_ESTIMATE_KEY] = rollout["next", "robot", "base_lin_vel"].clone()
    assert all(r["velocity_estimate_error"] > 0 for r in evaluate_reference.episode_records(rollout, None))

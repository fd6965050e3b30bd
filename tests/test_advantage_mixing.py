"""Advantage mixing: the reward split, the multi-objective GAE and the per-group PPO loss, on real modules."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Composite
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import check_env_specs
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from losses import AdvantageMixingPPOLoss, MultiObjectiveGAE, per_dimension_log_prob
from pamp import physics as pamp_physics
from pamp.robots import layout
from recipes import _common, train_reference
from transforms import RewardSplit

from tests.test_train_reference import SMOKE_CONFIG, assert_same_training_state, read_scalar, smoke_config

GROUPS = train_reference.MIXING_ACTION_GROUPS
MIXING = {"loss.advantage_mixing.arm_terms": ["track_ee_pos", "track_ee_ori"],
          "loss.advantage_mixing.beta": [0.0, 1.0], "loss.advantage_mixing.iterations": [0, 2]}
ARM_TERMS = MIXING["loss.advantage_mixing.arm_terms"]


def _models(value_size: int = 2) -> _common.PPOModels:
    config = _common.load_config(SMOKE_CONFIG, train_reference.ReferenceTrainConfig)
    box = _common.bounded_action_spec([-1.0] * layout.NUM_ACTIONS, [1.0] * layout.NUM_ACTIONS)
    return _common.make_ppo_models(config.model, 77, box, value_size=value_size)


def _collected_batch(models: _common.PPOModels, size: int = 256, seed: int = 0) -> TensorDict:
    """Actions sampled by the actor (as a collector stores them), then the actor's weights moved a little."""
    torch.manual_seed(seed)
    batch = TensorDict({"observation": torch.randn(size, 77)}, [size])
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        models.actor(batch)
        for parameter in models.actor.parameters():
            parameter.add_(0.02 * torch.randn_like(parameter))
    return batch


def _loss(models: _common.PPOModels, beta: float, **kwargs) -> AdvantageMixingPPOLoss:
    return AdvantageMixingPPOLoss(models.actor, models.critic, action_groups=GROUPS, beta=beta, entropy_bonus=False,
                                  **kwargs)


def test_per_dimension_log_probs_give_the_tanh_normal_ratio():
    models = _models()
    batch = _collected_batch(models)
    current = models.actor.get_dist(batch.clone())
    behaviour = models.actor.build_dist_from_params(batch)
    action = batch["action"]
    per_dimension = per_dimension_log_prob(current, action) - per_dimension_log_prob(behaviour, action)
    assert per_dimension.shape == action.shape
    sample_log_prob = ClipPPOLoss(models.actor, models.critic).tensor_keys.sample_log_prob  # the collector's
    full = current.log_prob(action) - batch[sample_log_prob]
    torch.testing.assert_close(per_dimension.sum(-1), full, atol=2e-4, rtol=0)


def test_group_log_weights_add_up_to_the_single_ratio_and_kl():
    models = _models()
    batch = _collected_batch(models)
    loss = _loss(models, beta=0.5)
    log_weight, _, kl_approx, _ = loss._log_weight(batch.clone(), batch.shape)
    assert log_weight.shape == (256, 2)
    single, _, single_kl, _ = ClipPPOLoss(models.actor, models.critic)._log_weight(batch.clone(), batch.shape)
    torch.testing.assert_close(log_weight.sum(-1, keepdim=True), single, atol=2e-4, rtol=0)
    torch.testing.assert_close(kl_approx, single_kl, atol=2e-4, rtol=0)
    # The stored behaviour log-probabilities are used as given, and are what the batch's parameters give.
    stored = batch.clone().set("sample_group_log_prob", loss.behaviour_group_log_prob(batch))
    torch.testing.assert_close(loss._log_weight(stored, batch.shape)[0], log_weight)


def _standardized(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean(0)) / x.std(0)  # TorchRL's: the unbiased std


MIXING_03 = torch.tensor([[1.0, 0.3], [0.3, 1.0]])


def test_on_policy_objective_is_the_sum_of_the_groups_mixed_advantages():
    models = _models()
    batch = _collected_batch(models)
    with torch.no_grad():  # on-policy: the batch's log-probabilities are the current actor's, the ratios 1
        batch.update(models.actor.get_dist_params(batch.clone()).select("loc", "scale"))
    advantage = torch.randn(256, 2) * torch.tensor([3.0, 0.5]) + torch.tensor([1.0, -2.0])
    batch["advantage"], batch["value_target"] = advantage, torch.randn(256, 2)
    expected = -(advantage @ MIXING_03.T).sum(-1).mean()  # the groups' surrogates add up
    out = _loss(models, beta=0.3, normalize_advantage=False)(batch)
    torch.testing.assert_close(out["loss_objective"], expected, atol=1e-4, rtol=1e-5)
    assert expected.abs() > 0.5  # not a comparison of two zeros
    assert out["explained_variance"].shape == (2,) and out["ESS"].shape == (2,)


@pytest.mark.parametrize("standardize", ["groups", "objectives"])
def test_standardize_modes(standardize):
    models = _models()
    advantage = torch.randn(256, 2) * torch.tensor([3.0, 0.5]) + torch.tensor([1.0, -2.0])
    loss = _loss(models, beta=0.3, normalize_advantage=True, standardize=standardize)
    mixed = loss._maybe_normalize_advantage(advantage, TensorDict({}, [256]), update_norm=False) / loss.num_groups
    expected = (_standardized(advantage @ MIXING_03.T) if standardize == "groups"
                else _standardized(advantage) @ MIXING_03.T)
    torch.testing.assert_close(mixed, expected, atol=1e-5, rtol=1e-5)


def test_beta_one_weights_every_group_by_the_summed_rewards_advantage():
    """standardize="groups" at beta 1: each group's weight is plain PPO's standardized advantage of the sum."""
    models = _models()
    loss = _loss(models, beta=1.0, normalize_advantage=True)
    advantage = torch.randn(512, 2) * torch.tensor([4.0, 0.3])
    batch = TensorDict({}, [512])
    mixed = loss._maybe_normalize_advantage(advantage, batch, update_norm=False) / loss.num_groups
    plain = _standardized(advantage.sum(-1, keepdim=True))
    torch.testing.assert_close(mixed, plain.expand(512, 2), atol=1e-5, rtol=1e-5)


def _leg_gradient(models: _common.PPOModels, batch: TensorDict, beta: float) -> torch.Tensor:
    """The gradient of the objective on the legs' part of the actor's output layer."""
    loss = _loss(models, beta=beta, normalize_advantage=False)
    models.actor.zero_grad()
    loss(batch.clone())["loss_objective"].backward()
    output_layer = [p for name, p in models.actor.named_parameters() if p.ndim == 2][-1]  # (19, hidden)
    return output_layer.grad[: layout.NUM_LEG_JOINTS].clone()


def test_without_mixing_the_legs_learn_from_the_locomotion_advantage_alone():
    models = _models()
    batch = _collected_batch(models)
    batch["value_target"] = torch.zeros(256, 2)
    batch["advantage"] = torch.randn(256, 2)
    other_arm = batch.clone()
    other_arm["advantage"][:, 1] = torch.randn(256)  # only the arm objective's advantage differs
    for beta, same in ((0.0, True), (0.5, False)):
        first, second = _leg_gradient(models, batch, beta), _leg_gradient(models, other_arm, beta)
        assert first.abs().sum() > 0
        assert torch.allclose(first, second) is same, beta


def test_multi_objective_gae_is_one_gae_per_column():
    torch.manual_seed(0)
    critic = TensorDictModule(torch.nn.Linear(4, 2), in_keys=["obs"], out_keys=["state_value"])
    done = torch.zeros(3, 6, 1, dtype=torch.bool)
    done[:, 2] = True
    batch = TensorDict({"obs": torch.randn(3, 6, 4),
                        "next": {"obs": torch.randn(3, 6, 4), "objective_reward": torch.randn(3, 6, 2),
                                 "done": done, "terminated": done.clone()}}, [3, 6])
    gae = MultiObjectiveGAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)
    gae.set_keys(reward="objective_reward")
    with torch.no_grad():
        gae(batch)
    assert batch["advantage"].shape == (3, 6, 2) and batch["next", "done"].shape == (3, 6, 1)  # flags unchanged
    for column in range(2):
        single = TensorDictModule(lambda x, c=column: critic.module(x)[..., c:c + 1], in_keys=["obs"],
                                  out_keys=["state_value"])
        reference = batch.exclude("advantage", "value_target", "state_value", ("next", "state_value")).clone()
        reference["next", "reward"] = batch["next", "objective_reward"][..., column:column + 1]
        with torch.no_grad():
            GAE(gamma=0.99, lmbda=0.95, value_network=single, average_gae=False)(reference)
        torch.testing.assert_close(reference["advantage"][..., 0], batch["advantage"][..., column])
        torch.testing.assert_close(reference["value_target"][..., 0], batch["value_target"][..., column])


def test_reward_split_on_the_stage1_env_adds_up_to_its_reward():
    config = smoke_config(Path("unused"), **MIXING)
    env = train_reference.make_train_env(config)
    try:
        check_env_specs(env)
        rollout = env.rollout(40, break_when_any_done=False)
    finally:
        env.close()
    nxt = rollout["next"]
    split = nxt[train_reference.OBJECTIVE_REWARD_KEY]
    assert split.shape == (2, 40, 2)
    weights = config.task.locomotion_config(config.env.episode_length).reward_weights
    dt = pamp_physics.CONTROL_TIMESTEP
    columns = [sum(weights[name] * dt * nxt["reward_terms", name] for name in weights if (name in ARM_TERMS) == arm)
               for arm in (False, True)]
    torch.testing.assert_close(split, torch.cat(columns, -1), atol=1e-5, rtol=0)
    # The columns add up to the reward wherever the env did not clip it at zero (only_positive_rewards)...
    total = split.sum(-1, keepdim=True)
    unclipped = total > 0
    assert unclipped.any() and split[..., 1].abs().sum() > 0
    torch.testing.assert_close(total[unclipped], nxt["reward"][unclipped], atol=1e-5, rtol=0)
    # ... and where it did, the locomotion column keeps its own (negative) terms instead of minus the arm's.
    assert torch.all(nxt["reward"][~unclipped] == 0)


@pytest.mark.parametrize("objectives, match", [
    ({"all": None}, "at least two"),
    ({"a": None, "b": None}, "at most one"),
    ({"a": None, "b": {"x": math.nan}}, "coefficient nan"),
    ({"a": None, "b": {"x": 1.0}, "c": {"x": 2.0}}, "term 'x' is in objectives 'b' and 'c'"),
    ({"a": None, "b": {}}, "objective 'b' needs a non-empty mapping"),
])
def test_reward_split_refuses_bad_objectives(objectives, match):
    with pytest.raises(ValueError, match=match):
        RewardSplit(objectives)


def test_reward_split_names_bad_shapes_missing_terms_and_a_missing_env():
    split = RewardSplit({"rest": None, "arm": {("reward_terms", "ee"): 2.0}})
    data = TensorDict({"reward": torch.ones(4, 1), "reward_terms": {"ee": torch.full((4, 1), 0.25)}}, [4])
    torch.testing.assert_close(split.split(data), torch.tensor([[0.5, 0.5]] * 4))
    flat_term = data.clone()
    flat_term.set(("reward_terms", "ee"), torch.zeros(4))
    with pytest.raises(ValueError, match=r"term \('reward_terms', 'ee'\) has shape \(4,\), the reward \(4, 1\)"):
        split.split(flat_term)
    with pytest.raises(ValueError, match=r"'reward' has shape \(4,\)"):
        split.split(TensorDict({"reward": torch.ones(4), "reward_terms": {"ee": torch.ones(4)}}, [4]))
    with pytest.raises(KeyError, match=r"no entry \('reward_terms', 'ee'\)"):
        split.split(data.exclude(("reward_terms", "ee")))
    with pytest.raises(RuntimeError, match="append the transform to a TransformedEnv"):
        split.transform_observation_spec(Composite())


def test_advantage_mixing_refuses_bad_input():
    models = _models()
    with pytest.raises(ValueError, match=r"action_groups=\[\[0, 1\], \[1, 2\]\]"):
        AdvantageMixingPPOLoss(models.actor, models.critic, action_groups=[[0, 1], [1, 2]])
    with pytest.raises(ValueError, match="beta=1.5"):
        _loss(models, beta=1.5)
    with pytest.raises(ValueError, match="delay_actor"):
        _loss(models, beta=0.0, delay_actor=True)
    with pytest.raises(ValueError, match="standardize='batch'"):
        _loss(models, beta=0.0, standardize="batch")
    uncovered = AdvantageMixingPPOLoss(models.actor, models.critic, action_groups=[range(12), range(12, 18)])
    with pytest.raises(ValueError, match=r"must cover the action's dimensions 0\.\.18 exactly"):
        uncovered.behaviour_group_log_prob(_collected_batch(models))
    batch = _collected_batch(models)
    batch["advantage"], batch["value_target"] = torch.randn(256, 3), torch.randn(256, 2)
    with pytest.raises(ValueError, match=r"shape \(256, 3\)"):
        _loss(models, beta=0.0)(batch)
    with pytest.raises(ValueError, match="unknown terms \\['track_ee'\\]"):
        smoke_config(Path("unused"), **{"loss.advantage_mixing.arm_terms": ["track_ee"]})
    unweighted = smoke_config(Path("unused"), **MIXING, **{"task.reward_weight_overrides": {"track_ee_ori": 0.0}})
    with pytest.raises(ValueError, match=r"arm_terms \['track_ee_ori'\] have reward weight 0"):
        train_reference.objective_reward_split(unweighted)


@pytest.fixture(scope="module")
def mixing_run(tmp_path_factory) -> Path:
    """The smoke config with advantage mixing, 3 on-policy iterations (beta 0, 0.5, 1)."""
    run_dir = tmp_path_factory.mktemp("mixing")
    train_reference.train(smoke_config(run_dir, **MIXING), config_source="mixing")
    return run_dir


def test_mixing_run_logs_each_objective_and_resumes_exactly(mixing_run, tmp_path):
    assert [v for _, v in read_scalar(mixing_run, "loss/advantage_mixing_beta")] == [0.0, 0.5, 1.0]
    for name in train_reference.MIXING_OBJECTIVES:
        for scalar in ("loss/explained_variance", "train/advantage_std", "train/objective_reward"):
            values = [v for _, v in read_scalar(mixing_run, f"{scalar}/{name}")]
            assert len(values) == 3 and all(math.isfinite(v) for v in values), (scalar, name, values)
    final = _common.load_checkpoint(mixing_run / "checkpoints" / "latest.pt")
    value_head = [v for k, v in final["critic"].items() if v.ndim == 2][-1]
    assert value_head.shape[0] == 2
    resumed = train_reference.main(["--resume", str(mixing_run / "checkpoints" / "iteration_000002.pt"),
                                    "--output-dir", str(tmp_path / "resumed")])
    assert resumed.counters.iterations == 3
    assert_same_training_state(_common.load_checkpoint(resumed.checkpoint), final)


def test_overlapped_mixing_run_resumes_exactly(tmp_path):
    """The learner process computes the behaviour group log-probabilities before it replaces loc and scale."""
    overrides = {**MIXING, "collector.overlap_update": True, "collector.total_frames": 128,
                 "optim.lr_schedule": "adaptive"}
    train_reference.train(smoke_config(tmp_path / "overlap", **overrides), config_source="overlap mixing")
    assert [v for _, v in read_scalar(tmp_path / "overlap", "loss/advantage_mixing_beta")] == [0.0, 0.5, 1.0, 1.0]
    checkpoints = tmp_path / "overlap" / "checkpoints"
    resumed = train_reference.main(["--resume", str(checkpoints / "iteration_000002.pt"),
                                    "--output-dir", str(tmp_path / "resumed")])
    assert resumed.counters.iterations == 4
    assert_same_training_state(_common.load_checkpoint(resumed.checkpoint),
                               _common.load_checkpoint(checkpoints / "latest.pt"))


def test_init_from_a_one_value_critic_widens_its_head(mixing_run, tmp_path, monkeypatch):
    source = tmp_path / "source"
    train_reference.train(smoke_config(source), config_source="one value")
    source_critic = _common.load_checkpoint(source / "checkpoints" / "latest.pt")["critic"]
    monkeypatch.setattr(train_reference, "ppo_update", lambda *args, **kwargs: {})  # the weights as loaded
    config = smoke_config(tmp_path / "widened", **MIXING, **{"collector.total_frames": 32})
    train_reference.train(config, init_from=source / "checkpoints" / "latest.pt")
    widened = _common.load_checkpoint(tmp_path / "widened" / "checkpoints" / "latest.pt")["critic"]
    head = [key for key, value in source_critic.items() if value.ndim and value.shape[0] == 1]
    assert len(head) == 2  # the output layer's weight and bias
    for key, value in source_critic.items():
        if key.rsplit(".", 1)[-1] not in ("weight", "bias"):
            continue  # the shared observation normalizer's statistics, updated after the (skipped) update
        if key in head:
            assert widened[key].shape[0] == 2
            assert torch.equal(widened[key][:1], value) and not widened[key][1:].any()
        else:
            assert torch.equal(widened[key], value)
    # A two-value critic does not narrow back into a one-value run.
    with pytest.raises(ValueError, match=r"init_from .*latest\.pt: critic entry .* cannot become"):
        train_reference.train(smoke_config(tmp_path / "narrow"), init_from=mixing_run / "checkpoints" / "latest.pt")


def test_the_overlapped_learner_takes_the_collecting_policys_group_log_probs():
    """``overlapped_update_batch``: group log-probabilities from the collected loc/scale, then the current policy's."""
    models = _models()
    batch = _collected_batch(models)  # loc and scale of the collecting policy; the actor has moved since
    config = smoke_config(Path("unused"), **MIXING, **{"optim.lr_schedule": "adaptive"})
    loss = _loss(models, beta=0.0)
    expected = loss.behaviour_group_log_prob(batch)
    prepared = train_reference.overlapped_update_batch(batch.clone(), models.actor, loss, config)
    torch.testing.assert_close(prepared["sample_group_log_prob"], expected)
    current = models.actor.get_dist_params(batch.select("observation").clone())
    assert torch.equal(prepared["loc"], current["loc"]) and not torch.equal(prepared["loc"], batch["loc"])

"""Partial AMP as reusable TorchRL parts.

* :class:`AMPDiscriminator` -- MLP D(phi(s), phi(s')) with an input normaliser fitted on reference data.
* :class:`PartialAMPLoss` -- least-squares discriminator loss (input or parameter gradient
  penalty, output-layer weight decay), the style reward and the task/style reward combiner.
* :class:`AdvantageMixingPPOLoss`, :class:`MultiObjectiveGAE` -- ``ClipPPOLoss`` with one ratio per action
  group and per-objective advantages mixed across groups (advantage mixing, for a legged manipulator's
  legs and arm).
* :class:`ActionImitationLoss` -- the mean squared error of some of a policy's deterministic actions to a
  teacher's (an IK solution, say), added to PPO's losses so that a scaffolded action group still learns.
* :class:`StateEstimationLoss` -- the mean squared error of an estimator (inside the policy, say) to a privileged
  target in the batch (the trunk's velocity), added to PPO's losses: concurrent state estimation.
* :class:`ReferenceTransitions` -- a replay buffer of reference (phi(s), phi(s')) pairs saved to
  disk and loaded back memory-mapped, with its projection spec and provenance.

The package depends on torch/tensordict/torchrl only (no MuJoCo, dm_control or ``pamp``).

Training-loop pattern (PPO + style reward; see ``docs/partial_amp.md``)::

    projection = StateProjection.partial(layout)                          # phi(s): 27 entries
    env = TransformedEnv(base_env, projection)                            # writes amp_state
    reference = ReferenceTransitions.load(path, expected_spec=projection.spec)
    discriminator = AMPDiscriminator(projection.out_size, projection_spec=projection.spec)
    discriminator.fit_normalizer(reference)                               # raw reference data, once
    amp_loss = PartialAMPLoss(discriminator)                               # w_task 1.0, w_style 1.75
    disc_optim = torch.optim.Adam(amp_loss.parameters(), lr=1e-4)         # the discriminator lr knob

    for data in collector:                                                # [num_envs, T] rollout
        amp_loss.combine_rewards(data)        # ("next","reward") = w_task r_task + w_style r_style
        with torch.no_grad():
            gae(data)                         # advantages on the combined reward
        policy_buffer.extend(data.reshape(-1))
        for epoch in range(ppo_epochs):
            for _ in range(num_minibatches):
                ppo_out = ppo_loss(policy_buffer.sample())                # ClipPPOLoss
                sum(v for k, v in ppo_out.items() if k.startswith("loss_")).backward()
                ppo_optim.step(); ppo_optim.zero_grad()
            for _ in range(discriminator_updates_per_epoch):             # updates-per-iteration knob
                batch = policy_buffer.sample()
                batch.set("reference", reference.sample(batch.shape[0]))
                d_out = amp_loss(batch)
                sum(v for k, v in d_out.items() if k.startswith("loss_")).backward()
                disc_optim.step(); disc_optim.zero_grad()
        log(d_out["d_policy_mean"], d_out["style_reward_mean"], ...)    # watch for saturation
"""

from losses.action_imitation import ActionImitationLoss
from losses.advantage_mixing import AdvantageMixingPPOLoss, MultiObjectiveGAE, per_dimension_log_prob
from losses.amp import GRADIENT_PENALTY_MODES, AMPDiscriminator, PartialAMPLoss, least_squares_style_reward
from losses.reference_storage import (
    ReferenceProvenance,
    ReferenceTransitions,
    check_projection_spec,
    normalize_projection_spec,
)
from losses.state_estimation import StateEstimationLoss

__all__ = [
    "AMPDiscriminator",
    "ActionImitationLoss",
    "AdvantageMixingPPOLoss",
    "GRADIENT_PENALTY_MODES",
    "PartialAMPLoss",
    "ReferenceProvenance",
    "ReferenceTransitions",
    "StateEstimationLoss",
    "check_projection_spec",
    "least_squares_style_reward",
    "MultiObjectiveGAE",
    "normalize_projection_spec",
    "per_dimension_log_prob",
]

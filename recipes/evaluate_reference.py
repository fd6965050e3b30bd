"""Evaluates a stage-1 reference policy: survival, tracking errors and gait, on flat ground and the rough mix.

Usage::

    python recipes/evaluate_reference.py runs/reference/checkpoints/latest.pt --episodes 100 --output eval.json

Each episode lasts ``--episode-length`` s (the paper's 20 s) with domain randomization and
observation noise on (the training MDP), in pamp's ``evaluation`` physics unless ``--physics``
says otherwise; the policy acts with its mean action. Per terrain the JSON reports, as
mean / 95 % confidence half-width / count over episodes:

* ``survival_rate``: share of episodes that reach the time limit without a termination (with the normal
  approximation's ``ci95`` and the Wilson interval ``wilson95``);
* the paper's tracking errors (``pamp.tasks.locomotion.TRACKING_METRICS``): linear-velocity,
  yaw-rate (``ang_vel_error``), heading, end-effector position and orientation errors, each the
  per-episode mean over its steps;
* ``ee_command_correlation`` per axis (x, y, z of the trunk frame): Pearson correlation of the
  commanded and the reached EE position over an episode's steps. It tells an arm that follows
  its commands (near 1) from one that holds a pose (near 0): both can have similar errors,
  since an arm held at the centre of the command box is 0.26 m from a uniform command on average;
* ``speed_by_command``: the measured forward speed (mean and standard deviation over steps, pooled over
  episodes) in bins of the commanded speed (``SPEED_BIN_EDGES``), leaving out the first second after each
  episode start and command change. It tells a policy that walks at the commanded speed from one that
  stands for slow commands and overshoots fast ones, which can have the same mean lin-vel error;
* ``ee_error_by_reach``: the EE position error (pooled over the settled steps, as above, after EE command
  changes) in bins of the commanded forward reach (split at ``EE_REACH_BIN_EDGES``): whether the arm misses the
  near commands, which need a folded arm, or all of them;
* ``settled``: the linear-velocity and EE position errors over the settled steps only (``SPEED_SETTLE_STEPS``
  past the episode start and every command resampling), per-episode means as above: the tracking once the
  robot has answered a new command, without the spawn drop and the accelerations after each change;
* gait (needs ``("robot", "foot_contact_force")`` in the env output): per-foot duty factor (share
  of steps with a net foot contact force above ``--contact-threshold``); Pearson correlations of the contact
  signals of the diagonal pairs (FL with RR, FR with RL), of the lateral pairs (FL with RL, FR with RR) and of
  the two diagonal pairs' contact counts; and each pair's relative phase (``phase/...``, :func:`relative_phases`):
  where in the stride of one foot the other touches down, 0 for feet that move together and 0.5 for feet in
  antiphase, with its regularity (``phase_regularity/...``, 1 for a constant phase). A trot has diagonal phases
  0 and lateral and front phases 0.5; a pace lateral phases 0; a bound a front phase 0. ``gait_walking`` holds
  the same over the settled steps of commands >= ``WALKING_GAIT_SPEED`` (the whole-episode figures mix in the
  standing, when all feet are down).

On the rough mix every round of ``--num-envs`` episodes places the envs on new tiles (curriculum level and
column) of a stratified schedule (:func:`tile_schedule`, seeded by ``--seed``): the episodes cycle through
every tile of the grid in shuffled orders, so each tile is visited ``episodes / tiles`` times give or take one,
the terrain types in their column proportions and the levels uniformly. (Until session 20 every round replayed
the first round's tiles, so 512 episodes of 64 envs were 8 visits to 64 tiles, and the Wilson interval treated
them as independent; figures before then are not comparable.) The JSON lists how many episodes ran on each
level, the number of distinct tiles, the survival rate per level (``survival_by_level``) and per terrain type
(``survival_by_terrain_type``: ``LocomotionTask.terrain_type``, the tile type of the env's column), so that a
low rough-mix survival shows where the robot falls. ``--episodes`` must be a multiple of ``--num-envs``: a
partial last round would drop the envs of the last columns.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from pamp import physics as pamp_physics
from pamp.envs import make_locomotion_env
from pamp.robots import layout as robot_layout
from pamp.tasks.locomotion import TRACKING_METRICS, LocomotionConfig
from pamp.tasks.rewards import FOOT_CONTACT_THRESHOLD
from recipes._common import (VELOCITY_ESTIMATE_KEY, checkpoint_locomotion_config, curriculum_states, load_checkpoint,
                             load_curriculum_states, mean_ci95, policy_from_checkpoint, proportion_ci95, terrain_types)

FOOT_CONTACT_KEY = ("robot", "foot_contact_force")
EE_COMMAND_KEY, EE_POSITION_KEY = ("commands", "ee_pos"), ("robot", "ee_pos")  # both in the trunk frame
SPEED_COMMAND_KEY, SPEED_KEY = ("commands", "lin_vel"), ("robot", "base_lin_vel")  # x: forward
#: Edges (m/s) of the commanded-speed bins of ``speed_by_command``. The commands are 0 (stand) or within the
#: paper's 0.1-1.0 m/s, so the first bin holds the stand commands only.
SPEED_BIN_EDGES = (0.0, 0.1, 0.3, 0.5, 0.7, 0.85, 1.0)
#: Decimals commands are rounded to before binning: a float32 0.7 (0.69999999) belongs to the 0.70 bin.
_SPEED_COMMAND_DECIMALS = 5
#: Steps after an episode start or a command change that ``speed_by_command`` leaves out (1 s at 60 Hz).
SPEED_SETTLE_STEPS = round(1.0 / pamp_physics.CONTROL_TIMESTEP)
#: Inner edges (m) of the commanded EE forward reach (trunk-frame x) for ``ee_error_by_reach``, whose outer bins are
#: open (the paper's commands span 0.1-0.6 m; a config may widen them): 0.25 m, below which a full-pose IK solution
#: needs a folded arm (docs/stage1_training_notes.md, session 13), and 0.40 m.
EE_REACH_BIN_EDGES = (0.25, 0.40)
TERRAINS = ("flat", "rough")
#: Commanded speed (m/s) from which ``gait_walking`` counts a settled step as walking: the gait of a
#: whole episode mixes in the standing and the slow commands, which a trot and a pace both stand for.
WALKING_GAIT_SPEED = 0.5
#: Fewest walking steps (1 s) an episode needs for its ``gait_walking`` statistics.
WALKING_GAIT_MIN_STEPS = round(1.0 / pamp_physics.CONTROL_TIMESTEP)
#: Diagonal leg pairs of a trot, as indices into ``pamp.robots.layout.FOOT_NAMES`` (FL, FR, RL, RR).
DIAGONAL_PAIRS = ((robot_layout.FOOT_NAMES.index("FL"), robot_layout.FOOT_NAMES.index("RR")),
                  (robot_layout.FOOT_NAMES.index("FR"), robot_layout.FOOT_NAMES.index("RL")))
#: Lateral leg pairs (one side each), which a pace moves together.
LATERAL_PAIRS = ((robot_layout.FOOT_NAMES.index("FL"), robot_layout.FOOT_NAMES.index("RL")),
                 (robot_layout.FOOT_NAMES.index("FR"), robot_layout.FOOT_NAMES.index("RR")))
#: The front pair, which a bound moves together.
FRONT_PAIR = (robot_layout.FOOT_NAMES.index("FL"), robot_layout.FOOT_NAMES.index("FR"))
#: Pairs whose relative phase the gait report gives (:func:`relative_phases`).
PHASE_PAIRS = (*DIAGONAL_PAIRS, *LATERAL_PAIRS, FRONT_PAIR)
#: Name prefixes of the per-episode gait statistics (:func:`gait_statistics`).
GAIT_PREFIXES = ("duty_factor/", "correlation/", "phase/", "phase_regularity/")
#: Tracking metrics also reported over the settled steps (``settled``).
SETTLED_METRICS = ("lin_vel_error", "ee_pos_error")
#: Command entries whose changes mark a resampling (they are drawn together; ``settled`` starts after each).
RESAMPLED_COMMAND_KEYS = (SPEED_COMMAND_KEY, EE_COMMAND_KEY)


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation; NaN when either signal is constant (e.g. all feet down while standing)."""
    # np.ptp, not std: a float32 constant's std can be a rounding residue that corrcoef turns into 0/0.
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def _checked_contact(contact: np.ndarray, steps: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``contact`` as a ``(T, 4)`` bool array and ``steps`` as a ``(T,)`` bool mask (all steps when None)."""
    contact = np.asarray(contact)
    if contact.ndim != 2 or contact.shape[1] != len(robot_layout.FOOT_NAMES) or contact.dtype != np.bool_:
        raise ValueError(f"contact must be a (T, {len(robot_layout.FOOT_NAMES)}) bool array, got "
                         f"{contact.dtype} {contact.shape}")
    steps = np.ones(contact.shape[0], dtype=bool) if steps is None else np.asarray(steps)
    if steps.shape != contact.shape[:1] or steps.dtype != np.bool_:
        raise ValueError(f"steps must be a ({contact.shape[0]},) bool mask, got {steps.dtype} {steps.shape}")
    return contact, steps


def gait_statistics(contact: np.ndarray, steps: np.ndarray | None = None) -> dict[str, float]:
    """Duty factors, contact correlations and relative phases of one episode's ``(T, 4)`` boolean contacts, over the
    ``steps`` (a ``(T,)`` bool mask; all steps when None)."""
    contact, steps = _checked_contact(contact, steps)
    signal = contact[steps].astype(np.float64)
    stats = {f"duty_factor/{foot}": float(signal[:, i].mean()) if len(signal) else float("nan")
             for i, foot in enumerate(robot_layout.FOOT_NAMES)}
    names = robot_layout.FOOT_NAMES
    for i, j in (*DIAGONAL_PAIRS, *LATERAL_PAIRS):
        stats[f"correlation/{names[i]}_{names[j]}"] = _correlation(signal[:, i], signal[:, j])
    (a, b), (c, d) = DIAGONAL_PAIRS
    stats["correlation/diagonal_pairs"] = _correlation(signal[:, a] + signal[:, b], signal[:, c] + signal[:, d])
    stats.update(relative_phases(contact, steps))
    return stats


def relative_phases(contact: np.ndarray, steps: np.ndarray | None = None) -> dict[str, float]:
    """Relative phase of each :data:`PHASE_PAIRS` pair (A, B) in one episode's ``(T, 4)`` boolean contacts.

    Every touchdown of A inside a stride of B (from one touchdown of B to the next, all its steps within ``steps``)
    gives the share of that stride elapsed, an angle on the circle. ``phase/A_B`` is the distance of their circular
    mean from 0, in [0, 0.5]: 0 for feet that touch down together, 0.5 for feet in antiphase. ``phase_regularity/A_B``
    is the mean's resultant length: 1 when every touchdown keeps the same phase, near 0 when the phase wanders. Both
    are NaN without a qualifying touchdown (e.g. standing). Unlike the contact correlations, neither depends on the
    duty factor, and a small lag lowers the regularity only a little.
    """
    contact, steps = _checked_contact(contact, steps)
    # A stretch of consecutive valid steps keeps one id: a stride counts only when it lies inside one stretch.
    stretch = np.cumsum(~steps)
    touchdowns = [np.flatnonzero(contact[1:, foot] & ~contact[:-1, foot]) + 1 for foot in range(contact.shape[1])]
    names = robot_layout.FOOT_NAMES
    stats = {}
    for i, j in PHASE_PAIRS:
        first, second = touchdowns[i], touchdowns[j]
        phase = np.empty(0)
        if first.size and second.size >= 2:
            stride = np.searchsorted(second, first, side="right") - 1  # B's stride that each A touchdown lies in
            inside = (stride >= 0) & (stride < second.size - 1)
            start, end, touchdown = second[stride[inside]], second[stride[inside] + 1], first[inside]
            valid = steps[start] & steps[end] & (stretch[start] == stretch[end])
            phase = (touchdown - start)[valid] / (end - start)[valid]
        key = f"{names[i]}_{names[j]}"
        if phase.size == 0:
            stats[f"phase/{key}"] = stats[f"phase_regularity/{key}"] = float("nan")
            continue
        resultant = np.exp(2j * np.pi * phase).mean()
        mean_phase = (np.angle(resultant) / (2 * np.pi)) % 1.0
        stats[f"phase/{key}"] = float(min(mean_phase, 1.0 - mean_phase))
        stats[f"phase_regularity/{key}"] = float(abs(resultant))
    return stats


def episode_records(rollout: TensorDictBase, contact_threshold: float | None,
                    terrain_types: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """One record per env: its first episode of a ``[num_envs, T]`` rollout (survival, mean metrics, gait).

    ``terrain_types`` (one per env, on the rough mix) adds each record's ``terrain_type``.
    """
    if terrain_types is not None and len(terrain_types) != rollout.batch_size[0]:
        raise ValueError(f"terrain_types has {len(terrain_types)} entries for a rollout of {rollout.batch_size[0]} envs")
    nxt = rollout["next"]
    done = nxt["done"].squeeze(-1).cpu().numpy()
    terminated = nxt["terminated"].squeeze(-1).cpu().numpy()
    metrics = {name: nxt["metrics", name].squeeze(-1).cpu().numpy() for name in TRACKING_METRICS}
    ee_command, ee_reached = (nxt[key].cpu().numpy() for key in (EE_COMMAND_KEY, EE_POSITION_KEY))
    levels = rollout["terrain_level"].squeeze(-1).cpu().numpy()
    speed_command, speed = (nxt[key][..., 0].cpu().numpy() for key in (SPEED_COMMAND_KEY, SPEED_KEY))
    forces = nxt[FOOT_CONTACT_KEY].cpu().numpy() if contact_threshold is not None else None
    resampled = np.concatenate([nxt[key].cpu().numpy() for key in RESAMPLED_COMMAND_KEYS], axis=-1)
    # A policy with a velocity estimator: its estimate from each step's observation against that step's trunk velocity.
    estimate = velocity = None
    if VELOCITY_ESTIMATE_KEY in rollout.keys():
        estimate, velocity = (rollout[key].cpu().numpy() for key in (VELOCITY_ESTIMATE_KEY, SPEED_KEY))
    records = []
    for env_index in range(done.shape[0]):
        finished = np.flatnonzero(done[env_index])
        length = int(finished[0]) + 1 if finished.size else done.shape[1]
        record: dict[str, Any] = {
            "survived": not bool(terminated[env_index, length - 1]),
            "finished": bool(finished.size),
            "length": length,
            "terrain_level": int(levels[env_index, 0]),
        }
        if terrain_types is not None:
            record["terrain_type"] = terrain_types[env_index]
        record.update({name: float(values[env_index, :length].mean()) for name, values in metrics.items()})
        settled = settled_steps(resampled[env_index, :length])
        record.update({f"settled/{name}": float(metrics[name][env_index, :length][settled].mean()) if settled.any()
                       else float("nan") for name in SETTLED_METRICS})
        record.update({f"ee_command_correlation/{axis}": _correlation(ee_command[env_index, :length, i],
                                                                      ee_reached[env_index, :length, i])
                       for i, axis in enumerate("xyz")})
        if forces is not None:
            contact = forces[env_index, :length] > contact_threshold
            episode_gait = gait_statistics(contact)
            record.update(episode_gait)
            walking = walking_steps(speed_command[env_index, :length])
            walking_gait = gait_statistics(contact, walking) if walking.sum() >= WALKING_GAIT_MIN_STEPS else {
                key: float("nan") for key in episode_gait}
            record.update({f"walking/{key}": value for key, value in walking_gait.items()})
        if estimate is not None:
            error = estimate[env_index, :length] - velocity[env_index, :length]
            record["velocity_estimate_error"] = float(np.linalg.norm(error[:, :2], axis=-1).mean())
            record["velocity_estimate_bias_x"] = float(error[:, 0].mean())
        record["speed_bins"] = speed_bin_sums(speed_command[env_index, :length], speed[env_index, :length])
        record["ee_reach_bins"] = ee_reach_bin_sums(ee_command[env_index, :length], ee_reached[env_index, :length])
        records.append(record)
    return records


def settled_steps(command: np.ndarray) -> np.ndarray:
    """Which steps of one episode's commands ``(T,)`` or ``(T, k)`` lie ``SPEED_SETTLE_STEPS`` past its start and every
    command change."""
    command = np.asarray(command)
    change = np.diff(command, axis=0) != 0
    if change.ndim > 1:  # a change on any axis
        change = change.any(axis=tuple(range(1, change.ndim)))
    changes = np.flatnonzero(change) + 1
    settled = np.ones(command.shape[0], dtype=bool)
    for start in (0, *changes.tolist()):
        settled[start:start + SPEED_SETTLE_STEPS] = False
    return settled


def walking_steps(command: np.ndarray) -> np.ndarray:
    """The settled steps of one episode whose commanded forward speed is at least ``WALKING_GAIT_SPEED``."""
    command = np.round(np.asarray(command, dtype=np.float64), _SPEED_COMMAND_DECIMALS)
    return settled_steps(command) & (command >= WALKING_GAIT_SPEED)


def speed_bin_sums(command: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Per ``SPEED_BIN_EDGES`` bin of one episode's settled steps: (count, sum of commands, of speeds, of speed^2).

    A step is settled ``SPEED_SETTLE_STEPS`` steps after the episode start and after every command change.
    """
    command, speed = np.asarray(command, dtype=np.float64), np.asarray(speed, dtype=np.float64)
    if command.shape != speed.shape or command.ndim != 1:
        raise ValueError(f"command {command.shape} and speed {speed.shape} must be equal-length 1-d arrays")
    if not (np.isfinite(command).all() and np.isfinite(speed).all()):
        raise ValueError("command and speed must be finite; non-finite entries at steps "
                         f"{np.flatnonzero(~(np.isfinite(command) & np.isfinite(speed))).tolist()}")
    command = np.round(command, _SPEED_COMMAND_DECIMALS)
    return _settled_bin_sums(command, SPEED_BIN_EDGES, "commanded speeds", "m/s", settled_steps(command),
                             (np.ones_like(speed), command, speed, speed * speed))


def _settled_bin_sums(binned: np.ndarray, edges: Sequence[float], name: str, unit: str, settled: np.ndarray,
                      columns: Sequence[np.ndarray]) -> np.ndarray:
    """Sums of ``columns`` over the ``settled`` steps, per bin of ``binned`` (rounded values) between ``edges``.

    A value on an edge belongs to the bin above it; the last edge closes the last bin.
    """
    outside = (binned < edges[0]) | (binned > edges[-1])
    if outside.any():
        raise ValueError(f"{name} {np.unique(binned[outside]).tolist()} lie outside the bins [{edges[0]}, {edges[-1]}] "
                         f"{unit}")
    bins = np.searchsorted(np.asarray(edges[1:-1]), binned, side="right")
    sums = np.zeros((len(edges) - 1, len(columns)))
    for column, values in enumerate(columns):
        np.add.at(sums[:, column], bins[settled], values[settled])
    return sums


def ee_reach_bin_sums(command: np.ndarray, reached: np.ndarray) -> np.ndarray:
    """Per ``EE_REACH_BIN_EDGES`` bin of the commanded forward reach (trunk-frame x), over one episode's settled steps
    (``SPEED_SETTLE_STEPS`` after its start and every EE command change): (count, sum of commanded x, sum of EE
    position errors).

    ``command`` and ``reached`` are the episode's ``(T, 3)`` commanded and reached EE positions (trunk frame).
    """
    command, reached = np.asarray(command, dtype=np.float64), np.asarray(reached, dtype=np.float64)
    if command.shape != reached.shape or command.ndim != 2 or command.shape[1] != 3:
        raise ValueError(f"command {command.shape} and reached {reached.shape} must both be (T, 3)")
    if not (np.isfinite(command).all() and np.isfinite(reached).all()):
        raise ValueError("command and reached must be finite; non-finite entries at steps "
                         f"{np.flatnonzero(~(np.isfinite(command) & np.isfinite(reached)).all(axis=1)).tolist()}")
    reach = np.round(command[:, 0], _SPEED_COMMAND_DECIMALS)
    error = np.linalg.norm(command - reached, axis=-1)
    return _settled_bin_sums(reach, (-np.inf, *EE_REACH_BIN_EDGES, np.inf), "commanded EE x", "m",
                             settled_steps(command), (np.ones_like(error), command[:, 0], error))


def ee_error_by_reach(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean EE position error per commanded-reach bin, pooled over the records' settled steps."""
    sums = np.sum([r["ee_reach_bins"] for r in records], axis=0)
    edges = EE_REACH_BIN_EDGES
    names = [f"<{edges[0]:.2f}"] + [f"{low:.2f}-{high:.2f}" for low, high in zip(edges, edges[1:])] + [f">={edges[-1]:.2f}"]
    return {name: {"steps": int(count), "command_x_mean": x / count if count else None,
                   "ee_pos_error_mean": error / count if count else None}
            for name, (count, x, error) in zip(names, sums)}


def _speed_by_command(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Commanded and measured forward speed per commanded-speed bin, pooled over the records' settled steps."""
    sums = np.sum([r["speed_bins"] for r in records], axis=0)
    table = {}
    for (low, high), (count, command, speed, square) in zip(zip(SPEED_BIN_EDGES, SPEED_BIN_EDGES[1:]), sums):
        mean = speed / count if count else None
        table["stand" if low == 0.0 else f"{low:.2f}-{high:.2f}"] = {
            "steps": int(count),
            "command_mean": command / count if count else None,
            "speed_mean": mean,
            "speed_std": math.sqrt(max(square / count - mean * mean, 0.0)) if count else None,
        }
    return table


def summarize(records: Sequence[dict[str, Any]], gait_available: bool) -> dict[str, Any]:
    """Means with 95 % confidence intervals over episode records."""
    summary: dict[str, Any] = {
        "episodes": len(records),
        "survival_rate": proportion_ci95([r["survived"] for r in records]),
        "episode_length_steps": mean_ci95([r["length"] for r in records]),
    }
    for name in TRACKING_METRICS:
        summary[name] = mean_ci95([r[name] for r in records])
    # n counts the episodes with a settled step (a fall within a second of the start has none).
    summary["settled"] = {name: mean_ci95([r[f"settled/{name}"] for r in records], allow_undefined=True)
                          for name in SETTLED_METRICS}
    summary["ee_command_correlation"] = {
        axis: mean_ci95([r[f"ee_command_correlation/{axis}"] for r in records], allow_undefined=True) for axis in "xyz"}
    if gait_available:
        gait_keys = sorted(k for k in records[0] if k.startswith(GAIT_PREFIXES))
        summary["gait"] = {key: mean_ci95([r[key] for r in records], allow_undefined=True) for key in gait_keys}
        # The same over the walking steps only (commands >= WALKING_GAIT_SPEED); n counts the episodes with 1 s of them.
        summary["gait_walking"] = {key: mean_ci95([r[f"walking/{key}"] for r in records], allow_undefined=True)
                                   for key in gait_keys}
    if all("velocity_estimate_error" in r for r in records):  # a policy with a velocity estimator
        summary["velocity_estimate_error"] = mean_ci95([r["velocity_estimate_error"] for r in records])
        summary["velocity_estimate_bias_x"] = mean_ci95([r["velocity_estimate_bias_x"] for r in records])
    levels, counts = np.unique([r["terrain_level"] for r in records], return_counts=True)
    summary["terrain_levels"] = {str(int(level)): int(count) for level, count in zip(levels, counts)}
    summary["speed_by_command"] = _speed_by_command(records)
    summary["ee_error_by_reach"] = ee_error_by_reach(records)
    if len(levels) > 1:  # the rough mix (flat ground has one level: the overall survival again)
        summary["survival_by_level"] = _survival_by(records, "terrain_level")
    if all("terrain_type" in r for r in records):
        summary["survival_by_terrain_type"] = _survival_by(records, "terrain_type")
        if len(levels) > 1:  # where on each tile type's levels the policy fails
            summary["survival_by_terrain_type_and_level"] = {
                terrain_type: _survival_by([r for r in records if r["terrain_type"] == terrain_type], "terrain_level")
                for terrain_type in summary["survival_by_terrain_type"]}
    return summary


def _survival_by(records: Sequence[dict[str, Any]], key: str) -> dict[str, dict[str, Any]]:
    """Survival rate (:func:`proportion_ci95`) of the records grouped by ``record[key]``, in sorted key order."""
    groups: dict[Any, list[bool]] = {}
    for record in records:
        groups.setdefault(record[key], []).append(record["survived"])
    return {str(value): proportion_ci95(groups[value]) for value in sorted(groups)}


def tile_schedule(num_levels: int, num_columns: int, rounds: int, num_envs: int, seed: int) -> np.ndarray:
    """``(rounds, num_envs, 2)`` (level, column) of every evaluation episode on the rough mix: shuffled passes over all
    ``num_levels x num_columns`` tiles, one after the other, so that every tile is visited as often as any other
    give or take one (terrain types in their column proportions, levels uniformly)."""
    for name, value in (("num_levels", num_levels), ("num_columns", num_columns), ("rounds", rounds),
                        ("num_envs", num_envs)):
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    tiles, episodes = num_levels * num_columns, rounds * num_envs
    rng = np.random.default_rng(seed)
    order = np.concatenate([rng.permutation(tiles) for _ in range(-(-episodes // tiles))])[:episodes]
    return np.stack([order // num_columns, order % num_columns], axis=-1).reshape(rounds, num_envs, 2)


def _with_tiles(states: Sequence[dict[str, Any]], tiles: np.ndarray) -> list[dict[str, Any]]:
    """Curriculum states (:func:`curriculum_states`) that put env k on ``tiles[k]`` (level, column)."""
    levels, columns = tiles[:, 0].tolist(), tiles[:, 1].tolist()
    return [dict(state, levels=levels, columns=columns) for state in states]


#: Report settings that reports written before them lack, as those evaluations ran (no history before session 22).
SETTING_DEFAULTS: dict[str, Any] = {"observation_history": 0}


def with_setting_defaults(settings: Mapping[str, Any]) -> dict[str, Any]:
    """A report's ``settings`` with :data:`SETTING_DEFAULTS` filled in where it predates them."""
    return {**SETTING_DEFAULTS, **settings}


def make_eval_env(terrain: str, num_envs: int, episode_length: float, physics: str, seed: int,
                  config: LocomotionConfig | None = None) -> EnvBase:
    """The stage-1 env for evaluation; on the rough mix its curriculum spans every level, and :func:`evaluate_terrain`
    moves the envs to the tiles of :func:`tile_schedule` each round.

    ``config`` (default ``LocomotionConfig()``) must observe what the policy observes: build it with
    :func:`recipes._common.checkpoint_locomotion_config`. Its episode length is set to ``episode_length``.
    """
    config = dataclasses.replace(LocomotionConfig() if config is None else config, episode_length=episode_length)
    if terrain == "rough":
        config = dataclasses.replace(config, max_initial_terrain_level=config.terrain.num_levels - 1)
    # Never rendered: without the visual meshes (same dynamics bit for bit, ~16 instead of ~85 MB per env).
    return make_locomotion_env(num_envs, terrain=terrain, physics=physics, config=config, seed=seed, render_meshes=False)


@torch.no_grad()
def evaluate_terrain(
    policy: Any,
    terrain: str,
    *,
    num_episodes: int,
    num_envs: int,
    episode_length: float,
    physics: str,
    seed: int,
    contact_threshold: float,
    config: LocomotionConfig | None = None,
) -> dict[str, Any]:
    """Runs ``num_episodes`` episodes on one terrain in the env of :func:`make_eval_env` (``config`` observes what
    the policy observes) and summarizes them."""
    start = time.perf_counter()
    env = make_eval_env(terrain, num_envs, episode_length, physics, seed, config)
    gait_available = FOOT_CONTACT_KEY in env.observation_spec.keys(True, True)
    # Two control steps of slack: the composer time limit may land one step after the nominal count.
    steps = math.ceil(episode_length / pamp_physics.CONTROL_TIMESTEP) + 2
    initial_curriculum = curriculum_states(env)
    rounds = num_episodes // num_envs  # evaluate() checked that it divides
    schedule = None
    if terrain == "rough":
        grid = initial_curriculum[0]
        schedule = tile_schedule(grid["num_levels"], grid["num_columns"], rounds, num_envs, seed)
    records: list[dict[str, Any]] = []
    for round_index in range(rounds):
        # The reset ends the running episodes (and moves their envs between levels); the restore undoes
        # that, and the rollout's own reset follows a zero-step episode, which leaves the levels alone.
        env.reset()
        states = initial_curriculum if schedule is None else _with_tiles(initial_curriculum, schedule[round_index])
        load_curriculum_states(env, states, source=f"{terrain} evaluation round {round_index}")
        types = terrain_types(env) if terrain == "rough" else None
        rollout = env.rollout(steps, policy, break_when_any_done=False)
        if not env.batch_size:  # a single env has no env dimension: give it one
            rollout = rollout.unsqueeze(0)
        round_records = episode_records(rollout, contact_threshold if gait_available else None, types)
        if schedule is not None:
            started = [r["terrain_level"] for r in round_records]
            if started != schedule[round_index, :, 0].tolist():
                raise RuntimeError(f"round {round_index}: the envs started on levels {started}, "
                                   f"the schedule put them on {schedule[round_index, :, 0].tolist()}")
        records.extend(round_records)
    env.close()
    unfinished = sum(not r["finished"] for r in records)
    summary = summarize(records, gait_available)
    if schedule is not None:
        summary["distinct_tiles"] = int(len(np.unique(schedule.reshape(-1, 2), axis=0)))
    summary["seconds"] = time.perf_counter() - start
    if unfinished:
        summary["unfinished_episodes"] = unfinished
    if not gait_available:
        summary["gait"] = summary["gait_walking"] = None
        summary["gait_unavailable"] = (f"the env does not output {FOOT_CONTACT_KEY}: the robot has the observable, "
                                       "but pamp's LocomotionTask does not enable it")
    return summary


def evaluate(
    checkpoint: str | Path,
    *,
    terrains: Sequence[str] = TERRAINS,
    num_episodes: int = 512,
    num_envs: int = 64,
    episode_length: float = 20.0,
    physics: str = "evaluation",
    seed: int = 0,
    contact_threshold: float = FOOT_CONTACT_THRESHOLD,
) -> dict[str, Any]:
    """Evaluates a checkpoint on each terrain; returns the JSON-ready report."""
    unknown = [t for t in terrains if t not in TERRAINS]
    if unknown:
        raise ValueError(f"terrains {unknown} unknown; valid: {list(TERRAINS)}")
    if num_episodes < 1 or num_envs < 1 or not episode_length > 0:
        raise ValueError(f"num_episodes={num_episodes}, num_envs={num_envs} and episode_length={episode_length} "
                         "must be positive")
    if num_episodes % num_envs:
        rounded = -(-num_episodes // num_envs) * num_envs
        raise ValueError(f"num_episodes={num_episodes} is not a multiple of num_envs={num_envs}: every round runs one "
                         f"episode per env, and a partial last round would drop the last envs' columns "
                         f"(use {rounded} episodes, or another env count)")
    if not (math.isfinite(contact_threshold) and contact_threshold > 0):
        raise ValueError(f"contact_threshold={contact_threshold!r} N must be finite and > 0")
    loaded = load_checkpoint(checkpoint)
    meta = loaded["meta"]
    config = checkpoint_locomotion_config(meta)
    policy = policy_from_checkpoint(loaded, source=str(checkpoint))  # checks the layout against the checkpoint's config
    report = {
        "checkpoint": str(checkpoint),
        "checkpoint_meta": {key: meta.get(key) for key in ("iterations", "env_steps", "git_commit", "reason", "init_from")},
        "settings": {"num_episodes": num_episodes, "num_envs": num_envs, "episode_length_s": episode_length,
                     "physics": physics, "seed": seed, "contact_threshold_n": contact_threshold,
                     "domain_randomization": LocomotionConfig().randomization.enabled,
                     "action": "deterministic (mean)", "rough_tiles": "tile_schedule: every tile alike (since session 20)",
                     "gait_clock": None if config.gait_clock is None else dataclasses.asdict(config.gait_clock),
                     "observation_history": config.observation_history},
        "results": {},
    }
    for terrain in terrains:
        report["results"][terrain] = evaluate_terrain(
            policy, terrain, num_episodes=num_episodes, num_envs=num_envs, episode_length=episode_length,
            physics=physics, seed=seed, contact_threshold=contact_threshold, config=config,
        )
    return report


def _format(stat: dict[str, Any], scale: float = 1.0) -> str:
    if stat["mean"] is None:
        return "n/a"
    ci = stat["ci95"]
    return f"{scale * stat['mean']:.3f} +- {scale * ci:.3f}" if ci is not None else f"{scale * stat['mean']:.3f}"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Entry point: evaluates, writes the JSON, prints a table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("checkpoint", type=Path, help="a train_reference.py checkpoint (e.g. checkpoints/reference/policy.pt)")
    parser.add_argument("--episodes", type=int, default=512,
                        help="episodes per terrain, a multiple of --num-envs (issue #6's protocol: >= 500)")
    parser.add_argument("--num-envs", type=int, default=64, help="envs stepped side by side (one episode each per round)")
    parser.add_argument("--episode-length", type=float, default=20.0, help="s (the paper: 20)")
    parser.add_argument("--terrains", nargs="+", default=list(TERRAINS), choices=TERRAINS,
                        help="flat ground and/or the rough mix (envs spread over all curriculum levels)")
    parser.add_argument("--physics", default="evaluation", choices=sorted(pamp_physics.PHYSICS_CONFIGS),
                        help="physics settings (default 'evaluation'; the shipped cards use --physics training, the "
                             "settings the policy trained in)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seeds commands, domain randomization and the rough mix's tile schedule")
    parser.add_argument("--contact-threshold", type=float, default=FOOT_CONTACT_THRESHOLD,
                        help="N of net foot contact force that counts as contact")
    parser.add_argument("--output", type=Path, default=None, help="JSON file (default: beside the checkpoint)")
    args = parser.parse_args(argv)
    report = evaluate(args.checkpoint, terrains=args.terrains, num_episodes=args.episodes, num_envs=args.num_envs,
                      episode_length=args.episode_length, physics=args.physics, seed=args.seed,
                      contact_threshold=args.contact_threshold)
    report["command"] = shlex.join(["python", "recipes/evaluate_reference.py", *(sys.argv[1:] if argv is None else argv)])
    output = args.output or args.checkpoint.with_suffix(".eval.json")
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2))
    for terrain, result in report["results"].items():
        errors = ", ".join(f"{name} {_format(result[name])}" for name in TRACKING_METRICS)
        survival = result["survival_rate"]
        low, high = (100 * bound for bound in survival["wilson95"])
        tiles = f" on {result['distinct_tiles']} tiles" if "distinct_tiles" in result else ""
        print(f"{terrain}: {result['episodes']} episodes{tiles}, survival {100 * survival['mean']:.1f} % "
              f"[Wilson 95 % {low:.1f}, {high:.1f}], {errors}")
        settled = ", ".join(f"{name} {_format(stat)}" for name, stat in result["settled"].items())
        print(f"  settled steps (1 s after each command change): {settled}")
        correlations = ", ".join(f"{axis} {_format(stat)}" for axis, stat in result["ee_command_correlation"].items())
        print(f"  EE command correlation: {correlations}")
        if result["gait"] is None:
            print(f"  gait: unavailable ({result['gait_unavailable']})")
        else:
            for key, label in (("gait", "whole episodes"), ("gait_walking", f"commands >= {WALKING_GAIT_SPEED} m/s")):
                groups = []
                for prefix in GAIT_PREFIXES:
                    stats = ", ".join(f"{name[len(prefix):]} {_format(stat)}" for name, stat in result[key].items()
                                      if name.startswith(prefix) and stat["mean"] is not None)
                    if stats:
                        groups.append(f"{prefix.rstrip('/').replace('_', ' ')}: {stats}")
                print(f"  gait ({label}): {'; '.join(groups) or 'no episode qualifies'}")
        rows = ", ".join(f"{command_bin} {stat['speed_mean']:.2f} +- {stat['speed_std']:.2f}"
                         for command_bin, stat in result["speed_by_command"].items() if stat["steps"])
        if rows:
            print(f"  forward speed (m/s, mean +- std over settled steps) by commanded speed: {rows}")
        rows = ", ".join(f"{reach_bin} {stat['ee_pos_error_mean']:.3f} ({stat['steps']})"
                         for reach_bin, stat in result["ee_error_by_reach"].items() if stat["steps"])
        if rows:
            print(f"  EE position error (m, settled steps) by commanded reach x (m): {rows}")
        for key, label in (("survival_by_level", "level"), ("survival_by_terrain_type", "terrain type")):
            if key in result and len(result[key]) > 1:
                rates = ", ".join(f"{group} {100 * stat['mean']:.1f} [{100 * stat['wilson95'][0]:.1f}, "
                                  f"{100 * stat['wilson95'][1]:.1f}] ({stat['n']})" for group, stat in result[key].items())
                print(f"  survival % [Wilson 95 %] (episodes) by {label}: {rates}")
        for terrain_type, by_level in result.get("survival_by_terrain_type_and_level", {}).items():
            rates = ", ".join(f"{level} {100 * stat['mean']:.0f} ({stat['n']})" for level, stat in by_level.items())
            print(f"  survival % (episodes) on {terrain_type} by level: {rates}")
    print(f"wrote {output}")
    return report


if __name__ == "__main__":
    main()

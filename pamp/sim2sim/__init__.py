"""Sim-to-sim transfer target: the pamp envs with their dynamics simulated by Genesis.

Install with the ``genesis`` extra (``pip install 'pamp[genesis]'``); everything here imports
without it and raises :class:`GenesisNotInstalledError` only when a Genesis scene is built.
"""

from pamp.sim2sim.genesis_env import (
    NOMINAL_CART_CONFIG,
    GenesisMirrorEnv,
    check_policy_observation_size,
    make_genesis_cart_env,
    make_genesis_locomotion_env,
    policy_observation_size,
)
from pamp.sim2sim.genesis_scene import (
    GENESIS_EXTRA,
    GenesisNotInstalledError,
    GenesisScene,
    export_scene_mjcf,
    genesis_rigid_options,
    init_genesis,
    require_genesis,
)
from pamp.sim2sim.open_loop import scripted_trot
from pamp.sim2sim.state import EngineState, MujocoStateIndex, cart_joint_names, read_mujoco_state, write_mujoco_state

__all__ = [
    "EngineState",
    "GENESIS_EXTRA",
    "GenesisMirrorEnv",
    "GenesisNotInstalledError",
    "GenesisScene",
    "MujocoStateIndex",
    "NOMINAL_CART_CONFIG",
    "cart_joint_names",
    "check_policy_observation_size",
    "export_scene_mjcf",
    "genesis_rigid_options",
    "init_genesis",
    "make_genesis_cart_env",
    "make_genesis_locomotion_env",
    "policy_observation_size",
    "read_mujoco_state",
    "require_genesis",
    "scripted_trot",
    "write_mujoco_state",
]

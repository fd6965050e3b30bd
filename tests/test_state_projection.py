"""Tests of transforms.StateProjection and AMPStateLayout on real TorchRL envs and replay buffers."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from transforms import AMPStateLayout, StateProjection

NUM_ENVS = 3
JOINTS = ("hip_a", "arm_0", "knee_a", "hip_b", "arm_1", "knee_b", "finger")
LEGS = ("hip_a", "knee_a", "hip_b", "knee_b")
SIZES = {"base_ang_vel": 3, "projected_gravity": 3, "joint_pos": len(JOINTS), "joint_vel": len(JOINTS),
         "ee_pos": 3, "ee_quat": 4}


def make_layout(joint_names=JOINTS, leg_joint_names=LEGS) -> AMPStateLayout:
    return AMPStateLayout(
        base_ang_vel_key=("amp", "base_ang_vel"),
        projected_gravity_key=("amp", "projected_gravity"),
        joint_pos_key=("amp", "joint_pos"),
        joint_vel_key=("amp", "joint_vel"),
        ee_pos_key=("amp", "ee_pos"),
        ee_quat_key=("amp", "ee_quat"),
        joint_names=tuple(joint_names),
        leg_joint_names=tuple(leg_joint_names),
    )


class ProprioceptionEnv(EnvBase):
    """Batched env emitting random proprioceptive entries under "amp" (values differ every step)."""

    def __init__(self, num_envs: int = NUM_ENVS, sizes: dict[str, int] = SIZES):
        super().__init__(batch_size=[num_envs])
        self.sizes = dict(sizes)
        self.observation_spec = Composite(
            amp=Composite({k: Unbounded((num_envs, n)) for k, n in self.sizes.items()}, shape=(num_envs,)),
            observation=Unbounded((num_envs, 2)),
            shape=(num_envs,),
        )
        self.action_spec = Bounded(-1.0, 1.0, (num_envs, 1))
        self.reward_spec = Unbounded((num_envs, 1))
        self.generator = torch.Generator().manual_seed(0)

    def _observation(self) -> TensorDict:
        amp = {k: torch.randn(*self.batch_size, n, generator=self.generator) for k, n in self.sizes.items()}
        return TensorDict(
            {"amp": amp, "observation": torch.randn(*self.batch_size, 2, generator=self.generator)}, self.batch_size
        )

    def _reset(self, tensordict):
        return self._observation()

    def _step(self, tensordict):
        out = self._observation()
        out.set("reward", torch.zeros(*self.batch_size, 1))
        out.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        out.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out

    def _set_seed(self, seed):
        self.generator.manual_seed(seed)


def leg_positions(joint_names=JOINTS, leg_joint_names=LEGS) -> list[int]:
    """Leg indices computed independently of the implementation."""
    return [i for leg in leg_joint_names for i, name in enumerate(joint_names) if name == leg]


def expected_partial(td) -> torch.Tensor:
    legs = leg_positions()
    return torch.cat(
        [td["amp", "base_ang_vel"], td["amp", "joint_pos"][..., legs], td["amp", "joint_vel"][..., legs]], dim=-1
    )


def expected_full(td) -> torch.Tensor:
    return torch.cat([td["amp", k] for k in SIZES], dim=-1)


# ---------------------------------------------------------------------- layout


def test_layout_looks_leg_joints_up_by_name():
    layout = make_layout()
    assert layout.leg_joint_indices == (0, 2, 3, 5)
    # Order follows leg_joint_names, not joint_names.
    assert make_layout(leg_joint_names=("knee_b", "hip_a")).leg_joint_indices == (5, 0)


def test_layout_rejects_unknown_and_duplicate_names():
    with pytest.raises(ValueError, match="knee_c"):
        make_layout(leg_joint_names=("hip_a", "knee_c"))
    with pytest.raises(ValueError, match="hip_a"):
        make_layout(joint_names=JOINTS + ("hip_a",))
    with pytest.raises(TypeError, match="joint_pos_key"):
        AMPStateLayout(("a",), ("b",), 3, ("d",), ("e",), ("f",), JOINTS, LEGS)


def test_presets_on_the_go2_wxai_layout():
    from pamp.robots.layout import JOINT_NAMES, LEG_JOINT_NAMES

    layout = make_layout(JOINT_NAMES, LEG_JOINT_NAMES)
    partial, full = StateProjection.partial(layout), StateProjection.full(layout)
    legs = [JOINT_NAMES.index(n) for n in LEG_JOINT_NAMES]
    assert partial.out_size == 3 + 2 * len(LEG_JOINT_NAMES) == 27
    assert partial.spec["keys"] == [["amp", "base_ang_vel"], ["amp", "joint_pos"], ["amp", "joint_vel"]]
    assert partial.spec["indices"] == [[0, 1, 2], legs, legs]
    assert partial.spec["entry_names"][3] == f"{LEG_JOINT_NAMES[0]}.pos"
    assert not any(name.startswith("joint_") for name in partial.spec["entry_names"])  # no arm joint
    assert full.out_size == 3 + 3 + 2 * len(JOINT_NAMES) + 3 + 4 == 53
    assert full.spec["indices"][2] == list(range(len(JOINT_NAMES)))


def test_presets_reject_a_layout_reusing_one_key():
    layout = AMPStateLayout(("amp", "w"), ("amp", "g"), ("amp", "q"), ("amp", "q"), ("amp", "p"), ("amp", "r"),
                            JOINTS, LEGS)
    with pytest.raises(ValueError, match="more than one quantity"):
        StateProjection.partial(layout)


# ---------------------------------------------------------------------- inside an env


@pytest.mark.parametrize("preset, expected", [("partial", expected_partial), ("full", expected_full)])
def test_projection_in_transformed_env(preset, expected):
    projection = getattr(StateProjection, preset)(make_layout())
    env = TransformedEnv(ProprioceptionEnv(), projection)
    spec = env.observation_spec["amp_state"]
    assert isinstance(spec, Unbounded)
    assert spec.shape == (NUM_ENVS, projection.out_size) and spec.dtype == torch.float32
    check_env_specs(env)

    reset = env.reset()
    torch.testing.assert_close(reset["amp_state"], expected(reset), rtol=0, atol=0)
    rollout = env.rollout(5)
    assert rollout["amp_state"].shape == (NUM_ENVS, 5, projection.out_size)
    torch.testing.assert_close(rollout["amp_state"], expected(rollout), rtol=0, atol=0)
    torch.testing.assert_close(rollout["next", "amp_state"], expected(rollout["next"]), rtol=0, atol=0)
    # The root state of step t+1 is the next state of step t (TorchRL's step_mdp).
    torch.testing.assert_close(rollout["amp_state"][:, 1:], rollout["next", "amp_state"][:, :-1])


def test_custom_selection_keeps_the_given_order():
    projection = StateProjection({("amp", "joint_vel"): [4, 1], "observation": None}, out_key=("amp", "phi"))
    env = TransformedEnv(ProprioceptionEnv(), projection)
    assert env.observation_spec["amp", "phi"].shape == (NUM_ENVS, 4)
    td = env.rollout(3)
    expected = torch.cat([td["next", "amp", "joint_vel"][..., [4, 1]], td["next", "observation"]], dim=-1)
    torch.testing.assert_close(td["next", "amp", "phi"], expected, rtol=0, atol=0)
    # The env resolved the size of the whole-entry selection.
    assert projection.spec["indices"] == [[4, 1], [0, 1]]


# ---------------------------------------------------------------------- on replay-buffer samples


def test_projection_on_replay_buffer_samples():
    raw = ProprioceptionEnv().rollout(6).reshape(-1)
    assert "amp_state" not in raw.keys()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=7)
    buffer.append_transform(StateProjection.partial(make_layout()))
    buffer.extend(raw)
    sample = buffer.sample()
    rows = raw[sample["index"]]
    torch.testing.assert_close(sample["amp_state"], expected_partial(rows), rtol=0, atol=0)
    torch.testing.assert_close(sample["next", "amp_state"], expected_partial(rows["next"]), rtol=0, atol=0)


def test_forward_without_next_writes_the_root_only():
    td = ProprioceptionEnv().reset()
    out = StateProjection.full(make_layout())(td)
    torch.testing.assert_close(out["amp_state"], expected_full(td))
    assert "next" not in out.keys()


# ---------------------------------------------------------------------- spec and errors


def test_spec_is_json_and_equal_for_equivalent_projections():
    implicit = StateProjection({"x": None, "y": [2]}, in_sizes={"x": 3})
    explicit = StateProjection({"x": [0, 1, 2], "y": [2]})
    assert implicit.spec == explicit.spec
    assert json.loads(json.dumps(implicit.spec)) == implicit.spec
    assert implicit.spec != StateProjection({"x": [0, 2, 1], "y": [2]}).spec


def test_unresolved_whole_entry_size_is_an_error():
    projection = StateProjection({"x": None})
    with pytest.raises(RuntimeError, match="'x'"):
        projection.spec
    projection(TensorDict({"x": torch.zeros(2, 5)}, [2]))
    assert projection.out_size == 5


def test_missing_key_and_bad_sizes_are_named():
    projection = StateProjection({("amp", "joint_pos"): [0, 9]})
    with pytest.raises(ValueError, match="joint_pos"):
        TransformedEnv(ProprioceptionEnv(), projection).observation_spec  # joint_pos has 7 entries
    with pytest.raises(KeyError, match="nowhere"):
        TransformedEnv(ProprioceptionEnv(), StateProjection({("amp", "nowhere"): None})).observation_spec
    with pytest.raises(KeyError, match="joint_pos"):
        StateProjection.partial(make_layout())(TensorDict({"amp": {"base_ang_vel": torch.zeros(3)}}, []))
    projection = StateProjection.partial(make_layout())
    bad = ProprioceptionEnv(sizes={**SIZES, "joint_vel": 9}).reset()
    with pytest.raises(ValueError, match="joint_vel.*9"):
        projection(bad)


@pytest.mark.parametrize(
    "selection, error",
    [([0, -1], ValueError), ([1, 1], ValueError), ([], ValueError), ([0.5], TypeError), ("ab", TypeError)],
)
def test_bad_index_selections(selection, error):
    with pytest.raises(error, match="'x'"):
        StateProjection({"x": selection})


def test_in_sizes_must_cover_the_selection():
    with pytest.raises(ValueError, match="index 4"):
        StateProjection({"x": [4]}, in_sizes={"x": 3})
    with pytest.raises(KeyError, match="'z'"):
        StateProjection({"x": [0]}, in_sizes={"z": 3})

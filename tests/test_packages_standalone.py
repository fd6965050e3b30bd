"""``losses`` and ``transforms`` import and work without MuJoCo, dm_control or pamp.

Each check runs in a fresh interpreter from an unrelated directory, as another project would.

Note: torchrl 0.14 itself imports ``mujoco`` when it is installed (``torchrl.envs.custom.mujoco.
_backends`` evaluates ``importlib.util.find_spec("mujoco.mjx")``, which imports the parent
package), so "mujoco is not in sys.modules" cannot hold for anything built on torchrl here. The
tests therefore check (1) that our packages add none of the forbidden modules beyond what torchrl
loads, and (2) that they import and run with the forbidden modules made unimportable.
"""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("mujoco", "dm_control", "pamp")

_IMPORT_OURS = """
from losses import (ActionImitationLoss, AdvantageMixingPPOLoss, AMPDiscriminator, MultiObjectiveGAE, PartialAMPLoss,
                    ReferenceTransitions, StateEstimationLoss)
from transforms import AMPStateLayout, RewardSplit, StateProjection
import losses.action_imitation, losses.advantage_mixing, losses.amp, losses.reference_storage
import losses.state_estimation, losses.weighted
import transforms.reward_split, transforms.state_projection
"""

_ADDED_BY_OURS = f"""
import json, sys
import torchrl, torchrl.data, torchrl.envs, torchrl.objectives, tensordict.nn
before = {{m.split(".")[0] for m in sys.modules}}
{_IMPORT_OURS}
after = {{m.split(".")[0] for m in sys.modules}}
import pamp.robots.layout  # control: the probe must see this one
after_control = {{m.split(".")[0] for m in sys.modules}}
forbidden = set({FORBIDDEN!r})
print(json.dumps({{"added": sorted((after - before) & forbidden), "loaded": sorted(after & forbidden),
                  "added_by_control": sorted((after_control - after) & forbidden)}}))
"""

_WITHOUT_FORBIDDEN = f"""
import sys
for name in {FORBIDDEN!r}:
    sys.modules[name] = None  # makes "import name" fail and find_spec(name) return None
import torch
from tensordict import TensorDict
{_IMPORT_OURS}
projection = StateProjection({{"obs": [0, 2]}})
td = projection(TensorDict({{"obs": torch.randn(4, 3), "next": {{"obs": torch.randn(4, 3)}}}}, [4]))
discriminator = AMPDiscriminator(2, hidden_sizes=(8,), projection_spec=projection.spec)
discriminator.fit_normalizer(torch.randn(16, 2))
td.set("reference", td.select("amp_state", ("next", "amp_state")).clone())
out = PartialAMPLoss(discriminator)(td)
assert out["loss_discriminator"].ndim == 0
split = RewardSplit({{"rest": None, "arm": {{("terms", "reach"): 2.0}}}})
td = split(TensorDict({{"reward": torch.ones(4, 1), "terms": {{"reach": torch.full((4, 1), 0.25)}}}}, [4]))
assert torch.equal(td["objective_reward"], torch.tensor([[0.5, 0.5]]).expand(4, 2))
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.modules import ProbabilisticActor, TanhNormal
net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()), in_keys=["obs"],
                       out_keys=["loc", "scale"])
actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
out = ActionImitationLoss(actor, action_dims=[1])(
    TensorDict({{"obs": torch.randn(4, 3), "target_action": torch.zeros(4, 1)}}, [4]))
out["loss_action_imitation"].backward()
assert next(actor.parameters()).grad is not None
estimator = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["obs"], out_keys=["estimated_state"])
out = StateEstimationLoss(estimator)(TensorDict({{"obs": torch.randn(4, 3), "target_state": torch.zeros(4, 2)}}, [4]))
out["loss_state_estimation"].backward()
assert estimator.module.weight.grad is not None
print("ok")
"""


def _run(code: str, cwd) -> str:
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout.strip().splitlines()[-1]


def test_our_packages_add_no_simulator_or_pamp_module(tmp_path):
    report = json.loads(_run(_ADDED_BY_OURS, tmp_path))
    assert report["added"] == [], f"importing losses/transforms loaded {report['added']}"
    # torchrl may load mujoco (see the module docstring); dm_control and pamp must be absent outright.
    assert set(report["loaded"]) <= {"mujoco"}, report
    # The probe can fail: importing pamp afterwards is seen.
    assert "pamp" in report["added_by_control"]


def test_packages_work_with_mujoco_dm_control_and_pamp_unimportable(tmp_path):
    assert _run(_WITHOUT_FORBIDDEN, tmp_path) == "ok"

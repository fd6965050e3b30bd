"""scripts/distill_arm.py on a real smoke-run checkpoint: the arm moves to the IK actions, the rest stays."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from recipes import _common, train_reference

from tests.test_train_reference import smoke_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import distill_arm  # noqa: E402  (scripts/ is not a package)


def test_distilled_checkpoint_reaches_with_its_arm_and_warm_starts_a_run(tmp_path):
    summary = train_reference.train(smoke_config(tmp_path / "run"))
    out = tmp_path / "distilled.pt"
    figures = distill_arm.main([str(summary.checkpoint), "--out", str(out), "--steps-per-env", "64", "--rounds", "2",
                                "--epochs", "60", "--batch-size", "64", "--lr", "1e-3"])
    assert figures["steps"] == 2 * 2 * 64 and figures["held_out_steps"] == 25
    assert figures["arm_rmse_after"] < 0.5 * figures["arm_rmse_before"], figures
    assert figures["other_actions_rmse_change"] < 0.05, figures  # the legs and the gripper act as before
    source, distilled = _common.load_checkpoint(summary.checkpoint), _common.load_checkpoint(out)
    std = next(key for key in source["actor"] if key.endswith(_common.ACTION_STD_PARAMETER))
    assert torch.equal(distilled["actor"][std], source["actor"][std])  # the exploration is the source's
    assert any(not torch.equal(distilled["actor"][k], source["actor"][k]) for k in source["actor"])
    assert distilled["meta"]["distilled_arm"]["arm_rmse_after"] == figures["arm_rmse_after"]
    config = smoke_config(tmp_path / "warm", **{"collector.total_frames": 32})
    assert train_reference.train(config, init_from=out).counters.iterations == 1


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(SystemExit):
        distill_arm.parse_args([str(tmp_path / "x.pt"), "--out", str(tmp_path / "y.pt"), "--epochs", "0"])

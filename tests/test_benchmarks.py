"""The benchmarks run end to end in quick mode and print their figures (no timing assertions)."""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
NUMBER = r"[0-9]+(?:\.[0-9]+)?"


def _run_quick(module: str, tmp_path: pathlib.Path) -> tuple[str, dict]:
    """``python -m benchmarks.<module> --quick --json ...`` from the repository root."""
    report = tmp_path / f"{module}.json"
    result = subprocess.run(
        [sys.executable, "-m", f"benchmarks.{module}", "--quick", "--json", str(report)],
        cwd=REPO_ROOT, env={**os.environ, "PYTHONWARNINGS": "ignore"}, capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout, json.loads(report.read_text())


def test_env_throughput_quick(tmp_path):
    out, report = _run_quick("env_throughput", tmp_path)
    for layout in ("serial", "threads"):
        line = re.search(rf"\[locomotion\] {layout} .*env +({NUMBER}) steps/s \| raw physics +({NUMBER}) steps/s "
                         rf"\| ratio ({NUMBER})", out)
        assert line, out
        env_rate, raw_rate, ratio = map(float, line.groups())
        assert env_rate > 0 and raw_rate > 0 and ratio == pytest.approx(env_rate / raw_rate, rel=0.5)
    split = report["cost_split_us"]["locomotion"]
    assert split["physics (raw mj_step x4)"] > 0
    assert "TorchRL step/transforms/step_mdp (difference)" in split
    assert {r["stage"] for r in report["results"]} >= {"locomotion"}


def test_train_throughput_quick(tmp_path):
    out, report = _run_quick("train_throughput", tmp_path)
    assert re.search(rf"\[train\] serial .*: +{NUMBER} env steps/s, update +{NUMBER}% of the time", out), out
    (result,) = report["results"]
    assert result["env_steps_per_s"] > 0 and 0 < result["update_share"] < 1 and result["raw_steps_per_s"] > 0


def test_fidelity_quick(tmp_path):
    out, report = _run_quick("fidelity", tmp_path)
    assert re.search(rf"training vs evaluation: 1 s: +{NUMBER} cm +{NUMBER} deg", out), out
    divergence = report["divergence"]["training"]["sway"]
    assert all(row["position_m"] >= 0 and row["orientation_rad"] >= 0 for row in divergence.values())
    assert set(report["max_qacc"]) == {"training", "evaluation"}
    assert "stability" in out

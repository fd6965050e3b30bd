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
        cwd=REPO_ROOT, env={**os.environ, "PYTHONWARNINGS": "ignore"}, capture_output=True, text=True, timeout=600,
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
    for loop in ("sync", "thread", "async", "overlap", "multisync"):
        line = re.search(rf"\[train\] {loop} .*: +({NUMBER}) env steps/s, update +({NUMBER})% of the time.*"
                         rf"\| raw physics +({NUMBER}) \(1 thread\) +({NUMBER}) \(2 threads\) steps/s "
                         rf"\| ratio ({NUMBER}) \(1 thread\)", out)
        assert line, out
        rate, _, raw_1, raw_2, ratio_1 = map(float, line.groups())
        assert rate > 0 and raw_1 > 0 and raw_2 > 0 and ratio_1 == pytest.approx(rate / raw_1, rel=0.5, abs=0.01)
    results = {r["loop"]: r for r in report["results"]}
    assert set(results) == {"sync", "thread", "async", "overlap", "multisync"}
    for result in results.values():
        assert result["env_steps_per_s"] > 0 and 0 < result["update_share"] < 1
        assert result["raw_1_thread_steps_per_s"] > 0 and result["raw_2_threads_steps_per_s"] > 0
        assert result["collection_cpu_s"] > 0 and result["update_cpu_s"] > 0 and 0 < result["cpu_ratio"] < 1
        assert result["two_core_bound_steps_per_s"] > 0
    split = report["collection_split_ms"]["serial"]
    assert split["env step"] > 0 and split["policy (TensorDict, no_grad)"] > 0 and split["policy (bare tensors)"] > 0
    assert len(report["load_average"]["before"]) == 3


def test_fidelity_quick(tmp_path):
    out, report = _run_quick("fidelity", tmp_path)
    assert re.search(rf"training vs evaluation: 1 s: +{NUMBER} cm +{NUMBER} deg", out), out
    divergence = report["divergence"]["training"]["sway"]
    assert all(row["position_m"] >= 0 and row["orientation_rad"] >= 0 for row in divergence.values())
    assert set(report["max_qacc"]) == {"training", "evaluation"}
    assert "stability" in out


def test_arm_ik_quick(tmp_path):
    out, report = _run_quick("arm_ik", tmp_path)
    for name in ("stall test", "no stall test"):
        assert re.search(rf"\[arm_ik\] {name} +: solve median +{NUMBER} ms, mean +{NUMBER} ms", out), out
        result = report["results"][name]
        assert result["median_ms"] > 0 and 0 <= result["capped_descents"] <= 1 and result["mean_residual_m"] >= 0
    assert report["commands"] == 10 and report["mean_time_ratio"] > 0
    # The stall test ends descents early, never later, and reaches the same positions.
    assert report["results"]["stall test"]["capped_descents"] <= report["results"]["no stall test"]["capped_descents"]
    assert report["max_residual_difference_m"] < 1e-3

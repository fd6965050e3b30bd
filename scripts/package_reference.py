"""Packages a stage-1 training checkpoint as the shipped reference policy (``checkpoints/reference/``).

Copies an interval checkpoint (one that resumes exactly) to ``policy.pt``, the run's CSV logs up to it to
``logs/``, plots ``training_curves.png``, merges the evaluation reports of
``recipes/evaluate_reference.py`` (e.g. one per terrain, run side by side) into ``evaluation.json``
and writes ``policy.json``: config, git commit, env steps, wall time and the evaluation figures.

Run::

    python scripts/package_reference.py runs/reference_v2/checkpoints/iteration_004000.pt \\
        --evaluations eval_flat.json eval_rough.json --log-dir runs/reference_v2/logs/reference \\
        --out checkpoints/reference --description "..."
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plot_training import plot_training_curves  # noqa: E402  (scripts/ is on sys.path when run)

from recipes._common import drop_csv_rows_after, load_checkpoint  # noqa: E402
from recipes.evaluate_reference import with_setting_defaults  # noqa: E402


def merge_evaluations(reports: Sequence[dict[str, Any]], checkpoint: Path) -> dict[str, Any]:
    """One report holding every terrain of ``reports``; they must share settings and checkpoint meta."""
    if not reports:
        raise ValueError("no evaluation reports given")
    reports = [{**report, "settings": with_setting_defaults(report["settings"])} for report in reports]
    merged = {key: reports[0][key] for key in ("checkpoint_meta", "settings")}
    merged["checkpoint"] = str(checkpoint)
    merged["results"] = {}
    for report in reports:
        for key in ("checkpoint_meta", "settings"):
            if report[key] != merged[key]:
                raise ValueError(f"evaluation reports disagree on {key}: {report[key]} vs {merged[key]}")
        clash = set(report["results"]) & set(merged["results"])
        if clash:
            raise ValueError(f"terrain(s) {sorted(clash)} evaluated in more than one report")
        merged["results"].update(report["results"])
    return merged


def _kept_init_from(card_path: Path, recorded: dict[str, Any] | None) -> dict[str, Any] | None:
    """The warm-start record of an existing card when it describes the checkpoint's own source, else ``recorded``.

    A card's record may have been corrected after training (e.g. the source moved when a new policy shipped);
    re-packaging with new evaluations keeps that correction instead of the path stored in the checkpoint.
    """
    if recorded is None or not card_path.exists():
        return recorded
    previous = json.loads(card_path.read_text()).get("init_from")
    same_source = previous is not None and all(
        previous.get(key) == recorded.get(key) for key in ("git_commit", "iterations", "env_steps"))
    return previous if same_source else recorded


def package(
    checkpoint: Path,
    evaluations: Sequence[Path],
    log_dir: Path,
    out: Path,
    description: str,
    resume_config: str | None = None,
    additional_evaluations: Sequence[Path] = (),
) -> dict[str, Any]:
    """Writes ``out``/{policy.pt, policy.json, evaluation.json, training_curves.png, logs/}; returns policy.json.

    ``resume_config`` is the config file the resume command names (default: the run's own).
    ``additional_evaluations`` (other settings, e.g. the evaluation physics or fewer episodes) are
    merged among themselves into ``evaluation_additional.json`` and listed in policy.json.
    """
    meta = load_checkpoint(checkpoint)["meta"]
    if not meta.get("segment_boundary"):
        raise ValueError(f"{checkpoint} is not an interval checkpoint (meta.segment_boundary is not set): "
                         "only those resume exactly; pick one from checkpoints/iteration_*.pt")
    reports = [json.loads(Path(path).read_text()) for path in evaluations]
    extra_reports = [json.loads(Path(path).read_text()) for path in additional_evaluations]
    for path, report in zip([*evaluations, *additional_evaluations], [*reports, *extra_reports]):
        if report["checkpoint_meta"]["iterations"] != meta["iterations"]:
            raise ValueError(f"{path} evaluates iteration {report['checkpoint_meta']['iterations']}, "
                             f"but {checkpoint} is iteration {meta['iterations']}")
    out.mkdir(parents=True, exist_ok=True)
    shipped = out / "policy.pt"
    init_from = meta.get("init_from")
    if shipped.exists() and shipped.samefile(checkpoint):  # re-packaging with new evaluations
        init_from = _kept_init_from(out / "policy.json", init_from)
    else:
        shutil.copyfile(checkpoint, shipped)
    evaluation = merge_evaluations(reports, shipped)
    (out / "evaluation.json").write_text(json.dumps(evaluation, indent=2))
    extra = merge_evaluations(extra_reports, shipped) if extra_reports else None
    if extra is not None:
        (out / "evaluation_additional.json").write_text(json.dumps(extra, indent=2))
    shipped_logs = out / "logs"
    if not (shipped_logs.exists() and shipped_logs.samefile(log_dir)):
        if shipped_logs.exists():
            shutil.rmtree(shipped_logs)
        shutil.copytree(log_dir / "scalars", shipped_logs / "scalars")
    # The shipped logs end at the shipped checkpoint, even where the run went on past it.
    drop_csv_rows_after(shipped_logs / "scalars", meta["env_steps"])
    plot_training_curves(shipped_logs, out / "training_curves.png")
    card = {
        "description": description,
        "config": meta["config"],
        "config_source": meta["config_source"],
        "git_commit": meta["git_commit"],
        "iterations": meta["iterations"],
        "env_steps": meta["env_steps"],  # of this run; a warm start's source is in init_from
        "init_from": init_from,
        "wall_time_s": round(meta["wall_time"], 1),
        "saved_at": meta["saved_at"],
        "resume": (f"python recipes/train_reference.py --config {resume_config or meta['config_source']} "
                   f"--output-dir {meta['config']['output_dir']} --resume {shipped}"),
        "evaluation": {"commands": [report.get("command") for report in reports], "settings": evaluation["settings"],
                       "results_mean_ci95": evaluation["results"]},
    }
    if extra is not None:
        card["additional_evaluation"] = {"commands": [report.get("command") for report in extra_reports],
                                         "settings": extra["settings"], "results_mean_ci95": extra["results"]}
    (out / "policy.json").write_text(json.dumps(card, indent=2))
    return card


def main(argv: Sequence[str] | None = None) -> None:
    """CLI entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="an interval checkpoint of train_reference.py")
    parser.add_argument("--evaluations", type=Path, nargs="+", required=True, help="evaluate_reference.py JSON reports")
    parser.add_argument("--log-dir", type=Path, required=True, help="the run's CSVLogger experiment dir")
    parser.add_argument("--out", type=Path, default=Path("checkpoints/reference"))
    parser.add_argument("--description", required=True)
    parser.add_argument("--resume-config", default=None, help="config file for the resume command (default: the run's)")
    parser.add_argument("--additional-evaluations", type=Path, nargs="*", default=(),
                        help="reports with other settings (e.g. the evaluation physics)")
    args = parser.parse_args(argv)
    card = package(args.checkpoint, args.evaluations, args.log_dir, args.out, args.description, args.resume_config,
                   args.additional_evaluations)
    print(f"packaged iteration {card['iterations']} ({card['env_steps']} env steps) into {args.out}")


if __name__ == "__main__":
    main()

"""Command-line and report plumbing shared by the benchmark scripts.

Every benchmark has a ``--quick`` mode (what ``tests/test_benchmarks.py`` runs) and a ``--json
FILE`` option, prints its figures, and records the machine's load averages beside them: the dev
machine is shared, so absolute rates are only comparable between runs at similar load.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any, Callable, Sequence


def load_average() -> tuple[float, float, float]:
    """The 1, 5 and 15 minute load averages of the machine."""
    return os.getloadavg()


def format_load(load: Sequence[float]) -> str:
    """``load 1.23 1.05 0.98`` (1, 5, 15 minutes)."""
    return "load " + " ".join(f"{value:.2f}" for value in load)


def comma_list(text: str, cast: Callable[[str], Any] = str) -> list:
    """``"a,b"`` -> ``[cast("a"), cast("b")]``; an empty item is an error naming the text."""
    items = text.split(",")
    if any(not item.strip() for item in items):
        raise argparse.ArgumentTypeError(f"empty item in the comma-separated list {text!r}")
    try:
        return [cast(item.strip()) for item in items]
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"bad item in {text!r}: {error}") from None


def on_off(text: str) -> bool:
    """``"on"`` -> True, ``"off"`` -> False; anything else is a ValueError naming it."""
    if text not in ("on", "off"):
        raise ValueError(f"{text!r} is neither 'on' nor 'off'")
    return text == "on"


def benchmark_parser(doc: str, quick_help: str) -> argparse.ArgumentParser:
    """A parser described by the first paragraph of ``doc``, with ``--quick`` and ``--json``."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    return parser


def run_benchmark(
    run: Callable[..., dict], args: argparse.Namespace, options: dict[str, Any], quick_options: dict[str, Any]
) -> dict:
    """Runs ``run(**options)`` (updated by ``quick_options`` under ``--quick``), adds the load
    averages before and after, prints them, writes ``--json``; returns the report."""
    if args.quick:
        options = {**options, **quick_options}
    before = load_average()
    report = run(**options)
    after = load_average()
    report["load_average"] = {"before": list(before), "after": list(after)}
    print(f"# machine {format_load(before)} before, {format_load(after)} after (1, 5, 15 min)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=str)
    return report

"""Locating robot models through the ``mujoco-menagerie`` package."""

from __future__ import annotations

import os
import pathlib

import mujoco_menagerie

#: Menagerie robot name and entry point of each model pamp uses.
GO2 = ("unitree_go2", "go2")
WXAI = ("trossen_wxai", "wxai_follower")


class ModelNotFoundError(FileNotFoundError):
    """A Menagerie model could not be found or fetched."""


def menagerie_xml(robot: str, entry: str) -> pathlib.Path:
    """Path to a Menagerie model's XML, with an actionable error when it cannot be found."""
    try:
        path = mujoco_menagerie.get(robot).xml(entry)
    except Exception as err:  # the package raises several error types (no network, unknown root, ...)
        root = os.environ.get("MENAGERIE_ROOT")
        hint = (
            f"MENAGERIE_ROOT={root!r} does not hold {robot!r}/{entry}.xml"
            if root
            else "MENAGERIE_ROOT is not set and the model could not be downloaded"
        )
        raise ModelNotFoundError(
            f"mujoco_menagerie cannot find model {robot!r} (entry {entry!r}): {hint}. On an offline machine, "
            "point MENAGERIE_ROOT at a local Menagerie copy, e.g. "
            "`export MENAGERIE_ROOT=$(realpath ../shared/menagerie)`."
            f" ({type(err).__name__}: {err})"
        ) from err
    if not path.is_file():
        raise ModelNotFoundError(
            f"mujoco_menagerie resolved {robot!r} to {path}, which does not exist; check MENAGERIE_ROOT "
            f"(now {os.environ.get('MENAGERIE_ROOT')!r})."
        )
    return path

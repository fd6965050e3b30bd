"""Test setup: offline Menagerie root and headless rendering."""

import os
import pathlib

_SHARED_MENAGERIE = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "menagerie"
if "MENAGERIE_ROOT" not in os.environ and _SHARED_MENAGERIE.is_dir():
    os.environ["MENAGERIE_ROOT"] = str(_SHARED_MENAGERIE)
os.environ.setdefault("MUJOCO_GL", "egl")

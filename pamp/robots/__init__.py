"""Robot models: the Go2 + WidowX AI legged manipulator and its joint layout.

``pamp.robots.layout`` is plain numpy; the composer entity (which needs dm_control and MuJoCo) is
imported lazily, so code that only needs the joint layout does not load the simulator.
"""

from pamp.robots import layout

__all__ = ["LeggedManipulator", "layout"]


def __getattr__(name: str):
    if name == "LeggedManipulator":
        from pamp.robots.legged_manipulator import LeggedManipulator

        return LeggedManipulator
    raise AttributeError(f"module 'pamp.robots' has no attribute {name!r}")

"""Robot models: the Go2 + WidowX AI legged manipulator and its joint layout."""

from pamp.robots import layout
from pamp.robots.legged_manipulator import LeggedManipulator

__all__ = ["LeggedManipulator", "layout"]

"""Planar path planning: a path through differentiable control points, obstacles, the corridor
of lateral clearances seen by the cross-track error, and risk-cost optimisation."""

from ._compile import compiler_options as compiler_options
from ._corridor_from_path import (
    ClearanceWall as ClearanceWall,
    clearances as clearances,
    corridor_from_path as corridor_from_path,
    path_is_clear as path_is_clear,
)
from ._current import (
    CurrentDrift as CurrentDrift,
    current_drift as current_drift,
)
from ._obstacles import (
    AbstractObstacle as AbstractObstacle,
    Disc as Disc,
    Polygon as Polygon,
    Polyline as Polyline,
    ray_segment_distance as ray_segment_distance,
)
from ._optimise import (
    PathOptimisation as PathOptimisation,
    diverse_starts as diverse_starts,
    optimise_path as optimise_path,
    optimise_paths as optimise_paths,
    path_risk_cost as path_risk_cost,
)
from ._path import BSplinePath as BSplinePath
from ._ray_wall import RayClearanceWall as RayClearanceWall

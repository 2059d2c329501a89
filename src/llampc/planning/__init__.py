"""Planning: minimum-curvature race line (QP, OSQP), per-mu speed-profile library, on-disk cache.

The MPC reference planner lives in :mod:`llampc.planning.reference`.
"""

from .cache import PlanningSettings, cache_dir, plan_arrays, plan_track
from .raceline import (
                       DEFAULT_LENGTH_WEIGHT,
                       DEFAULT_MARGIN,
                       RaceLine,
                       RaceLineSettings,
                       centre_line,
                       distance_to_polyline,
                       min_border_distance,
                       min_curvature_line,
                       resolve_settings,
                       track_scale,
)
from .speed_profile import (
                       CorneringTable,
                       SpeedProfileLibrary,
                       SpeedProfileSettings,
                       braking_deceleration,
                       build_library,
                       cornering_table,
                       motor_acceleration,
                       steady_state_corner,
)

__all__ = [
    "DEFAULT_LENGTH_WEIGHT", "DEFAULT_MARGIN", "CorneringTable", "PlanningSettings", "RaceLine",
    "RaceLineSettings", "SpeedProfileLibrary", "SpeedProfileSettings", "braking_deceleration",
    "build_library", "cache_dir", "centre_line", "cornering_table", "distance_to_polyline",
    "min_border_distance", "min_curvature_line", "motor_acceleration", "plan_arrays", "plan_track",
    "resolve_settings", "steady_state_corner", "track_scale",
]

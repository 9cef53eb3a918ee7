"""siamdepth pipeline: cached stages from stereo recordings to disparity. ``to_points``: a disparity map's 3-D points
(``pipeline.points``)."""
from pipeline.points import to_points

__all__ = ["to_points"]

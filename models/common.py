"""What the networks' config dataclasses share: the checks of their width multiplier and disparity bound."""
from __future__ import annotations


def check_width_max_disp(width: float, max_disp: float) -> None:
    """``ValueError`` unless ``width > 0`` and ``max_disp`` (a fraction of the image width) is in (0, 1]."""
    if not width > 0:
        raise ValueError(f"width must be > 0, got {width}")
    if not 0 < max_disp <= 1:
        raise ValueError(f"max_disp must be in (0, 1] (fraction of the image width), got {max_disp}")

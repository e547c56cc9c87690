"""The bevel direction from the rotation joint (the one definition every package uses)."""

import math


def bevel_sign(rotation_rad: float) -> int:
    """
    Bevel direction from the rotation joint angle [rad].

    +1 while cos(angle) >= 0 (the bevel force points to +y, the direction the needle bends
    before any rotation), -1 otherwise.
    """
    return 1 if math.cos(rotation_rad) >= 0.0 else -1

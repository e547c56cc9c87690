"""
Needle and tissue parameters (paper Table 1) shared with the controller's model.

The plant reads ``needle_model.params.NeedleParams`` (a declared dependency of this package), so
the plant and the controller share defaults and validation.  Nothing here imports ROS.
"""

import math

from needle_model.params import NeedleParams


def bevel_length_m(params: NeedleParams) -> float:
    """Length of the bevel along the axis, D / tan(alpha) (m): 3.5 mm for Table 1."""
    return params.diameter_m / math.tan(math.radians(params.bevel_deg))


__all__ = ['NeedleParams', 'bevel_length_m']

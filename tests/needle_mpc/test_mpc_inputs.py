"""Tier A: the controller-input assembly nmpc_node and the harness share."""

import math

import numpy as np
import pytest

from needle_mpc.controller import Measurement
from needle_mpc.inputs import ControllerInputs

pytestmark = pytest.mark.core


def test_before_any_sample_the_measurement_is_the_fresh_state():
    assert ControllerInputs().measurement() == Measurement(depth_m=0.0)


def test_flips_are_the_sign_changes_of_the_rotation_seen_at_their_depth():
    inp = ControllerInputs()
    # the first sample sets the sign without a flip, whatever the angle
    inp.on_joints(0.001, math.pi)
    assert inp.bevel_sign == -1 and inp.executed_flips_m == []
    for depth, angle in ((0.002, 0.5 * math.pi + 0.1), (0.003, 0.3), (0.004, 0.2),
                         (0.005, -2.0), (0.006, 2.0 * math.pi)):
        inp.on_joints(depth, angle)
    # cos: -0.10 (still -1), 0.96 (flip at 3 mm), 0.98, -0.42 (flip at 5 mm), 1.0 (flip at 6 mm)
    assert inp.executed_flips_m == [0.003, 0.005, 0.006]
    meas = inp.measurement()
    assert meas.depth_m == 0.006 and meas.bevel_sign == 1
    assert meas.executed_flips_m == (0.003, 0.005, 0.006)


def test_the_tip_is_used_only_within_a_millimetre_ahead_of_the_depth():
    inp = ControllerInputs()
    cp = (np.array([0.0, 0.01]), np.array([0.0, 1e-4]))
    inp.on_cutting_path(cp)
    inp.on_tip(0.0095, 2e-4)
    assert inp.measurement().tip_m is None  # no joint state yet: depth 0
    inp.on_joints(0.009, 0.0)
    meas = inp.measurement()
    # at most 1 mm ahead: used, at the depth now
    assert meas.tip_depth_m == 0.009 and meas.tip_m == 2e-4 and meas.cutting_path is cp
    inp.on_tip(0.0101, 3e-4)
    assert inp.measurement().tip_m is None and inp.measurement().tip_depth_m is None
    inp.on_tip(0.008, 3e-4)
    assert inp.measurement().tip_depth_m == 0.008
    inp.on_cutting_path(None)
    assert inp.measurement().cutting_path is None


def test_the_drivers_flips_count_in_progress_and_cross_check_the_turns_the_joints_show():
    # robot/flips (the driver's plan depths) and the bevel-sign changes: a started turn counts
    # at once, a shown one at its measured depth, a disagreement is said (issue 24)
    inp = ControllerInputs()
    assert inp.flip_check() == ''  # nothing from the driver yet
    inp.on_joints(0.0499, 0.0)
    inp.on_driver_flips([0.050])
    assert inp.measurement().executed_flips_m == ()  # not reached: not started
    inp.on_joints(0.0500, 0.3)
    meas = inp.measurement()  # started, the joints do not show it yet: in progress
    assert (meas.executed_flips_m, meas.bevel_sign) == ((0.050,), -1)
    for depth, angle in [(0.05012, 2.0), (0.0505, math.pi)]:
        inp.on_joints(depth, angle)
    meas = inp.measurement()  # shown: at the depth the bevel sign changed
    assert (meas.executed_flips_m, meas.bevel_sign) == ((0.05012,), -1)
    assert inp.flip_check() == ''  # the turn is not yet 1 mm behind
    inp.on_joints(0.0520, math.pi)
    assert inp.flip_check() == '' and inp.measurement().executed_flips_m == (0.05012,)
    inp.on_driver_flips([0.050, 0.0515])  # the next flip, its turn shown 0.15 mm later:
    inp.on_joints(0.05165, 0.0)  # agree while the insertion is less than 1 mm past it
    for depth in (0.0525, 0.0530):
        inp.on_joints(depth, 0.0)
        assert inp.flip_check() == ''
    inp.on_driver_flips([0.050, 0.0515, 0.0520])  # a flip the joints never showed
    inp.on_joints(0.0531, 0.0)
    assert inp.flip_check() == ('robot/flips reports flips at [50.000, 51.500, 52.000] mm, the '
                                'joints turned the bevel at [50.120, 51.650] mm (at 53.1 mm)')
    meas = inp.measurement()  # the plan keeps the measured turns
    assert (meas.executed_flips_m, meas.bevel_sign) == ((0.05012, 0.05165), 1)

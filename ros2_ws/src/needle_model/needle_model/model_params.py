"""
The calibrated model's ROS parameters (``model_ks_n_m2`` ...), declared by predictor and nmpc.

A ``needle_calibrate`` params file (``needle_model.calibration.write_params_file``) sets them in
its ``/**`` section; a negative value (the default) keeps the Table 1 value (or the predictor's
``params_file``).  Read once at start (read-only), like the model's other parameters.
"""

from typing import Any

from rclpy.node import Node

from needle_common.parameters import declare

from .calibration import apply_values, MODES_PARAM, PARAM_NAMES, REINIT_PARAM
from .mechanics import ModelOptions, REINITS
from .params import NeedleParams

_DESCRIPTIONS = {
    'ks_n_m2': ('tissue stiffness Ks of the controller model; < 0: Table 1', 'N/m^2'),
    'q_n': ('transverse cutting force Q of the controller model; < 0: Table 1', 'N'),
    'cs_ns_m2': ('tissue damping Cs of the controller model; < 0: Table 1', 'N s/m^2'),
    'p_n': ('axial cutting force P of the controller model; < 0: Table 1', 'N'),
    'preinsert_m': ('straight pre-insertion of the controller model; < 0: 5 mm', 'm'),
}


def declare_model_params(node: Node, params: NeedleParams, options: ModelOptions
                         ) -> tuple[NeedleParams, ModelOptions]:
    """Declare the ``model_*`` parameters of ``node`` and apply them to the model's."""
    values: dict[str, Any] = {}
    for name, key in PARAM_NAMES.items():
        desc, units = _DESCRIPTIONS[name]
        values[key] = declare(node, key, -1.0, desc + ' (needle_calibrate)', lo=-1.0, hi=1e9,
                              units=units, read_only=True)
    values[MODES_PARAM] = declare(node, MODES_PARAM, -1, 'Galerkin modes of the controller '
                                  "model; < 0: the node's own (needle_calibrate)", lo=-1, hi=24,
                                  read_only=True)
    values[REINIT_PARAM] = declare(node, REINIT_PARAM, '', 'how the controller model is '
                                   're-initialised from image feedback (ModelOptions.reinit); '
                                   "'': the node's own (needle_calibrate)",
                                   choices=('',) + REINITS, read_only=True)
    try:
        return apply_values(values, params, options)
    except ValueError as exc:
        raise ValueError(f'{node.get_name()}: {exc}') from exc

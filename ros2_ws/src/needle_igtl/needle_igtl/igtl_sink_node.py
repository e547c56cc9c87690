"""
Node ``igtl_sink``: the tracked needle to 3D Slicer over OpenIGTLink (an OpenIGTLink server).

3D Slicer's OpenIGTLinkIF connects as a client to ``port`` (default 18944 + 1 = 18945, so a
PLUS Server can keep 18944 on the same machine) and gets, in millimetres in Slicer's RAS
(``tissue_to_ras``, below):

- ``NeedleTip``: POINT, each tracking/tip (a markups fiducial in Slicer);
- ``NeedleShape``: POLYDATA, one line, tracking/cutting_path, the fitted path to the current
  depth (a model);
- ``PredictedPath``: POLYDATA, one line, model/prediction (a model);
- ``DesiredPath``: POLYDATA, one line, the geometry's desired path (``needle_common.geometry``)
  from 0 to ``max_depth_m``;
- ``Target``: POINT, ``target_m``; ``Obstacle``: POINT of diameter 2 ``obstacle_radius_m`` at
  ``obstacle_center_m`` (sent only with a radius > 0);
- ``NeedleBase``: TRANSFORM, robot/joint_states: x = insertion - ``needle_length_m``, rotated
  about x by the rotation joint (a linear transform).

Frames: a tissue point p (m) is sent as ``R (1000 p) + t`` (mm) with ``tissue_to_ras`` = [R t; 0
1] (16 row-major values).  The default, the identity, puts depth x on R, deflection y on A and
the out-of-plane z on S, the entry point at the origin; give the registration of the tissue
(phantom) frame in Slicer's RAS for anything else.  The static items (desired path, target,
obstacle) are sent every ``static_period_s``, so a client that connects late gets them.
"""

from typing import Any, Optional

from geometry_msgs.msg import PointStamped, PoseArray
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState

from needle_common.conversions import all_finite, joint_positions, stamp_to_ns
from needle_common.diagnostics import Health, NodeDiagnostics, OK, WARN
from needle_common.geometry import ScenarioGeometry
from needle_common.guards import InputRejector, SourceGuard
from needle_common.node import run_node
from needle_common.parameters import declare, declare_geometry, ParameterError
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_igtl.conversions import (
    matrix_from_list,
    point_message,
    polyline_message,
    rotation_x,
    TissueToRas,
    transform_message,
)
from needle_igtl.transport import IgtlServer

DEVICES = ('NeedleTip', 'NeedleShape', 'PredictedPath', 'DesiredPath', 'Target', 'Obstacle',
           'NeedleBase')


class IgtlSinkNode(Node):
    """Contract topics -> OpenIGTLink POINT / POLYDATA / TRANSFORM for 3D Slicer."""

    def __init__(self, describe_only: bool = False, **kwargs: object) -> None:
        # describe_only: parameters declared, no port bound (needle_bringup.param_table)
        super().__init__('igtl_sink', **kwargs)

        def p(name: str, default: object, description: str, lo: Optional[float] = None,
              hi: Optional[float] = None, units: str = '') -> Any:
            return declare(self, name, default, description, lo=lo, hi=hi, units=units,
                           read_only=True)

        port = p('port', 18945, 'OpenIGTLink server port 3D Slicer connects to (0: any free '
                 'one, logged)', 0, 65535)
        host = p('host', '', "interface to listen on ('' = all, 127.0.0.1 = this machine)")
        try:
            self._ras = TissueToRas(matrix_from_list(
                p('tissue_to_ras', [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,
                                    0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                  '4x4 row-major: tissue (scaled to mm) -> Slicer RAS (translation mm)'),
                'igtl_sink: tissue_to_ras'))
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        self._max_depth = p('max_depth_m', 0.14, 'desired path drawn to this depth', 1e-3, 2.0,
                            'm')
        # the scenario geometry (/** keys; needle_common.geometry derives the desired path)
        try:
            geo = ScenarioGeometry.from_params(declare_geometry(self), where=self.get_name())
        except ValueError as exc:
            raise ParameterError(f'parameter refused: {exc}') from None
        self._coeffs = list(geo.path_coeffs)  # desired path y(x) = sum c_i x^i (m)
        self._target = list(geo.target_m)
        self._obstacle = list(geo.obstacle_center_m)
        self._radius = geo.obstacle_radius_m
        self._needle_length = p('needle_length_m', 0.2, 'needle length from base to tip', 0.0,
                                2.0, 'm')
        static_period = p('static_period_s', 1.0, 'period of the static items', 0.05, 60.0, 's')
        self._server = None if describe_only else IgtlServer(port=port, host=host)
        self.port = self._server.port if self._server is not None else port
        self._rejector = InputRejector(self)
        self._sources = SourceGuard(self, self._rejector)
        self.sent = {d: 0 for d in DEVICES}
        self._sources.subscribe(PointStamped, 'tracking/tip', self._on_tip, SENSOR_QOS)
        self._sources.subscribe(PoseArray, 'tracking/cutting_path',
                                lambda m: self._on_path(m, 'NeedleShape', 'tracking/cutting_path'),
                                STATE_QOS)
        self._sources.subscribe(PoseArray, 'model/prediction',
                                lambda m: self._on_path(m, 'PredictedPath', 'model/prediction'),
                                STATE_QOS)
        self._sources.subscribe(JointState, 'robot/joint_states', self._on_joints, STATE_QOS)
        self._diag = NodeDiagnostics(self, self._health, self._rejector, sources=self._sources)
        if self._server is None:
            return
        self.create_timer(static_period, self._send_static)
        self.get_logger().info(f'igtl_sink: serving OpenIGTLink on {self._server.host}:'
                               f'{self.port} (devices {", ".join(DEVICES)}, mm in RAS)')

    def _health(self) -> Health:
        assert self._server is not None
        clients = self._server.clients
        state = f'{clients} client(s) on port {self.port}' if clients else \
            f'waiting for a client (3D Slicer) on port {self.port}'
        return Health(state=state, level=OK if clients else WARN, values={
            'clients': clients, 'clients accepted': self._server.accepted,
            'messages sent': self._server.sent, 'messages dropped': self._server.dropped,
            'last client error': self._server.last_error or 'none',
            **{f'sent {d}': n for d, n in self.sent.items()}})

    @property
    def rejected(self) -> int:
        return self._rejector.total

    def _send(self, device: str, data: bytes) -> None:
        if self._server is None:
            return
        self._server.send(data)
        self.sent[device] += 1

    def _on_tip(self, msg: PointStamped) -> None:
        p = msg.point
        if not all_finite((p.x, p.y, p.z)):
            self._rejector.reject('tracking/tip', f'non-finite tip ({p.x}, {p.y}, {p.z})')
            return
        self._send('NeedleTip', point_message('NeedleTip', self._ras.points([p.x, p.y, p.z]),
                                              stamp_to_ns(msg.header.stamp),
                                              rgba=(0, 255, 0, 255), diameter_mm=1.27))

    def _on_path(self, msg: PoseArray, device: str, topic: str) -> None:
        xyz = np.array([(q.position.x, q.position.y, q.position.z) for q in msg.poses], float)
        if xyz.shape[0] < 2:
            self._rejector.reject(topic, f'{xyz.shape[0]} poses, a line needs 2')
            return
        if not np.all(np.isfinite(xyz)):
            self._rejector.reject(topic, 'non-finite positions')
            return
        self._send(device, polyline_message(device, self._ras.points(xyz),
                                            stamp_to_ns(msg.header.stamp)))

    def _on_joints(self, msg: JointState) -> None:
        try:
            j = joint_positions(msg, ('insertion', 'rotation'))
        except ValueError as exc:
            self._rejector.reject('robot/joint_states', str(exc))
            return
        base = (j['insertion'][0] - self._needle_length, 0.0, 0.0)
        self._send('NeedleBase', transform_message(
            'NeedleBase', self._ras.pose(rotation_x(j['rotation'][0]), base),
            stamp_to_ns(msg.header.stamp)))

    def desired_path_m(self, n: int = 141) -> np.ndarray:
        x = np.linspace(0.0, self._max_depth, n)
        y = sum(c * x ** i for i, c in enumerate(self._coeffs))
        return np.column_stack((x, y, np.zeros_like(x)))

    def _send_static(self) -> None:
        now = self.get_clock().now().nanoseconds
        self._send('DesiredPath', polyline_message('DesiredPath',
                                                   self._ras.points(self.desired_path_m()), now))
        if len(self._target) == 2:
            self._send('Target', point_message(
                'Target', self._ras.points([self._target[0], self._target[1], 0.0]), now,
                rgba=(255, 0, 0, 255), diameter_mm=2.0))
        if self._radius > 0 and len(self._obstacle) == 2:
            self._send('Obstacle', point_message(
                'Obstacle', self._ras.points([self._obstacle[0], self._obstacle[1], 0.0]), now,
                rgba=(255, 128, 0, 255), diameter_mm=2000.0 * self._radius))

    def destroy_node(self) -> None:
        if self._server is not None:
            self._server.close()
        super().destroy_node()


def main(args: Optional[list[str]] = None) -> None:
    run_node(IgtlSinkNode, args=args)


if __name__ == '__main__':
    main()

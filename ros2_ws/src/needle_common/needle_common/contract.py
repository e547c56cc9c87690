"""
The topic contract of the needle-steering graph (docs/CONTRACT.md) as data.

Topic names are relative (namespaces and remaps work); the table keys are the names under the
root namespace, as a bag records them.  ``kind`` is 'sensor' (best effort, newest data
matters: images and tip estimates) or 'state' (reliable: robot state, commands, plans).
"""

from dataclasses import dataclass
import math

# Joints of robot/joint_states, in this order: insertion [m], rotation [rad], probe [m].
JOINTS = ('insertion', 'rotation', 'probe')

# Frames (REP 103 units): x along the insertion axis from the entry point, y the in-plane
# deflection (+ = the direction the needle bends before any rotation), z out of plane.
TISSUE_FRAME = 'tissue'
# The fastest insertion any node accepts (m/s): the top of the driver's max_speed_mps range.  A
# faster value on robot/insertion_speed is not a speed the driver can command (refused).
MAX_INSERTION_SPEED_MPS = 0.05
# The transverse image plane: image columns grow with y, rows with z.
PROBE_FRAME = 'us_probe'


def bevel_sign(rotation_rad: float) -> int:
    """
    Bevel direction from the rotation joint angle [rad] (the one definition every package uses).

    +1 while cos(angle) >= 0 (the bevel force points to +y, the direction the needle bends
    before any rotation), -1 otherwise.  ``needle_model.bevel`` re-exports it.
    """
    return 1 if math.cos(rotation_rad) >= 0.0 else -1


@dataclass(frozen=True)
class Topic:
    """One contract topic: its name, ROS type name and QoS kind."""

    name: str
    msgtype: str
    kind: str  # 'sensor' | 'state'


TOPICS: tuple[Topic, ...] = (
    Topic('/us/image_raw', 'sensor_msgs/msg/Image', 'sensor'),
    Topic('/us/image', 'sensor_msgs/msg/Image', 'sensor'),
    Topic('/robot/joint_states', 'sensor_msgs/msg/JointState', 'state'),
    # the probe's pose when no robot holds it (issue 27: a tracked probe, needle_igtl)
    Topic('/probe/pose', 'geometry_msgs/msg/PoseStamped', 'state'),
    Topic('/tracking/tip', 'geometry_msgs/msg/PointStamped', 'sensor'),
    Topic('/tracking/cutting_path', 'geometry_msgs/msg/PoseArray', 'state'),
    Topic('/model/prediction', 'geometry_msgs/msg/PoseArray', 'state'),
    Topic('/model/estimate', 'std_msgs/msg/Float64MultiArray', 'state'),
    Topic('/mpc/command', 'std_msgs/msg/Float64MultiArray', 'state'),
    Topic('/mpc/solve_time', 'std_msgs/msg/Float64', 'state'),
    Topic('/mpc/depth_limit', 'std_msgs/msg/Float64', 'state'),
    Topic('/robot/stop', 'std_msgs/msg/Bool', 'state'),
    Topic('/robot/status', 'std_msgs/msg/String', 'state'),
    # owned by the driver (issue 24), latched: the speed it inserts at, the flips it executed
    Topic('/robot/insertion_speed', 'std_msgs/msg/Float64', 'state'),
    Topic('/robot/flips', 'std_msgs/msg/Float64MultiArray', 'state'),
    Topic('/sim/tip_truth', 'geometry_msgs/msg/PointStamped', 'sensor'),
    Topic('/sim/needle_shape', 'geometry_msgs/msg/PoseArray', 'state'),
    Topic('/sim/us_truth', 'geometry_msgs/msg/PointStamped', 'sensor'),
    Topic('/clock', 'rosgraph_msgs/msg/Clock', 'state'),
    # a clock fault a sim-time node saw (issue 25): the robot driver halts and holds on it
    Topic('/clock/fault', 'std_msgs/msg/String', 'state'),
    # looking at a run (issue 15): every node's health, the viz node's markers and images
    Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', 'state'),
    Topic('/viz/markers', 'visualization_msgs/msg/MarkerArray', 'state'),
    Topic('/us/image_annotated', 'sensor_msgs/msg/Image', 'sensor'),
)
# name -> (type, kind), the form the recorder subscribes from
CONTRACT_TOPICS: dict[str, tuple[str, str]] = {t.name: (t.msgtype, t.kind) for t in TOPICS}
# The topics the nodes name absolutely (``/clock``, ``/diagnostics``: rclpy's clock and
# ``needle_common.diagnostics.TOPIC``): a namespace does not move them.
ABSOLUTE_TOPICS = frozenset({'/clock', '/diagnostics'})


def resolve_topic(name: str, namespace: str = '') -> str:
    """
    The graph name of contract topic ``name`` (a table key) for nodes in ``namespace``.

    As ROS resolves the nodes' own names: a relative topic (``us/image``) goes into the
    namespace (``/lab1/us/image``); an absolute one (``ABSOLUTE_TOPICS``) stays.
    """
    ns = namespace.strip().strip('/')
    if name in ABSOLUTE_TOPICS or not ns:
        return name
    return f'/{ns}/{name.lstrip("/")}'

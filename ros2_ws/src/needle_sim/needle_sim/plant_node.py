"""
plant: the needle-tissue plant (finite-element beam) driven by robot/joint_states.

Publishes the ground truth for evaluation: sim/tip_truth (every update) and sim/needle_shape
(at ``shape_rate_hz``).  Joint samples are queued by the subscription and integrated in stamp
order, so the plant sees the whole rotation profile of each turn; an update runs when a sample
arrives at least 0.75 of an update period (``update_rate_hz``) after the last one integrated.
The plant keeps no timer: it runs on the driver's samples, so it needs no /clock tick of its
own (with /clock at 10 Hz a 30 Hz sim-time timer would fire three at a time).
"""

from collections import deque
from typing import Optional

from geometry_msgs.msg import PointStamped, PoseArray
from rclpy.node import Node
from sensor_msgs.msg import JointState

from needle_common.conversions import joint_positions, ns_to_stamp, stamp_to_ns
from needle_common.diagnostics import Health, NodeDiagnostics
from needle_common.guards import ClockMonitor, InputRejector, SourceGuard, StampGuard
from needle_common.node import run_node
from needle_common.parameters import declare
from needle_common.qos import SENSOR_QOS, STATE_QOS
from needle_sim.conversions import point_msg, shape_cdr
from needle_sim.plant import EFFECTS, Plant, PlantConfig

MAX_FUTURE_NS = 1_000_000_000  # joint states stamped further ahead of the clock are rejected
MAX_GAP_NS = 1_000_000_000  # a longer gap between joint states is not integrated


class PlantNode(Node):

    def __init__(self, **kwargs: object) -> None:
        super().__init__('plant', **kwargs)
        # every parameter is read once here (read-only: none is applied at run time)
        seed = declare(self, 'seed', 0, 'per-run parameter deviations and inhomogeneity phase',
                       lo=0, hi=2 ** 31 - 1, read_only=True)
        dev = declare(self, 'deviation', 0.25,
                      'half-width of the uniform random factors on Ks, Cs, Q, P', lo=0.0, hi=0.9,
                      read_only=True)
        ne = declare(self, 'n_elements', 60, 'beam elements (>= 40)', lo=40, hi=400,
                     read_only=True)
        rate = declare(self, 'update_rate_hz', 30.0,
                       'update rate, at most (an update integrates every queued joint sample '
                       'and publishes sim/tip_truth)', lo=1.0, hi=1000.0, units='Hz',
                       read_only=True)
        shape_rate = declare(self, 'shape_rate_hz', 30.0, 'sim/needle_shape publication rate',
                             lo=0.1, hi=1000.0, units='Hz', read_only=True)
        # the effects beyond the controller model's physics (plant.py module doc); all off is
        # the model's twin
        effects = tuple(e for e in EFFECTS if declare(
            self, e, True, f"the plant's '{e}' effect beyond the model's physics (all three "
            "off: the model's twin)", read_only=True))
        self._plant = Plant(PlantConfig(deviation=dev, n_elements=ne, effects=effects),
                            seed=seed)
        # a shape is due one shape period after the last, less half an update period (timer
        # jitter at equal rates would otherwise skip every other one)
        self._shape_period_ns = int(1e9 / shape_rate - 0.5e9 / rate)
        self._rejector = InputRejector(self)
        self._joint_stamps = StampGuard(self, 'robot/joint_states', self._rejector,
                                        max_future_s=MAX_FUTURE_NS * 1e-9)
        self._sources = SourceGuard(self, self._rejector)
        self._clock_monitor = ClockMonitor(self)
        self._queue: deque[tuple[int, float, float]] = deque(maxlen=10000)
        self._last_ns: Optional[int] = None
        self._last_shape_ns: Optional[int] = None
        self._rotation = 0.0
        self._tip_pub = self.create_publisher(PointStamped, 'sim/tip_truth', SENSOR_QOS)
        self._shape_pub = self.create_publisher(PoseArray, 'sim/needle_shape', STATE_QOS)
        self._update_ns = int(0.75e9 / rate)
        self._sources.subscribe(JointState, 'robot/joint_states', self._on_joints, STATE_QOS)
        self._diag = NodeDiagnostics(self, self._health, self._rejector, sources=self._sources)
        f = self._plant.factors
        self.get_logger().info(
            'plant seed %d: factors Ks %.3f Cs %.3f Q %.3f P %.3f; effects %s'
            % (seed, f['ks_n_m2'], f['cs_ns_m2'], f['q_n'], f['p_n'],
               ' '.join(effects) if effects else 'none (twin)'))

    def _health(self) -> Health:
        state = ('integrating' if self._last_ns is not None
                 else 'waiting for robot/joint_states')
        return Health(state=state, values={'joint samples queued': len(self._queue)})

    @property
    def plant(self) -> Plant:
        return self._plant

    @property
    def rejected(self) -> int:
        return self._rejector.total

    def _on_joints(self, msg: JointState) -> None:
        try:
            pos = joint_positions(msg, ('insertion', 'rotation'))
        except ValueError as exc:
            self._rejector.reject('robot/joint_states', str(exc))
            return
        ins = pos['insertion'][0]
        length = self._plant.config.needle.length_m
        if not 0.0 <= ins <= length:
            self._rejector.reject('robot/joint_states',
                                  f'insertion {ins} m outside [0, {length}]')
            return
        # a stamp from the future would freeze the plant until the clock caught up; duplicated
        # and out-of-order ones are not integrated
        if not self._joint_stamps.accept(msg.header.stamp):
            return
        t_ns = stamp_to_ns(msg.header.stamp)
        self._rotation = pos['rotation'][0]
        self._queue.append((t_ns, ins, self._rotation))
        if self._last_ns is None or t_ns - self._last_ns >= self._update_ns:
            self._update()

    def _update(self) -> None:
        stepped = False
        while self._queue:
            t_ns, ins, rot = self._queue.popleft()
            if self._last_ns is None:
                self._last_ns = t_ns
                continue
            if t_ns <= self._last_ns:
                continue
            if t_ns - self._last_ns > MAX_GAP_NS:
                # a jump in time (e.g. a clock reset) is not integrated as one huge step
                self._rejector.reject('robot/joint_states',
                                      f'gap of {(t_ns - self._last_ns) * 1e-9:.3g} s between '
                                      'joint-state stamps: not integrated, re-anchored')
                self._last_ns = t_ns
                continue
            try:
                self._plant.step((t_ns - self._last_ns) * 1e-9, ins, rot)
            except ValueError as exc:
                self._rejector.reject('robot/joint_states', str(exc))
            self._last_ns = t_ns
            stepped = True
        if not stepped or self._last_ns is None:
            return
        stamp = ns_to_stamp(self._last_ns)
        self._tip_pub.publish(point_msg(self._plant.tip(), stamp, 'tissue'))
        if (self._last_shape_ns is None
                or self._last_ns - self._last_shape_ns >= self._shape_period_ns):
            self._shape_pub.publish(shape_cdr(self._plant.shape(), stamp))
            self._last_shape_ns = self._last_ns


def main(args: Optional[list[str]] = None) -> None:
    run_node(PlantNode, args)


if __name__ == '__main__':
    main()

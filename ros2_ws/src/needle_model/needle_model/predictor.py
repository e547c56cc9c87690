"""
The predictor seam: what a controller needs of a needle model (ROS-free, typing only).

``needle_mpc`` plans bevel flips on any model that can (1) re-initialise its state from image
feedback (``initial_state``: depth, tip deflection, cutting path, bevel sign), (2) predict the
tip under a flip schedule and continue from any node of that prediction (``predict`` and
``TipPrediction.state_at``: the delay compensation advances the state through the flips the
robot performs while a solve runs), and (3) give the exact linear map from the bevel-sign
input to the tip (``transfer``: ``tip = free + T @ sign``, from which the superposition basis
of the optimisation problem is built).  ``MechanicsModel`` (the paper's model) and
``KinematicModel`` (the constant-curvature baseline) both satisfy ``Predictor``; a new model is
a class with these three methods and a ``name``, no base class needed.

The protocols are generic in the model's state type: a model accepts back only the states it
made, so ``MechanicsModel`` is a ``Predictor[NeedleState]`` and ``KinematicModel`` a
``Predictor[KinematicState]``.  States are frozen dataclasses (``ModelState`` asks for
``__dataclass_fields__``): the controller sets the bevel sign of a state with
``dataclasses.replace``.

``measured_state`` is the one rule by which a prediction starts from a measurement (the
nmpc's controller and the predictor node both use it, so the published ``model/prediction``
starts where the controller's plan does).
"""

from typing import (
    Any,
    Callable,
    ClassVar,
    Optional,
    Protocol,
    runtime_checkable,
    Sequence,
    TypeVar,
    Union,
)

import numpy as np

# the cutting-path feedback: None (straight from the entry to the tip), a callable CP(X) [m] of
# depth X [m], or (depths, deflections) samples [m]
CuttingPath = Union[None, Callable[[np.ndarray], np.ndarray],
                    tuple[Sequence[float], Sequence[float]]]


class ModelState(Protocol):
    """
    A model state at an insertion depth: enough to continue a prediction exactly.

    depth_m : insertion depth [m]; tip_m : tip deflection [m]; bevel_sign : +1 or -1.
    """

    __dataclass_fields__: ClassVar[dict[str, Any]]

    @property
    def depth_m(self) -> float: ...

    @property
    def tip_m(self) -> float: ...

    @property
    def bevel_sign(self) -> int: ...


S = TypeVar('S', bound=ModelState)
S_co = TypeVar('S_co', bound=ModelState, covariant=True)


class TipPrediction(Protocol[S_co]):
    """
    A predicted insertion from a state.

    depth_m : (N+1,) the model's depth nodes [m]; tip_m : (N+1,) tip deflection there [m].
    """

    @property
    def depth_m(self) -> np.ndarray: ...

    @property
    def tip_m(self) -> np.ndarray: ...

    def state_at(self, depth_m: float) -> S_co:
        """The model state at a node of this prediction (its bevel sign after the flips)."""
        ...


@runtime_checkable
class Predictor(Protocol[S]):
    """What ``needle_mpc`` (Problem, NmpcController) needs of a needle model."""

    name: str

    def initial_state(self, depth_m: float = 0.0, tip_m: float = 0.0,
                      cutting_path: CuttingPath = None, bevel_sign: int = 1,
                      speed_mps: float = 0.002,
                      flips_m: Optional[Sequence[float]] = None) -> S:
        """
        State from image feedback: depth d0 [m], tip w0 [m], cutting path, bevel sign.

        ``flips_m``: the flips executed so far [m], for a model that re-initialises from its
        own propagated state (``ModelOptions.reinit='observer'``); others ignore it.
        """
        ...

    def predict(self, state: Optional[S], depth_end_m: float, speed_mps: float,
                rotations_m: Sequence[float] = ()) -> TipPrediction[S]:
        """Tip trajectory from ``state`` (None: fresh insertion) to ``depth_end_m`` [m]."""
        ...

    def transfer(self, state: Optional[S], depth_end_m: float,
                 speed_mps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Exact linear map ``tip = free + T @ sign`` of a prediction from ``state``.

        Returns
        -------
        depths : (N+1,) [m]; free : (N+1,) [m]; T : (N+1, N) [m], the tip response to a unit
        mean bevel sign on each step.
        """
        ...


def measured_state(model: Predictor[S], tip_depth_m: Optional[float], tip_m: Optional[float],
                   cutting_path: CuttingPath, bevel_sign_now: int,
                   executed_flips_m: Sequence[float], speed_mps: float
                   ) -> tuple[S, float, tuple[float, ...]]:
    """
    The model state a prediction starts from: at the measured tip, or the fresh start.

    Parameters
    ----------
    tip_depth_m, tip_m : the measured tip (depth [m], deflection [m]); None: no tip yet.
    cutting_path : the measured cutting path (``initial_state``'s).
    bevel_sign_now : the bevel's sign now (+1 / -1), after every executed flip.
    executed_flips_m : the flips executed so far [m], ascending.

    Returns
    -------
    (state, measured depth [m], the executed flips to replay from the state [m]).  With a tip
    beyond the model's start depth (the end of the hand pre-insertion): the state re-initialised
    there, with the bevel's sign at that depth (the flips executed after it undone), and those
    flips to replay.  With no tip, or one within the pre-insertion, where the needle is held
    straight and the model has no state (re-initialised there, the model bent the needle from
    the measured depth: up to 1.0 mm off 2 mm ahead through ultrasound, issue 29 session 9):
    the fresh state with the bevel at +1, measured depth 0, and every executed flip, one within
    the pre-insertion acting from its end (the model's own start).
    """
    fresh = model.initial_state(bevel_sign=1)
    start = float(fresh.depth_m)  # the model starts after the hand pre-insertion
    flips = sorted(float(r) for r in executed_flips_m)
    if tip_depth_m is None or tip_m is None or tip_depth_m <= 0.0 \
            or tip_depth_m < start - 1e-9:
        # the bevel starts at +1 (the contract's direction before any rotation,
        # needle_common.contract.bevel_sign), not the sign now: that one switches half-way
        # through a turn, the flip's depth is its start
        return fresh, 0.0, tuple(max(r, start) for r in flips)
    d_meas = float(tip_depth_m)
    after = tuple(r for r in flips if r > d_meas)
    sign_meas = int(bevel_sign_now) * (-1) ** len(after)
    state = model.initial_state(d_meas, float(tip_m), cutting_path, int(sign_meas), speed_mps,
                                [r for r in flips if r <= d_meas])
    return state, d_meas, after

"""
Tier A: the tracker on images of a generator it was not developed on (issue 26).

``bmode_phantom`` forms frames from scatterers (FFT convolution with a complex PSF, coherent
specular wall reflectors on the needle's circle, envelope and log compression), unlike the
project simulator ``us_sim``.  Pixels of 50 um (the needle 25.4 px across, not the 21 px the
defaults are for), 7.6 MHz, a hollow needle seen as a ring brighter on top; the truth is the
centre of the needle's circle.  Nothing here was tuned to it: the tracker runs with its default
settings and the known needle diameter.
"""

import math

from bmode_phantom import Phantom, PhantomConfig
import numpy as np
import pytest

from needle_tracking.tracker import NeedleTracker, TrackerConfig

pytestmark = pytest.mark.core

DIAMETER_PX = 1.27e-3 / 5.0e-5


def _config() -> TrackerConfig:
    return TrackerConfig(mask_diameter_px=int(round(DIAMETER_PX)), needle_diameter_px=DIAMETER_PX)


def _track(cfg: PhantomConfig, n: int = 50, seed: int = 1, hidden: range = range(0),
           init_offset: tuple[float, float] = (0.0, 0.0)) -> tuple[list, list]:
    ph = Phantom(cfg, seed)
    frames = [ph.frame(k, visible=k not in hidden) for k in range(n)]
    first = frames[0][1]
    tracker = NeedleTracker(_config(), init_uv=(first[0] + init_offset[0],
                                                 first[1] + init_offset[1]))
    return frames, [tracker.update(img) for img, _ in frames]


def _errors(frames: list, results: list) -> list[float]:
    return [math.hypot(r.u - t[0], r.v - t[1]) for r, (_, t) in zip(results, frames)
            if r.ok and t is not None]


@pytest.mark.parametrize('name, cfg', [
    ('ring_50dB', PhantomConfig()),
    ('ring_60dB_gain_-10dB', PhantomConfig(dynamic_range_db=60.0, gain_db=-10.0)),
    ('ring_60dB_gain_-20dB', PhantomConfig(dynamic_range_db=60.0, gain_db=-20.0)),
    ('upper_arc_with_tail', PhantomConfig(wall_floor=0.0, wall_power=4.0, tail=4)),
    ('fast_ring', PhantomConfig(speed_px=3.0)),
])
def test_tracks_the_needle_centre_on_an_independent_generator(name: str,
                                                              cfg: PhantomConfig) -> None:
    frames, results = _track(cfg)
    lost = [k for k, r in enumerate(results) if not r.ok]
    assert len(lost) <= 1, (name, [(k, results[k].reason) for k in lost])
    err = _errors(frames, results)
    assert float(np.sqrt(np.mean(np.square(err)))) <= 1.5, (name, err)
    assert max(err) <= 4.0, (name, err)
    ok = [r for r in results if r.ok]
    # the centre is reported with the appearance it was fitted to and its offset from the
    # Algorithm 5.1 blob centroid
    assert all(r.appearance and math.isfinite(r.offset_v) for r in ok)


def test_operator_click_on_the_bright_upper_wall_still_gives_the_centre() -> None:
    # the operator clicks the brightest spot, the upper wall, a radius above the centre
    frames, results = _track(PhantomConfig(), n=20, init_offset=(2.0, -0.5 * DIAMETER_PX))
    assert all(r.ok for r in results)
    err = _errors(frames, results)
    assert max(err) <= 4.0, err
    # the upper wall is the echo's brightest part: the centre lies below the blob centroid
    assert np.median([r.offset_v for r in results]) > 0.0


def test_no_false_lock_while_the_needle_is_out_of_view_and_reacquisition() -> None:
    frames, results = _track(PhantomConfig(), n=50, hidden=range(15, 35))
    assert not any(r.ok for r in results[15:35])  # speckle, a bright layer, dark inclusions
    assert any(r.status == 'lost' and r.reason for r in results[15:35])
    back = [k for k in range(35, 50) if results[k].ok]
    assert back and back[0] <= 37
    assert max(_errors(frames[35:], results[35:])) <= 4.0


def test_filled_lumen_under_a_bright_wall_is_tracked_with_a_known_upward_bias() -> None:
    # A known limit: scatterers filling the lumen under a specular upper wall 16 dB brighter
    # make a disc whose brightness leans to the top; the disc template's centre follows it
    # (measured 2 to 3 px above the centre on this generator, docs/needle_tracking.md).
    frames, results = _track(PhantomConfig(lumen_amp=3.0))
    assert sum(not r.ok for r in results) <= 1
    err = _errors(frames, results)
    assert float(np.sqrt(np.mean(np.square(err)))) <= 4.0 and max(err) <= 7.0

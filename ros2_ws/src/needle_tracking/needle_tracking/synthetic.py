"""
Small synthetic B-mode generator of transverse needle images, for tests and benchmarks.

ROS-free.  It is a stand-in until (or alongside) the project's ultrasound simulator
(``needle_sim.us_sim``); it models what matters to the tracker of Algorithm 5.1:

- fully developed speckle: a complex Gaussian scatterer field convolved with an anisotropic
  Gaussian point-spread function, envelope-detected and log-compressed (Rayleigh-like
  amplitude statistics), over a slowly varying tissue echogenicity;
- the needle cross-section: a bright, anti-aliased, textured disc of ``needle_diameter_px``
  (1.27 mm / 0.063 mm = about 20 px) centred on the true centroid, which is the ground truth;
- a comet-tail artifact: fading, horizontal-ish reverberation echoes below the disc (rows
  increasing), which the tracker must not mistake for the needle;
- faults: blank frames (dropouts), the needle out of view, clutter blobs of other sizes, and
  gain jumps.

The needle moves smoothly, with sub-pixel motion of up to a few px per frame.
"""

from dataclasses import dataclass, field
import math
from typing import Iterator, Optional

import cv2
import numpy as np


@dataclass(frozen=True)
class SyntheticConfig:
    """
    Parameters of a synthetic sequence.

    Attributes
    ----------
    width, height : int
        Image size (px).
    needle_diameter_px : float
        Diameter of the needle cross-section (px).
    noise : float
        Speckle strength relative to the needle brightness (0.5 = mild, 1.0 = strong).
    needle_gain : float
        Needle echo amplitude relative to the mean tissue envelope.
    comet_echoes : int
        Number of reverberation echoes below the needle.
    n_clutter : int
        Number of static clutter blobs (bright tissue structures of other sizes).
    n_round_clutter : int
        Number of static needle-sized bright discs without a comet tail (hard clutter).
    blank_frames : tuple of int
        Frame indices rendered blank (probe dropout).
    out_of_view : tuple of (int, int)
        Half-open frame ranges where the needle is not in the image (truth None).
    gain_jumps : tuple of (int, float)
        (frame index, gain factor) from that frame on.
    speed_px : float
        Peak speed of the needle (px/frame).

    """

    width: int = 640
    height: int = 480
    needle_diameter_px: float = 20.0
    noise: float = 0.6
    needle_gain: float = 3.0
    comet_echoes: int = 6
    n_clutter: int = 0
    n_round_clutter: int = 0
    blank_frames: tuple[int, ...] = ()
    out_of_view: tuple[tuple[int, int], ...] = ()
    gain_jumps: tuple[tuple[int, float], ...] = ()
    speed_px: float = 2.0
    start_uv: tuple[float, float] = (320.0, 240.0)
    psf_sigma_px: tuple[float, float] = field(default=(1.6, 0.9))  # lateral, axial

    def __post_init__(self) -> None:
        if self.width < 96 or self.height < 96:
            raise ValueError(f'width/height must be >= 96 px, got {self.width}x{self.height}')
        if not 4.0 <= self.needle_diameter_px <= 80.0:
            raise ValueError(
                f'needle_diameter_px must be in [4, 80], got {self.needle_diameter_px}')
        if not 0.0 <= self.noise <= 3.0:
            raise ValueError(f'noise must be in [0, 3], got {self.noise}')
        if self.speed_px < 0.0:
            raise ValueError(f'speed_px must be >= 0, got {self.speed_px}')


class SyntheticSequence:
    """
    Render a seeded synthetic sequence frame by frame.

    ``frame(k)`` returns ``(image, truth)``: ``image`` uint8 of shape (height, width) and
    ``truth`` the (u, v) centroid of the needle disc in px (column, row), or None when the
    needle is out of view or the frame is blank.
    """

    def __init__(self, config: SyntheticConfig = SyntheticConfig(), seed: int = 0) -> None:
        self.config = config
        self._seed = int(seed)
        rng = np.random.default_rng(self._seed)
        h, w = config.height, config.width
        # Slowly varying tissue echogenicity (0.6..1.4), fixed for the sequence.
        low = rng.standard_normal((h // 32 + 2, w // 32 + 2)).astype(np.float32)
        low = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC)
        self._tissue = np.clip(1.0 + 0.2 * low, 0.6, 1.4).astype(np.float32)
        # Trajectory parameters: smooth Lissajous-like drift.
        self._phase = rng.uniform(0.0, 2.0 * math.pi, size=2)
        self._period = rng.uniform(60.0, 140.0, size=2)
        self._clutter = self._make_clutter(rng)

    def _make_clutter(self, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        h, w = cfg.height, cfg.width
        img = np.zeros((h, w), np.float32)
        for _ in range(cfg.n_clutter):
            cu = rng.uniform(20, w - 20)
            cv = rng.uniform(20, h - 20)
            if rng.random() < 0.5:  # small bright speck, a third of the needle size
                ax = (cfg.needle_diameter_px / 6.0, cfg.needle_diameter_px / 6.0)
            else:  # elongated tissue boundary
                ax = (cfg.needle_diameter_px * rng.uniform(1.5, 3.0), cfg.needle_diameter_px / 5.0)
            cv2.ellipse(img, (int(cu), int(cv)), (max(1, int(ax[0])), max(1, int(ax[1]))),
                        float(rng.uniform(0, 180)), 0, 360, float(rng.uniform(0.6, 1.0)), -1)
        for _ in range(cfg.n_round_clutter):
            cu = rng.uniform(40, w - 40)
            cv = rng.uniform(40, h - 40)
            cv2.circle(img, (int(cu), int(cv)), int(cfg.needle_diameter_px / 2), 1.0, -1)
        return img

    def position(self, k: int) -> tuple[float, float]:
        """Return the true needle centroid (u, v) px at frame ``k`` (visible or not)."""
        cfg = self.config
        amp = cfg.speed_px * self._period / (2.0 * math.pi)  # peak speed = speed_px
        ph = self._phase
        arg = 2.0 * math.pi * k / self._period + ph
        u = cfg.start_uv[0] + amp[0] * (math.sin(arg[0]) - math.sin(ph[0]))
        v = cfg.start_uv[1] + 0.5 * amp[1] * (math.sin(arg[1]) - math.sin(ph[1]))
        return float(u), float(v)

    def _visible(self, k: int) -> bool:
        return not any(a <= k < b for a, b in self.config.out_of_view)

    def _gain(self, k: int) -> float:
        g = 1.0
        for k0, factor in sorted(self.config.gain_jumps):
            if k >= k0:
                g = factor
        return g

    def frame(self, k: int) -> tuple[np.ndarray, Optional[tuple[float, float]]]:
        """Render frame ``k``: (uint8 image (H, W), truth (u, v) px or None)."""
        cfg = self.config
        h, w = cfg.height, cfg.width
        if k in cfg.blank_frames:
            return np.zeros((h, w), np.uint8), None
        rng = np.random.default_rng((self._seed, k))
        sl, sa = cfg.psf_sigma_px
        re = rng.standard_normal((h, w), dtype=np.float32)
        im = rng.standard_normal((h, w), dtype=np.float32)
        # Reflectivity (amplitude of the scatterers): tissue plus needle plus clutter.
        refl = self._tissue * cfg.noise
        truth = None
        if self._visible(k):
            u, v = self.position(k)
            if 0.0 <= u < w and 0.0 <= v < h:
                truth = (u, v)
                refl = refl + cfg.needle_gain * self._needle_map(u, v)
        refl = refl + cfg.needle_gain * 0.8 * self._clutter
        re = cv2.GaussianBlur(re * refl, (0, 0), sigmaX=sl, sigmaY=sa)
        im = cv2.GaussianBlur(im * refl, (0, 0), sigmaX=sl, sigmaY=sa)
        env = cv2.magnitude(re, im) * self._gain(k)
        # Log compression to 8 bits, 40 dB dynamic range over the needle level.
        ref = cfg.needle_gain * 0.35
        db = 20.0 * np.log10(env / ref + 1e-6)
        img = np.clip((db + 40.0) * (255.0 / 46.0), 0.0, 255.0)
        return img.astype(np.uint8), truth

    def _needle_map(self, u: float, v: float) -> np.ndarray:
        """Reflectivity of the disc (anti-aliased) and its comet tail, shape (H, W)."""
        cfg = self.config
        h, w = cfg.height, cfg.width
        r = cfg.needle_diameter_px / 2.0
        out = np.zeros((h, w), np.float32)
        pad = int(r + 4 * cfg.comet_echoes + 12)
        u0, u1 = max(0, int(u - pad)), min(w, int(u + pad) + 1)
        v0, v1 = max(0, int(v - r - 3)), min(h, int(v + pad) + 1)
        if u0 >= u1 or v0 >= v1:
            return out
        yy, xx = np.mgrid[v0:v1, u0:u1].astype(np.float32)
        dist = np.hypot(xx - u, yy - v)
        out[v0:v1, u0:u1] = np.clip(r + 0.5 - dist, 0.0, 1.0)
        # Comet tail: echoes every ~r/2.5 px below the disc, fading, slightly narrower.
        spacing = max(2.0, r / 2.5)
        for j in range(1, cfg.comet_echoes + 1):
            row = v + r + 2.0 + j * spacing
            half = r * (0.9 - 0.06 * j)
            amp = 0.9 * 0.8 ** j
            band = np.clip(1.2 - np.abs(yy - row), 0.0, 1.0) * (np.abs(xx - u) <= half)
            out[v0:v1, u0:u1] += amp * band
        return out

    def __iter__(self) -> Iterator[tuple[np.ndarray, Optional[tuple[float, float]]]]:
        k = 0
        while True:
            yield self.frame(k)
            k += 1


def default_sequences(n_frames: int = 200) -> dict[str, SyntheticConfig]:
    """Named sequences used by the evaluation: noise levels, then artifacts and dropouts."""
    del n_frames
    return {
        'low_noise': SyntheticConfig(noise=0.4),
        'medium_noise': SyntheticConfig(noise=0.7),
        'high_noise': SyntheticConfig(noise=1.0),
        'fast_motion': SyntheticConfig(noise=0.7, speed_px=4.0),
        'clutter': SyntheticConfig(noise=0.7, n_clutter=12),
        'gain_jumps': SyntheticConfig(noise=0.7, gain_jumps=((50, 0.5), (120, 1.6))),
        'dropouts': SyntheticConfig(noise=0.7, blank_frames=(40, 41, 90, 150, 151, 152),
                                    out_of_view=((100, 115),)),
        'round_clutter': SyntheticConfig(noise=0.7, n_round_clutter=4, out_of_view=((60, 80),)),
    }

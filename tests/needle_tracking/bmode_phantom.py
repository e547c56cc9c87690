"""
A second, independent B-mode image generator for the tracker's tests (issue 26).

Deliberately unlike the project's simulator (``us_sim``: a precomputed speckle texture cropped
per elevation slice, a needle drawn as an envelope-domain disc with a banded comet tail): here
every frame is formed from scatterers the way a beamformed image is,

- tissue: complex Gaussian scatterers on the pixel grid, weighted by an echogenicity map (a
  bright layer, two hypoechoic inclusions), convolved by FFT with a complex (baseband,
  analytic) anisotropic point-spread function: a Gaussian envelope, narrow axially and wider
  laterally, modulated at the transmit wavelength along the beam;
- speckle decorrelates between frames by mixing in fresh scatterers (correlation ``rho``);
- the needle: point reflectors on its circle (the outer wall of a hollow needle), with an
  angle-dependent reflectivity: a coherent specular part strongest on top plus a diffuse part
  (random phases, a rough wall) all round; optionally scatterers
  filling the lumen (a stylet) and reverberation copies of the upper wall below it (a comet
  tail); each reflector is added as the sampled PSF at its sub-pixel position;
- envelope detection (magnitude) plus electronic noise, log compression to a dynamic range and
  a display gain, 8 bits.

The truth is the centre of the needle's circle.  Not imported by the package.
"""

from dataclasses import dataclass
import math
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class PhantomConfig:
    """Settings (pixels of ``pixel_m``; the defaults: 7.6 MHz, 50 um pixels)."""

    size: int = 224
    pixel_m: float = 5.0e-5
    needle_diameter_m: float = 1.27e-3
    wavelength_px: float = 4.05  # 1540 m/s / 7.6 MHz / 50 um
    psf_axial_px: float = 1.6
    psf_lateral_px: float = 2.8
    wall_amp: float = 20.0  # needle wall reflector amplitude (per reflector)
    wall_floor: float = 0.5  # reflectivity of the wall away from the top (0: upper arc only)
    wall_power: float = 2.0  # specular fall-off, cos(theta) ** power
    lumen_amp: float = 0.0  # scatterers filling the lumen (a filled disc), relative to tissue
    tail: int = 0  # reverberation copies of the upper wall below it
    dynamic_range_db: float = 50.0
    gain_db: float = 0.0
    rho: float = 0.3  # fraction of fresh scatterers per frame
    speed_px: float = 0.6  # needle speed (px per frame)
    noise: float = 0.05  # electronic noise (tissue envelope = 1)


class Phantom:
    """Frames of a needle moving across tissue; ``frame(k)`` -> (uint8 image, centre or None)."""

    def __init__(self, cfg: PhantomConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng(seed)
        n = cfg.size
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
        echo = np.ones((n, n))
        echo[(yy > 0.18 * n) & (yy < 0.23 * n)] = 5.0  # a bright tissue layer
        for cu, cv, r in ((0.25 * n, 0.75 * n, 0.1 * n), (0.8 * n, 0.35 * n, 0.08 * n)):
            echo[(xx - cu) ** 2 + (yy - cv) ** 2 < r * r] = 0.15  # hypoechoic inclusions
        self._amp = np.sqrt(echo)
        # the complex PSF's transfer function (FFT convolution, periodic: the frame is a tile)
        dz = np.fft.fftfreq(n) * n
        dx = np.fft.fftfreq(n) * n
        kz, kx = np.meshgrid(dz, dx, indexing='ij')
        psf = (np.exp(-0.5 * ((kz / cfg.psf_axial_px) ** 2 + (kx / cfg.psf_lateral_px) ** 2))
               * np.exp(2j * math.pi * kz / cfg.wavelength_px))
        self._psf_f = np.fft.fft2(psf)
        self._scat = self._fresh()
        ref = np.abs(np.fft.ifft2(np.fft.fft2(self._scat) * self._psf_f)).mean()
        self._ref = float(ref)
        self._phase = self._rng.uniform(0, 2 * math.pi, 2)
        self._start = (0.5 * n + self._rng.uniform(-8, 8), 0.5 * n + self._rng.uniform(-8, 8))

    def _fresh(self) -> np.ndarray:
        n = self.cfg.size
        return (self._rng.standard_normal((n, n)) + 1j * self._rng.standard_normal((n, n)))

    def centre(self, k: int) -> tuple[float, float]:
        """The needle's centre (u, v) px at frame ``k``: an oscillation, peak speed speed_px."""
        c = self.cfg
        amp = c.speed_px * 60.0 / (2.0 * math.pi)  # a 60-frame period
        u = self._start[0] + amp * math.sin(2.0 * math.pi * k / 60.0 + self._phase[0])
        v = self._start[1] + 0.4 * amp * math.sin(2.0 * math.pi * k / 85.0 + self._phase[1])
        return u, v

    def _splat(self, img: np.ndarray, pts: np.ndarray, amps: np.ndarray) -> None:
        """Add complex point reflectors at sub-pixel (u, v) to ``img`` (bilinear weights)."""
        n = self.cfg.size
        u, v = pts[:, 0], pts[:, 1]
        iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)
        fu, fv = u - iu, v - iv
        for du, dv, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                          (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
            cu, cv = iu + du, iv + dv
            ok = (cu >= 0) & (cu < n) & (cv >= 0) & (cv < n)
            np.add.at(img, (cv[ok], cu[ok]), (amps * w)[ok])

    def frame(self, k: int, visible: bool = True, blank: bool = False
              ) -> tuple[np.ndarray, Optional[tuple[float, float]]]:
        """Render frame ``k`` (advance the speckle one step first)."""
        c = self.cfg
        n = c.size
        if blank:
            return np.zeros((n, n), np.uint8), None
        a = math.sqrt(c.rho)
        self._scat = math.sqrt(1.0 - c.rho) * self._scat + a * self._fresh()
        refl = self._scat * self._amp
        truth = None
        if visible:
            cu, cv = self.centre(k)
            truth = (cu, cv)
            r = 0.5 * c.needle_diameter_m / c.pixel_m
            m = int(2 * math.pi * r / 0.7)  # reflectors 0.7 px apart: a continuous wall
            th = np.linspace(-math.pi, math.pi, m, endpoint=False)  # 0 = the top
            # specular (coherent) on top, diffuse (random phase: a rough wall) all round
            wall = ((1.0 - c.wall_floor) * np.maximum(np.cos(th), 0.0) ** c.wall_power
                    + c.wall_floor * np.exp(2j * math.pi * self._rng.random(m)))
            pts = [np.column_stack([cu + r * np.sin(th), cv - r * np.cos(th)])]
            amps = [c.wall_amp * wall]
            top = np.abs(th) < 0.6
            for j in range(1, c.tail + 1):  # reverberations of the upper wall, below it
                pts.append(pts[0][top] + [0.0, j * 1.7 * r])
                amps.append(c.wall_amp * 0.55 ** j * wall[top])
            self._splat(refl, np.concatenate(pts), np.concatenate(amps))
            if c.lumen_amp > 0.0:
                yy, xx = np.mgrid[0:n, 0:n]
                inside = (xx - cu) ** 2 + (yy - cv) ** 2 < (0.9 * r) ** 2
                refl = refl + np.where(inside, c.lumen_amp, 0.0) * self._fresh()
        field = np.fft.ifft2(np.fft.fft2(refl) * self._psf_f)
        env = np.abs(field) / self._ref
        env += c.noise * np.abs(self._rng.standard_normal((n, n)))
        # tissue mean envelope at -30 dB of the top of the displayed range (before gain)
        db = 20.0 * np.log10(np.maximum(env, 1e-6)) - 30.0
        img = (db + c.dynamic_range_db + c.gain_db) * (255.0 / c.dynamic_range_db)
        return np.clip(img, 0, 255).astype(np.uint8), truth

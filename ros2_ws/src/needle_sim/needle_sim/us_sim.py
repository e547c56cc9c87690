"""
Transverse B-mode ultrasound simulator at the probe plane (ROS-free, deterministic for a seed).

Image formation, the way a scanner makes it: random point scatterers are convolved with an RF
point-spread function (a Gaussian envelope modulated along the beam), the envelope is the
magnitude of the analytic signal (Hilbert transform along the beam), then echogenicity, depth
attenuation, gain and electronic noise are applied and the envelope is log-compressed to 8 bits.

For real time the speckle is precomputed once per tissue layer as a large complex (analytic)
texture.  A transverse image at probe position x crops the texture at a seeded offset chosen
per elevation slice (``slice_thickness_m``); between two slices the two crops are mixed with
power-preserving weights (cos, sin), so the speckle decorrelates smoothly as the probe moves
and the same x always shows the same scatterers.  The needle cross-section (1.27 mm), its
comet-tail reverberation, bright layer boundaries and optional clutter are added to the
envelope before log compression.

Geometry (docs/CONTRACT.md): columns u grow with +y, rows v with +z,
y = (u - u0) * pixel_size_m, z = (v - v0) * pixel_size_m.
"""

from dataclasses import dataclass
import math
from typing import Optional

import cv2
import numpy as np
from scipy import fft as sp_fft

#: image rows rendered at a time (a band's intermediate arrays stay in the cache between steps)
_BAND_ROWS = 64


@dataclass(frozen=True)
class UsFaults:
    """
    Configurable faults.

    Attributes
    ----------
    drop_prob : probability that a frame is not delivered at all.
    blank_prob : probability that a frame is all black (no needle, truth None).
    gain_change_time_s : from this time on the gain is multiplied by ``gain_change_factor``
        (negative: never).
    gain_change_factor : the sudden gain factor.
    out_of_view : ((t_start, t_end), ...) time intervals (s) in which the needle is out of
        the image plane (not rendered, truth None).
    clutter_count : extra bright echoes (e.g. calcifications) per elevation slice.
    clutter_brightness : their peak amplitude, relative to the needle echo.

    """

    drop_prob: float = 0.0
    blank_prob: float = 0.0
    gain_change_time_s: float = -1.0
    gain_change_factor: float = 1.0
    out_of_view: tuple[tuple[float, float], ...] = ()
    clutter_count: int = 0
    clutter_brightness: float = 1.0
    saturated_prob: float = 0.0

    def __post_init__(self) -> None:
        for name in ('drop_prob', 'blank_prob', 'saturated_prob'):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f'UsFaults.{name} must be in [0, 1], got {value}')
        if not math.isfinite(self.gain_change_factor) or self.gain_change_factor <= 0.0:
            raise ValueError(f'UsFaults.gain_change_factor must be > 0, '
                             f'got {self.gain_change_factor}')
        if self.clutter_count < 0:
            raise ValueError(f'UsFaults.clutter_count must be >= 0, got {self.clutter_count}')
        if self.clutter_brightness < 0.0:
            raise ValueError(f'UsFaults.clutter_brightness must be >= 0, '
                             f'got {self.clutter_brightness}')
        for interval in self.out_of_view:
            if len(interval) != 2 or interval[1] < interval[0]:
                raise ValueError(f'UsFaults.out_of_view intervals must be (start, end) with '
                                 f'end >= start, got {interval}')


@dataclass(frozen=True)
class UsSimConfig:
    """
    Ultrasound simulator settings.

    Attributes
    ----------
    width, height : image size (px).  pixel_size_m : pixel size (m).  u0, v0 : pixel of y=z=0.
    needle_diameter_m : outer diameter of the needle (m).
    slice_thickness_m : elevation distance over which the speckle decorrelates (m).
    psf_axial_px, psf_lateral_px : Gaussian PSF sigmas (px) along rows and columns.
    rf_cycles_per_px : RF modulation frequency along the beam (rows).
    scatterers_per_px : scatterer density of the tissue (fully developed speckle when >> 1
        per resolution cell); ``gel_scatterers_per_px`` the same for the gelatin layer.
    gel_depth_m : depth below the probe face (top row) of the gelatin/tissue boundary (m).
    boundary_wave_px : amplitude (px) of the boundary's waviness.
    gel_echogenicity, tissue_echogenicity : mean envelope scale of each layer.
    boundary_brightness : peak amplitude of the bright boundary echo (tissue mean = 1).
    fascia_depth_m : depth of a second, deeper bright boundary inside the tissue (<0: none).
    attenuation_per_m : envelope attenuation exp(-a * depth) (1/m) after the scanner's TGC.
    gain : overall envelope gain.
    noise_level : electronic noise amplitude (tissue mean = 1).
    dynamic_range_db : displayed dynamic range (dB).  floor_db : level shown black (dB).
    needle_brightness : needle echo amplitude (tissue mean = 1).
    comet_length_m, comet_period_m : comet-tail reverberation length and band spacing (m).
    comet_brightness : comet-tail amplitude at its start, relative to the needle echo.
    needle_fill : amplitude of the needle's interior relative to its wall: 1 is the filled disc
        (the default, the image the graph and the evaluation use), 0 a hollow lumen (a ring).
    needle_arc_deg : angular extent of the wall echo, centred on the top (360: the whole
        circle; 180: the upper half, the usual specular arc; < 180: a partial arc).
    needle_wall_px : Gaussian sigma (px) of the wall echo across the wall (ring, arcs).
    needle_top_boost : how much brighter the upper wall is (x (1 + boost) at the top,
        x (1 - boost) at the bottom).
    display_gain_db : display gain added after log compression (dB; shifts every gray level).
    tgc_slope_db_per_m : residual depth gain of a mis-set TGC (dB per m of depth; > 0 deeper
        brighter), on top of ``attenuation_per_m``.
    z_drift_per_m : out-of-plane drift of the needle, z = drift * probe x (m per m).
    texture_rows, texture_cols : size of the precomputed speckle textures (px).
    faults : UsFaults.

    """

    width: int = 640
    height: int = 480
    pixel_size_m: float = 6.3e-5
    u0: float = 320.0
    v0: float = 240.0
    needle_diameter_m: float = 1.27e-3
    slice_thickness_m: float = 4e-4
    psf_axial_px: float = 1.6
    psf_lateral_px: float = 3.0
    rf_cycles_per_px: float = 0.22
    scatterers_per_px: float = 2.0
    gel_scatterers_per_px: float = 0.01
    gel_depth_m: float = 5e-3
    boundary_wave_px: float = 6.0
    gel_echogenicity: float = 4.0
    tissue_echogenicity: float = 1.0
    boundary_brightness: float = 5.0
    fascia_depth_m: float = 25e-3
    attenuation_per_m: float = 20.0
    gain: float = 1.0
    noise_level: float = 0.03
    dynamic_range_db: float = 55.0
    floor_db: float = -30.0
    needle_brightness: float = 40.0
    comet_length_m: float = 3.5e-3
    comet_period_m: float = 4.5e-4
    comet_brightness: float = 0.35
    needle_fill: float = 1.0
    needle_arc_deg: float = 360.0
    needle_wall_px: float = 1.5
    needle_top_boost: float = 0.5
    display_gain_db: float = 0.0
    tgc_slope_db_per_m: float = 0.0
    z_drift_per_m: float = 0.0
    texture_rows: int = 1024
    texture_cols: int = 1024
    faults: UsFaults = UsFaults()

    def __post_init__(self) -> None:
        for name in ('width', 'height', 'texture_rows', 'texture_cols'):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 16:
                raise ValueError(f'UsSimConfig.{name} must be an integer >= 16, '
                                 f'got {getattr(self, name)}')
        if self.texture_rows < self.height + 16 or self.texture_cols < self.width + 16:
            raise ValueError('UsSimConfig.texture_rows/texture_cols must exceed the image size '
                             'by at least 16 px')
        positive = ('pixel_size_m', 'needle_diameter_m', 'slice_thickness_m', 'psf_axial_px',
                    'psf_lateral_px', 'scatterers_per_px', 'gel_scatterers_per_px',
                    'dynamic_range_db', 'comet_period_m', 'gain')
        for name in positive:
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f'UsSimConfig.{name} must be finite and > 0, got {value}')
        nonneg = ('gel_depth_m', 'boundary_wave_px', 'gel_echogenicity', 'tissue_echogenicity',
                  'boundary_brightness', 'attenuation_per_m', 'noise_level',
                  'needle_brightness', 'comet_length_m', 'comet_brightness', 'rf_cycles_per_px',
                  'needle_fill', 'needle_wall_px')
        for name in nonneg:
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f'UsSimConfig.{name} must be finite and >= 0, got {value}')
        for name in ('u0', 'v0', 'floor_db', 'z_drift_per_m', 'fascia_depth_m',
                     'display_gain_db', 'tgc_slope_db_per_m'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'UsSimConfig.{name} must be finite')
        if not 0.0 < self.needle_arc_deg <= 360.0:
            raise ValueError(f'UsSimConfig.needle_arc_deg must be in (0, 360], '
                             f'got {self.needle_arc_deg}')
        if not 0.0 <= self.needle_top_boost <= 1.0:
            raise ValueError(f'UsSimConfig.needle_top_boost must be in [0, 1], '
                             f'got {self.needle_top_boost}')

    @property
    def attenuation_net_per_m(self) -> float:
        """Envelope attenuation (1/m) with the TGC's residual slope (the same when it is 0)."""
        return self.attenuation_per_m - self.tgc_slope_db_per_m * math.log(10.0) / 20.0

    @property
    def filled_disc(self) -> bool:
        """True for the default needle echo (filled disc, upper wall x 1.5)."""
        return (self.needle_fill == 1.0 and self.needle_arc_deg == 360.0
                and self.needle_top_boost == 0.5)


@dataclass(frozen=True)
class UsFrame:
    """
    One simulated acquisition.

    ``image`` is None for a dropped frame; ``truth`` is the needle centroid (u, v) in px or None
    when no needle is visible; ``flags`` names the faults applied (e.g. ``('blank',)``).
    """

    t: float
    image: Optional[np.ndarray]
    truth: Optional[tuple[float, float]]
    flags: tuple[str, ...]


def analytic_signal_rows(rf: np.ndarray) -> np.ndarray:
    """
    Analytic signal of each column of ``rf`` (along axis 0): ``scipy.signal.hilbert(rf, axis=0)``.

    The same FFT calls and spectrum weights as scipy's (1.17), so the values are the same bit
    for bit (tests/needle_sim/test_sim_us.py compares them).  ``scipy.signal`` is not imported:
    it pulls in scipy.stats, scipy.optimize and more, 1.0 s of CPU at every us_sim start-up
    against 0.25 s for ``scipy.fft`` (``python -X importtime``).
    """
    n = rf.shape[0]
    spectrum = sp_fft.fft(rf, n, axis=0)
    spectrum[1:(n + 1) // 2] *= 2.0
    spectrum[n // 2 + 1:] = 0.0
    return sp_fft.ifft(spectrum, axis=0)


def speckle_texture(rows: int, cols: int, cfg: UsSimConfig, density: float,
                    rng: np.random.Generator, reference_density: Optional[float] = None
                    ) -> np.ndarray:
    """
    Analytic (complex) RF speckle: scatterers * PSF, Hilbert transform along the beam.

    Parameters
    ----------
    rows : int
        Texture rows (px).
    cols : int
        Texture columns (px).
    cfg : UsSimConfig
        The PSF settings.
    density : float
        Mean scatterers per pixel (Poisson count, Gaussian amplitudes).
    rng : numpy.random.Generator
        Random generator.
    reference_density : float, optional
        The envelope is normalised so that a texture of this density (default
        ``density``) has mean envelope 1; sparser textures are proportionally darker.

    Returns
    -------
    ndarray, complex64, shape (rows, cols)
        Analytic RF signal; for fully developed speckle at the reference density the mean
        envelope ``|.|`` is 1 (E|A|^2 = 4 / pi).

    """
    counts = rng.poisson(density, size=(rows, cols))
    amp = rng.standard_normal((rows, cols)) * np.sqrt(counts)  # sum of `count` N(0, 1) echoes
    half_a = int(math.ceil(4 * cfg.psf_axial_px))
    half_l = int(math.ceil(4 * cfg.psf_lateral_px))
    za = np.arange(-half_a, half_a + 1)
    yl = np.arange(-half_l, half_l + 1)
    psf_a = np.exp(-0.5 * (za / cfg.psf_axial_px) ** 2) * np.cos(
        2.0 * math.pi * cfg.rf_cycles_per_px * za)
    psf_l = np.exp(-0.5 * (yl / cfg.psf_lateral_px) ** 2)
    rf = cv2.sepFilter2D(amp.astype(np.float32), cv2.CV_32F, psf_l.astype(np.float32),
                         psf_a.astype(np.float32), borderType=cv2.BORDER_REFLECT)
    analytic = analytic_signal_rows(rf)
    power = float(np.mean(np.abs(analytic) ** 2))
    if reference_density is not None:
        power *= reference_density / density
    analytic *= math.sqrt((4.0 / math.pi) / max(power, 1e-30))
    return analytic.astype(np.complex64)


class UltrasoundSim:
    """
    Transverse B-mode frames of the needle at the probe plane.

    Parameters
    ----------
    config : UsSimConfig
    seed : int
        Fixes the textures, slice offsets, boundary, clutter, noise and faults.

    """

    def __init__(self, config: Optional[UsSimConfig] = None, seed: int = 0) -> None:
        self.config = config if config is not None else UsSimConfig()
        cfg = self.config
        self._rng = np.random.default_rng(seed)
        rng = np.random.default_rng([seed, 1])
        h, w = cfg.height, cfg.width
        self._tex_tissue = speckle_texture(cfg.texture_rows, cfg.texture_cols, cfg,
                                           cfg.scatterers_per_px, rng)
        self._tex_gel = speckle_texture(cfg.texture_rows, cfg.texture_cols, cfg,
                                        cfg.gel_scatterers_per_px, rng, cfg.scatterers_per_px)
        n_slices = 4096
        self._off_r = rng.integers(0, cfg.texture_rows - h, size=n_slices)
        self._off_c = rng.integers(0, cfg.texture_cols - w, size=n_slices)
        self._clutter_seed = int(rng.integers(0, 2 ** 31))
        rows = np.arange(h, dtype=np.float32)[:, None]
        cols = np.arange(w, dtype=np.float32)[None, :]
        # gelatin/tissue boundary: a wavy row per column
        phase = rng.uniform(0, 2 * math.pi)
        b_row = (cfg.gel_depth_m / cfg.pixel_size_m
                 + cfg.boundary_wave_px * np.sin(2 * math.pi * cols / 230.0 + phase)
                 + 0.4 * cfg.boundary_wave_px * np.sin(2 * math.pi * cols / 71.0 + 2 * phase))
        tissue_mask = 1.0 / (1.0 + np.exp(-(rows - b_row) / 1.5))  # smooth step
        depth_m = rows * cfg.pixel_size_m
        atten = np.exp(-cfg.attenuation_net_per_m * depth_m)
        self._w_tissue = (cfg.tissue_echogenicity * tissue_mask * atten).astype(np.float32)
        self._w_gel = (cfg.gel_echogenicity * (1.0 - tissue_mask) * atten).astype(np.float32)
        self._r_split_lo = int(max(0, math.floor(b_row.min() - 12)))
        self._r_split_hi = int(min(h, math.ceil(b_row.max() + 12)))
        # bright specular boundaries (gel/tissue and a deeper fascia), slowly varying strength
        mod = 0.6 + 0.4 * np.sin(2 * math.pi * cols / 157.0 + 3 * phase) ** 2
        bnd = cfg.boundary_brightness * mod * np.exp(-0.5 * ((rows - b_row) / 1.8) ** 2)
        if cfg.fascia_depth_m > 0.0:
            f_row = (cfg.fascia_depth_m / cfg.pixel_size_m
                     + 4.0 * np.sin(2 * math.pi * cols / 310.0 + phase))
            bnd = bnd + 0.6 * cfg.boundary_brightness * mod * np.exp(
                -0.5 * ((rows - f_row) / 1.5) ** 2)
        self._boundary = (bnd * atten).astype(np.float32)
        noise = rng.standard_normal((2, h + 64, w + 64)).astype(np.float32)
        self._noise = (cfg.noise_level * np.hypot(noise[0], noise[1]) / math.sqrt(2.0)
                       ).astype(np.float32)
        self._scale = np.float32(20.0 / math.log(10.0) * 255.0 / cfg.dynamic_range_db)
        self._offset = np.float32(-(cfg.floor_db - cfg.display_gain_db) * 255.0
                                  / cfg.dynamic_range_db)
        self.gain = cfg.gain
        self._gain_changed = False
        # -- for render: the boundary echo times the gain (made again when the gain changes)
        self._boundary_gain = self._boundary
        self._boundary_gain_of = 1.0
        # Every envelope term is >= 0, so the envelope is >= the noise; when the noise is
        # above the log floor everywhere, the floor (np.maximum) changes nothing.
        self._floor = np.float32(1e-6)
        self._floor_needed = bool(self._noise.min() < self._floor)
        # Bands of rows rendered one after the other, each in one layer mix (gel only, both
        # layers at the boundary, tissue only): (first row, end row, tissue, gel, first and
        # end row in the band with a boundary echo that is not 0, the others need no sum).
        bnd_rows = np.flatnonzero(np.any(self._boundary != 0.0, axis=1))
        cuts = sorted({0, h, min(self._r_split_lo, h), min(max(self._r_split_hi, 0), h)})
        self._bands: list[tuple[int, int, bool, bool, int, int]] = []
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            for r0 in range(lo, hi, _BAND_ROWS):
                r1 = min(r0 + _BAND_ROWS, hi)
                rows_b = bnd_rows[(bnd_rows >= r0) & (bnd_rows < r1)]
                b0, b1 = (int(rows_b[0]), int(rows_b[-1]) + 1) if rows_b.size else (r0, r0)
                self._bands.append((r0, r1, r0 >= self._r_split_lo, r0 < self._r_split_hi,
                                    b0, b1))
        # scratch buffers of one band: the mixed analytic signal (interleaved re, im), the
        # second layer / the logarithm
        self._mix = np.empty((_BAND_ROWS, 2 * w), dtype=np.float32)
        self._mix_c = self._mix.view(np.complex64)
        self._scratch = np.empty((_BAND_ROWS, w), dtype=np.float32)
        #: envelope of the last rendered frame (float32, H x W), before log compression
        self.last_envelope: Optional[np.ndarray] = None

    # -- geometry -----------------------------------------------------------------------------
    def to_pixels(self, y_m: float, z_m: float) -> tuple[float, float]:
        """Tissue-frame (y, z) in the image plane (m) -> pixel (u, v)."""
        cfg = self.config
        return cfg.u0 + y_m / cfg.pixel_size_m, cfg.v0 + z_m / cfg.pixel_size_m

    def needle_truth(self, probe_x: float, needle_shape: Optional[np.ndarray]
                     ) -> Optional[tuple[float, float]]:
        """
        Needle centroid (u, v) in px at the probe plane, or None if it is not in the image.

        Parameters
        ----------
        probe_x : float
            x of the image plane (m).
        needle_shape : ndarray, shape (N, 2), or None
            (x depth, y) of the inserted needle in m, ascending x; the last row is the tip.

        """
        if needle_shape is None or len(needle_shape) == 0:
            return None
        shp = np.asarray(needle_shape, dtype=float)
        if shp.ndim != 2 or shp.shape[1] < 2:
            raise ValueError(f'needle_shape must have shape (N, 2), got {shp.shape}')
        tip_x = float(shp[-1, 0])
        if not 0.0 <= probe_x <= tip_x or tip_x <= 0.0:
            return None
        y = float(np.interp(probe_x, shp[:, 0], shp[:, 1]))
        z = self.config.z_drift_per_m * probe_x
        u, v = self.to_pixels(y, z)
        r = 0.5 * self.config.needle_diameter_m / self.config.pixel_size_m
        if not (r <= u <= self.config.width - 1 - r and r <= v <= self.config.height - 1 - r):
            return None
        return u, v

    # -- rendering ----------------------------------------------------------------------------
    def _slices(self, probe_x: float
                ) -> tuple[tuple[int, int, int, int], np.float32, np.float32, float]:
        """
        The two elevation slices around ``probe_x`` and their power-preserving weights.

        Returns the texture crop origins (row k, interleaved column k, row k + 1, interleaved
        column k + 1) of slices k and k + 1, their weights cos and sin (float32) and the
        fraction f of the way from slice k to k + 1.
        """
        cfg = self.config
        pos = max(probe_x, 0.0) / cfg.slice_thickness_m
        k = int(math.floor(pos))
        f = pos - k
        k0, k1 = k % len(self._off_r), (k + 1) % len(self._off_r)
        a, b = np.float32(math.cos(0.5 * math.pi * f)), np.float32(math.sin(0.5 * math.pi * f))
        crops = (int(self._off_r[k0]), 2 * int(self._off_c[k0]),
                 int(self._off_r[k1]), 2 * int(self._off_c[k1]))
        return crops, a, b, f

    def _layer_rows(self, tex: np.ndarray, weight: np.ndarray,
                    crops: tuple[int, int, int, int], r0: int, r1: int, a: np.float32,
                    b: np.float32, mix: bool, out: np.ndarray) -> None:
        """
        One layer's weighted speckle envelope of image rows r0..r1, written to ``out``.

        ``|a * c0 + b * c1| * weight`` for the crops c0, c1 of the complex texture ``tex`` at
        ``crops`` (``|c0| * weight`` when ``mix`` is False).  The mix runs on the interleaved
        float32 view (re, im, re, im, ...) of the texture with the same float32 products and
        sum as the complex64 expression, and the magnitude is numpy's complex absolute value:
        the result is bit-identical to ``np.abs(a * c0 + b * c1) * weight``.
        """
        n, w2 = r1 - r0, 2 * self.config.width
        flat = tex.view(np.float32)
        row0, col0, row1, col1 = crops
        crop0 = flat[row0 + r0:row0 + r1, col0:col0 + w2]
        if mix:
            x = self._mix[:n]
            np.multiply(crop0, a, out=x)
            # fma(x, 1, fl(b * c1)) = fl(x + fl(b * c1)), the sum numpy rounds
            cv2.addWeighted(x, 1.0, flat[row1 + r0:row1 + r1, col1:col1 + w2], float(b), 0.0,
                            dst=x)
            np.abs(self._mix_c[:n], out=out)
        else:
            np.abs(crop0.view(np.complex64), out=out)
        cv2.multiply(out, weight[r0:r1], dst=out)

    def _needle_patch(self, u: float, v: float
                      ) -> Optional[tuple[int, int, int, int, np.ndarray]]:
        """
        Needle echo and comet tail at centroid (u, v) px, to be added to the envelope.

        Returns (v_lo, v_hi, u_lo, u_hi, patch), the patch float32 of shape
        (v_hi - v_lo, u_hi - u_lo) for ``env[v_lo:v_hi, u_lo:u_hi]``, or None when the window
        is empty.
        """
        cfg = self.config
        r = 0.5 * cfg.needle_diameter_m / cfg.pixel_size_m
        tail = cfg.comet_length_m / cfg.pixel_size_m
        u_lo, u_hi = max(int(u - r - 6), 0), min(int(u + r + 7), cfg.width)
        v_lo, v_hi = max(int(v - r - 6), 0), min(int(v + r + tail + 6), cfg.height)
        if u_hi <= u_lo or v_hi <= v_lo:
            return None
        dv = np.arange(v_lo, v_hi, dtype=np.float32)[:, None] - np.float32(v)
        du = np.arange(u_lo, u_hi, dtype=np.float32)[None, :] - np.float32(u)
        # float32 throughout, in place where the expression allows (the same roundings)
        echo = du * du + dv * dv
        np.sqrt(echo, out=echo)
        echo -= r
        echo /= 1.2
        np.exp(echo, out=echo)
        echo += 1.0
        np.divide(1.0, echo, out=echo)  # the disc, edge blurred by about the PSF
        if not cfg.filled_disc:
            echo = self._wall_echo(du, dv, r, echo)
        echo *= cfg.needle_brightness
        echo *= 1.0 + np.float32(cfg.needle_top_boost) * np.minimum(np.maximum(-dv / r, -1.0),
                                                                     1.0)  # brighter top
        # comet tail: decaying reverberation bands below the needle, about its width; 0 (and
        # not computed) outside the rows 0 < below < tail
        below = dv - r
        rows = np.flatnonzero((below > 0) & (below < tail))
        if rows.size:
            below = below[rows[0]:rows[-1] + 1]
            period = cfg.comet_period_m / cfg.pixel_size_m
            width = r * (0.9 - 0.4 * np.minimum(np.maximum(below / max(tail, 1.0), 0.0), 1.0))
            comet = np.abs(du) - width
            comet /= 1.5
            np.exp(comet, out=comet)
            comet += 1.0
            np.divide(1.0, comet, out=comet)  # lateral profile
            comet *= cfg.comet_brightness * cfg.needle_brightness
            comet *= 0.55 + 0.45 * np.cos(2.0 * math.pi * below / period)  # bands
            comet *= np.exp(-np.maximum(below, 0.0) / max(0.35 * tail, 1.0))  # decay
            echo[rows[0]:rows[-1] + 1] += comet
        atten = math.exp(-cfg.attenuation_net_per_m * v * cfg.pixel_size_m)
        echo *= self.gain * atten
        return v_lo, v_hi, u_lo, u_hi, echo

    def _wall_echo(self, du: np.ndarray, dv: np.ndarray, r: float, disc: np.ndarray
                   ) -> np.ndarray:
        """
        A needle echo other than the filled disc: ``needle_fill`` x the disc plus the wall.

        The wall is a Gaussian ridge (sigma ``needle_wall_px``) on the circle of radius r,
        kept within ``needle_arc_deg`` / 2 of the top (a smooth 10-degree taper at the ends).
        """
        cfg = self.config
        d = np.sqrt(du * du + dv * dv)
        wall = np.exp(-0.5 * ((d - r) / cfg.needle_wall_px) ** 2)
        if cfg.needle_arc_deg < 360.0:
            ang = np.degrees(np.abs(np.arctan2(du, -dv)))  # 0 at the top, 180 at the bottom
            half = 0.5 * cfg.needle_arc_deg
            wall = wall * np.clip((half - ang) / 10.0 + 0.5, 0.0, 1.0)
        return (cfg.needle_fill * disc + wall).astype(np.float32)

    def _clutter_patches(self, probe_x: float) -> list[tuple[int, int, int, int, np.ndarray]]:
        """The clutter echoes of the elevation slice at ``probe_x``, as ``_needle_patch``."""
        cfg = self.config
        n = cfg.faults.clutter_count
        if n <= 0:
            return []
        k = int(math.floor(max(probe_x, 0.0) / (4.0 * cfg.slice_thickness_m)))
        rng = np.random.default_rng([self._clutter_seed, k])
        r = 0.5 * cfg.needle_diameter_m / cfg.pixel_size_m
        patches = []
        for _ in range(n):
            cu = rng.uniform(40, cfg.width - 40)
            cv = rng.uniform(self._r_split_hi + 20, cfg.height - 40)
            size = rng.uniform(0.4, 0.9) * r
            amp = cfg.faults.clutter_brightness * cfg.needle_brightness * rng.uniform(0.7, 1.3)
            u_lo, u_hi = int(cu - 3 * size), int(cu + 3 * size) + 1
            v_lo, v_hi = int(cv - 3 * size), int(cv + 3 * size) + 1
            dv = np.arange(v_lo, v_hi, dtype=np.float32)[:, None] - np.float32(cv)
            du = np.arange(u_lo, u_hi, dtype=np.float32)[None, :] - np.float32(cu)
            blob = amp * np.exp(-0.5 * (du * du / (size * size) + dv * dv / (0.5 * size) ** 2))
            patches.append((v_lo, v_hi, u_lo, u_hi, (self.gain * blob).astype(np.float32)))
        return patches

    def render(self, probe_x: float, needle_shape: Optional[np.ndarray],
               show_needle: bool = True) -> tuple[np.ndarray, Optional[tuple[float, float]]]:
        """
        Render one frame at probe position ``probe_x`` (m).

        The envelope is (speckle * gain + boundaries * gain + noise), plus the needle and the
        clutter echoes, then log-compressed; it is computed in bands of rows that stay in the
        cache, each band taken through every step before the next one.

        Parameters
        ----------
        probe_x : float
            x of the image plane in ``tissue`` (m).
        needle_shape : ndarray, shape (N, 2), or None
            True shape of the inserted needle, columns (x depth, y) in m, ascending x.
        show_needle : bool
            False renders the tissue only (the needle out of the image plane).

        Returns
        -------
        image : ndarray, uint8, shape (height, width)
        truth : (u, v) needle centroid in px, or None when no needle is in the frame

        """
        if not math.isfinite(probe_x):
            raise ValueError(f'render: probe_x must be finite, got {probe_x}')
        cfg = self.config
        h, w = cfg.height, cfg.width
        crops, a, b, f = self._slices(probe_x)
        mix = f > 1e-6
        gain = np.float32(self.gain)
        if self._boundary_gain_of != self.gain:
            self._boundary_gain = self._boundary * gain
            self._boundary_gain_of = self.gain
        dr, dc = self._rng.integers(0, 64, size=2)
        noise = self._noise[dr:dr + h, dc:dc + w]
        truth = self.needle_truth(probe_x, needle_shape) if show_needle else None
        patches = []
        if truth is not None:
            needle = self._needle_patch(truth[0], truth[1])
            if needle is not None:
                patches.append(needle)
        patches += self._clutter_patches(probe_x)
        env = np.empty((h, w), dtype=np.float32)
        img = np.empty((h, w), dtype=np.uint8)
        alpha, beta = float(self._scale), float(self._offset)
        for r0, r1, tissue, gel, b0, b1 in self._bands:
            band = env[r0:r1]
            if tissue:
                self._layer_rows(self._tex_tissue, self._w_tissue, crops, r0, r1, a, b, mix,
                                 band)
                if gel:
                    second = self._scratch[:r1 - r0]
                    self._layer_rows(self._tex_gel, self._w_gel, crops, r0, r1, a, b, mix,
                                     second)
                    np.add(band, second, out=band)
            elif gel:
                self._layer_rows(self._tex_gel, self._w_gel, crops, r0, r1, a, b, mix, band)
            else:
                band[:] = 0.0
            if gain != 1.0:  # (x * 1 = x)
                np.multiply(band, gain, out=band)
            if b1 > b0:
                np.add(env[b0:b1], self._boundary_gain[b0:b1], out=env[b0:b1])
            np.add(band, noise[r0:r1], out=band)
            for v_lo, v_hi, u_lo, u_hi, patch in patches:
                p0, p1 = max(v_lo, r0), min(v_hi, r1)
                if p0 < p1:
                    env[p0:p1, u_lo:u_hi] += patch[p0 - v_lo:p1 - v_lo]
            logged = self._scratch[:r1 - r0]
            if self._floor_needed:
                cv2.max(band, float(self._floor), dst=logged)
                cv2.log(logged, dst=logged)
            else:
                cv2.log(band, dst=logged)
            cv2.convertScaleAbs(logged, dst=img[r0:r1], alpha=alpha, beta=beta)
        self.last_envelope = env
        return img, truth

    def frame(self, t: float, probe_x: float, needle_shape: Optional[np.ndarray]) -> UsFrame:
        """
        Acquire the frame at time ``t`` (s) with the configured faults applied.

        Returns a UsFrame; its ``truth`` is None whenever the needle is not visible in it.
        """
        faults = self.config.faults
        flags: list[str] = []
        if (faults.gain_change_time_s >= 0.0 and t >= faults.gain_change_time_s
                and not self._gain_changed):
            self.gain *= faults.gain_change_factor
            self._gain_changed = True
        if self._gain_changed:
            flags.append('gain_changed')
        if faults.drop_prob > 0.0 and self._rng.random() < faults.drop_prob:
            return UsFrame(t, None, None, tuple(flags + ['dropped']))
        if faults.blank_prob > 0.0 and self._rng.random() < faults.blank_prob:
            blank = np.zeros((self.config.height, self.config.width), dtype=np.uint8)
            return UsFrame(t, blank, None, tuple(flags + ['blank']))
        if faults.saturated_prob > 0.0 and self._rng.random() < faults.saturated_prob:
            img, _ = self.render(probe_x, needle_shape)
            shift = 40.0 * 255.0 / self.config.dynamic_range_db
            img = cv2.convertScaleAbs(img, alpha=1.0, beta=shift)
            return UsFrame(t, img, None, tuple(flags + ['saturated']))
        hidden = any(a <= t <= b for a, b in faults.out_of_view)
        if hidden:
            flags.append('out_of_view')
        if faults.clutter_count > 0:
            flags.append('clutter')
        img, truth = self.render(probe_x, needle_shape, show_needle=not hidden)
        return UsFrame(t, img, truth, tuple(flags))

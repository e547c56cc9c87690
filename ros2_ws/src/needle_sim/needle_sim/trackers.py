"""
Two reference needle detectors for judging the simulated images (not the project's tracker).

``brightest_pixel`` is the naive baseline; ``template_match`` correlates a smoothed frame with a
disc the size of the needle cross-section (21 px for 1.27 mm at 0.063 mm/px) and refines the
peak to sub-pixel precision.  Both return (u, v) in px.
"""

import math

import cv2
import numpy as np


def brightest_pixel(image: np.ndarray) -> tuple[float, float]:
    """Return the (u, v) of the brightest pixel of a mono8 image (H, W)."""
    v, u = np.unravel_index(int(np.argmax(image)), image.shape)
    return float(u), float(v)


def disc_template(diameter_px: float) -> np.ndarray:
    """Zero-mean disc of ``diameter_px`` inside a ring of background, float32 (n, n)."""
    r = 0.5 * diameter_px
    n = int(math.ceil(2 * r + 8)) | 1
    c = n // 2
    yy, xx = np.mgrid[:n, :n] - c
    disc = (np.hypot(xx, yy) <= r).astype(np.float32)
    return disc - disc.mean()


def template_match(image: np.ndarray, diameter_px: float = 20.2) -> tuple[float, float]:
    """
    Locate the needle cross-section by correlation with a zero-mean disc template.

    Parameters
    ----------
    image : ndarray, uint8, shape (H, W)
        The frame.
    diameter_px : float
        Needle diameter (px).

    Returns
    -------
    (u, v) : the disc centre in px (sub-pixel, parabolic peak fit).

    """
    img = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 2.0)
    tpl = disc_template(diameter_px)
    score = cv2.matchTemplate(img, tpl, cv2.TM_CCORR)  # zero-mean disc: contrast, not NCC
    _, _, _, (pu, pv) = cv2.minMaxLoc(score)
    du = dv = 0.0
    if 0 < pu < score.shape[1] - 1:
        a, b, c = score[pv, pu - 1], score[pv, pu], score[pv, pu + 1]
        den = a - 2 * b + c
        du = 0.5 * (a - c) / den if den < 0 else 0.0
    if 0 < pv < score.shape[0] - 1:
        a, b, c = score[pv - 1, pu], score[pv, pu], score[pv + 1, pu]
        den = a - 2 * b + c
        dv = 0.5 * (a - c) / den if den < 0 else 0.0
    half = tpl.shape[0] // 2
    return float(pu + du + half), float(pv + dv + half)

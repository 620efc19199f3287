"""Colour-camera check and fit (``insitu info`` / ``insitu calibrate``): the fitted colour
intrinsics and the time per fit on RedKitchen for several frame counts and strides, against
the values the data's README states (about 525, 525, 314, 238), and the verdict on TUM fr1
(registered) in the same run. The peer for the time is reading the same frames alone.

Usage: ``python benchmarks/color_calibration.py``
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

import insitu  # noqa: F401  (thread budget before torch)
from insitu.capture import CaptureOptions, open_capture
from insitu.capture.calibration import check_color_registration

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
README_K = (525.0, 525.0, 314.0, 238.0)
TUM_K = (517.3, 516.5, 318.6, 255.3)


def _fit(path: Path, options: CaptureOptions, frames: int):
    reader = open_capture(path, options)
    n = len(reader)
    t0 = time.perf_counter()
    for k in sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, frames))}):
        reader.frame(k)
    read_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = check_color_registration(reader, frames=frames)
    return fit, time.perf_counter() - t0, read_s


def main() -> None:
    kitchen = DATA / "7scenes-redkitchen"
    print(f"README values for RedKitchen's colour camera: {README_K}")
    for stride, frames in ((1, 4), (1, 6), (1, 10), (3, 6), (7, 6)):
        fit, took, read_s = _fit(kitchen, CaptureOptions(stride=stride), frames)
        err = np.subtract(fit.fitted, README_K)
        print(
            f"RedKitchen stride {stride}, {frames:>2} frames: registered {fit.registered}, "
            f"fit {fit.fitted} (minus README {np.round(err, 1).tolist()}), edges "
            f"{fit.cost_given_px:.2f} -> {fit.cost_fit_px:.2f} px, {took:.2f} s "
            f"(reading the frames alone {read_s:.2f} s; {took / read_s:.1f}x), "
            f"load {os.getloadavg()[0]:.1f}"
        )
    fit, took, read_s = _fit(DATA / "tum-fr1-rpy", CaptureOptions(intrinsics=TUM_K), 6)
    print(
        f"TUM fr1/rpy, 6 frames: registered {fit.registered}, fit {fit.fitted}, edges "
        f"{fit.cost_given_px:.2f} -> {fit.cost_fit_px:.2f} px, shift {fit.shift_px:.1f} px, "
        f"{took:.2f} s (reading {read_s:.2f} s), load {os.getloadavg()[0]:.1f}"
    )


if __name__ == "__main__":
    main()

"""Write ``colmap_projections.json``: pixels computed by COLMAP itself (pycolmap's
``Camera.img_from_cam``) for every camera model jaxba implements, which
``tests/test_colmap.py`` compares jaxba's projections with. pycolmap is needed only to
regenerate the file (``pip install pycolmap``; written with pycolmap 4.2.1), never by jaxba or
its tests:

    python tests/data/make_colmap_projections.py
"""

import json
from pathlib import Path

import numpy as np
import pycolmap

from jaxba.colmap import CAMERA_MODELS

OUT = Path(__file__).with_name("colmap_projections.json")


def camera_points(rng, wide: bool) -> np.ndarray:
    """Points in the camera frame: the optical axis, near it, and a spread of directions up
    to 40° off the axis (75° for the fisheye models), at depths 0.5 to 20."""
    max_angle = np.deg2rad(75.0 if wide else 40.0)
    angle = np.concatenate([[0.0, 1e-7, 1e-3], rng.uniform(0.0, max_angle, 27)])
    azimuth = rng.uniform(-np.pi, np.pi, angle.size)
    depth = rng.uniform(0.5, 20.0, angle.size)
    direction = np.stack([np.sin(angle) * np.cos(azimuth), np.sin(angle) * np.sin(azimuth), np.cos(angle)], 1)
    return direction * depth[:, None]


def parameter_sets(rng, model: str, names) -> list:
    """Zero distortion, and distortion of a realistic size (FOV: a small and a usual ω)."""
    base = {"f": 512.3, "fx": 505.7, "fy": 498.1, "cx": 321.4, "cy": 238.9}
    intrinsics = np.array([base.get(n, 0.0) for n in names])
    extra = np.array([n not in base for n in names])
    sets = [intrinsics.copy()]
    if extra.any():
        distorted = intrinsics.copy()
        distorted[extra] = rng.uniform(-0.03, 0.03, extra.sum())
        sets.append(distorted)
    if model == "FOV":  # ω: 0 is the pinhole, 0.005 takes COLMAP's small-ω branch
        sets = [np.r_[intrinsics[:4], omega] for omega in (0.0, 0.005, 0.9)]
    return sets


def main():
    rng = np.random.default_rng(20261219)
    cases = []
    for model, (model_id, names) in CAMERA_MODELS.items():
        camera = pycolmap.Camera.create_from_model_name(1, model, 500.0, 640, 480)
        assert int(camera.model.value) == model_id and tuple(camera.params_info.split(", ")) == names, model
        points = camera_points(rng, wide="FISHEYE" in model or model == "FOV")
        for params in parameter_sets(rng, model, names):
            camera.params = params
            pixels = camera.img_from_cam(points)
            assert np.isfinite(pixels).all(), model
            cases.append({"model": model, "params": params.tolist(), "points": points.tolist(),
                          "pixels": pixels.tolist()})
    OUT.write_text(json.dumps({"generator": f"pycolmap {pycolmap.__version__} Camera.img_from_cam",
                               "cases": cases}, indent=1) + "\n")
    print(f"wrote {len(cases)} cases to {OUT}")


if __name__ == "__main__":
    main()

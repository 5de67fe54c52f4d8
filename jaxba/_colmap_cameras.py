"""COLMAP's camera models: their ids and parameter names in COLMAP's order, and the projection
of normalised camera coordinates ``(x, y) = (P_x/P_z, P_y/P_z)`` to pixels, as COLMAP's
``ImgFromCam`` computes it (``colmap/sensor/models.h``).

Every projection is pure jnp on scalars (vmapped by the caller) and has finite derivatives
everywhere COLMAP's has a value, including the image centre, where the fisheye models' ``θ/r``
is replaced by its Taylor series rather than COLMAP's branch to the undistorted point (the two
agree to rounding there; the series keeps the derivative of the distortion). Checked against
projections computed by COLMAP itself (pycolmap), stored in ``tests/data/colmap_projections.json``.
"""

import jax.numpy as jnp

# Below this ``r²`` the fisheye models use ``atan(r)/r = 1 - r²/3 + r⁴/5``: the error is
# below ``r⁶/7 ≈ 1e-25``, and no square root of zero enters the derivative.
_SMALL_R2 = 1e-8


def _atan_over_r(r2):
    """``atan(r)/r`` as a function of ``r²``, smooth at 0."""
    small = r2 < _SMALL_R2
    r = jnp.sqrt(jnp.where(small, 1.0, r2))
    return jnp.where(small, 1.0 - r2 / 3.0 + r2 * r2 / 5.0, jnp.arctan(r) / jnp.where(small, 1.0, r))


def _equidistant(x, y):
    """The fisheye models' angle coordinates ``θ·(x, y)/r`` (``θ = atan r``) and ``θ²``."""
    r2 = x * x + y * y
    g = _atan_over_r(r2)
    return x * g, y * g, r2 * g * g


def _radial_tangential(x, y, k1, k2, p1, p2):
    """OpenCV's distortion: radial ``1 + k1·r² + k2·r⁴`` and tangential ``p1, p2``."""
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + k2 * r2)
    return (x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx),
            y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy)


def _simple_pinhole(x, y, p):
    return p[0] * x + p[1], p[0] * y + p[2]


def _pinhole(x, y, p):
    return p[0] * x + p[2], p[1] * y + p[3]


def _simple_radial(x, y, p):
    radial = 1.0 + p[3] * (x * x + y * y)
    return p[0] * radial * x + p[1], p[0] * radial * y + p[2]


def _radial(x, y, p):
    r2 = x * x + y * y
    radial = 1.0 + r2 * (p[3] + p[4] * r2)
    return p[0] * radial * x + p[1], p[0] * radial * y + p[2]


def _opencv(x, y, p):
    xd, yd = _radial_tangential(x, y, p[4], p[5], p[6], p[7])
    return p[0] * xd + p[2], p[1] * yd + p[3]


def _opencv_fisheye(x, y, p):
    # θ_d = θ·(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸), along the direction of (x, y).
    u, v, t2 = _equidistant(x, y)
    s = 1.0 + t2 * (p[4] + t2 * (p[5] + t2 * (p[6] + t2 * p[7])))
    return p[0] * u * s + p[2], p[1] * v * s + p[3]


def _full_opencv(x, y, p):
    k1, k2, p1, p2, k3, k4, k5, k6 = (p[i] for i in range(4, 12))
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = ((1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
              / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))))
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    return p[0] * xd + p[2], p[1] * yd + p[3]


def _fov(x, y, p):
    # COLMAP's three branches, each with its own (Taylor) formula: ω ≈ 0, r ≈ 0, general.
    omega = p[4]
    r2 = x * x + y * y
    w2 = omega * omega
    eps = 1e-4
    small_omega = w2 < eps
    small_r = r2 < eps
    safe_omega = jnp.where(small_omega, 1.0, omega)
    tan_half = jnp.tan(safe_omega / 2.0)
    factor_small_omega = w2 * r2 / 3.0 - w2 / 12.0 + 1.0
    factor_small_r = -2.0 * tan_half * (4.0 * r2 * tan_half * tan_half - 3.0) / (3.0 * safe_omega)
    general = ~small_omega & ~small_r
    r = jnp.sqrt(jnp.where(general, r2, 1.0))
    factor_general = jnp.arctan(r * 2.0 * tan_half) / (r * safe_omega)
    factor = jnp.where(small_omega, factor_small_omega, jnp.where(small_r, factor_small_r, factor_general))
    return p[0] * x * factor + p[2], p[1] * y * factor + p[3]


def _simple_radial_fisheye(x, y, p):
    u, v, t2 = _equidistant(x, y)
    s = 1.0 + p[3] * t2
    return p[0] * u * s + p[1], p[0] * v * s + p[2]


def _radial_fisheye(x, y, p):
    u, v, t2 = _equidistant(x, y)
    s = 1.0 + t2 * (p[3] + p[4] * t2)
    return p[0] * u * s + p[1], p[0] * v * s + p[2]


def _thin_prism_fisheye(x, y, p):
    k1, k2, p1, p2, k3, k4, sx1, sy1 = (p[i] for i in range(4, 12))
    u, v, r2 = _equidistant(x, y)
    uu, vv, uv = u * u, v * v, u * v
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
    ud = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * uu) + sx1 * r2
    vd = v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * vv) + sy1 * r2
    return p[0] * ud + p[2], p[1] * vd + p[3]


def _rad_tan_thin_prism_fisheye(x, y, p):
    k = [p[i] for i in range(4, 10)]
    p0, p1 = p[10], p[11]
    s0, s1, s2, s3 = (p[i] for i in range(12, 16))
    u, v, t2 = _equidistant(x, y)
    radial = 1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * (k[3] + t2 * (k[4] + t2 * k[5])))))
    u, v = u * radial, v * radial
    uu, vv, uv = u * u, v * v, u * v
    r2 = uu + vv
    r4 = r2 * r2
    ud = u + 2.0 * p1 * uv + p0 * (r2 + 2.0 * uu) + s0 * r2 + s1 * r4
    vd = v + 2.0 * p0 * uv + p1 * (r2 + 2.0 * vv) + s2 * r2 + s3 * r4
    return p[0] * ud + p[2], p[1] * vd + p[3]


# name -> (COLMAP model id, parameter names in COLMAP order, projection of (x, y))
_MODELS = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy"), _simple_pinhole),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy"), _pinhole),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k"), _simple_radial),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2"), _radial),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), _opencv),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"), _opencv_fisheye),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), _full_opencv),
    "FOV": (7, ("fx", "fy", "cx", "cy", "omega"), _fov),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k"), _simple_radial_fisheye),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2"), _radial_fisheye),
    "THIN_PRISM_FISHEYE": (10, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1"),
                           _thin_prism_fisheye),
    "RAD_TAN_THIN_PRISM_FISHEYE": (11, ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1",
                                        "s0", "s1", "s2", "s3"), _rad_tan_thin_prism_fisheye),
}

# name -> (COLMAP model id, parameter names in COLMAP order)
COLMAP_CAMERA_MODELS = {name: (model_id, names) for name, (model_id, names, _) in _MODELS.items()}
COLMAP_MODEL_BY_ID = {model_id: name for name, (model_id, _) in COLMAP_CAMERA_MODELS.items()}
# COLMAP's newer models (4.x), which jaxba does not implement, named in error messages.
COLMAP_UNSUPPORTED_MODELS = {
    12: "SIMPLE_DIVISION",
    13: "DIVISION",
    14: "SIMPLE_FISHEYE",
    15: "FISHEYE",
    16: "EUCM",
    17: "EQUIRECTANGULAR",
}
COLMAP_SUPPORTED = ", ".join(COLMAP_CAMERA_MODELS)


def colmap_unsupported_hint(model: str) -> str:
    """What an error says after naming an unknown model: whether COLMAP has it."""
    return " (a COLMAP model jaxba does not implement)" if model in COLMAP_UNSUPPORTED_MODELS.values() else ""


def colmap_model_params(model: str) -> tuple:
    """The parameter names of a COLMAP camera model, in COLMAP order; `ValueError` for a
    model jaxba does not support."""
    if model not in COLMAP_CAMERA_MODELS:
        raise ValueError(f"unsupported camera model {model!r}{colmap_unsupported_hint(model)}; "
                         f"jaxba supports {COLMAP_SUPPORTED}.")
    return COLMAP_CAMERA_MODELS[model][1]


def colmap_distort_to_pixels(model: str, x, y, params):
    """Pixel coordinates ``(u, v)`` of normalised camera coordinates ``(x, y)`` under a COLMAP
    camera model with `params` in COLMAP order (jnp scalars; vmap for many)."""
    colmap_model_params(model)  # raises, naming the model
    return _MODELS[model][2](x, y, params)

"""Seeded synthetic scenes with known ground truth, for tests, notebooks and benchmarks."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array
from ._camera import PinholeIntrinsicsReprojection
from ._problem import BAParams, ParameterGroup, Problem
from .bal import BALData, _add_noise


@eqx.filter_jit
def _pinhole_pixels(residual, cameras, points, intrinsics):
    """The pixels of every observation (the residual against zero), compiled: op by op, a new
    scene size compiled each of the projection's operations apart (1.5 s)."""
    zeros = jnp.zeros((cameras.shape[0], 2), cameras.dtype)
    return jax.vmap(lambda c, p, o, k: residual(c, p, o, intrinsics=k))(cameras, points, zeros, intrinsics)


def pinhole_scene(seed=0, num_cameras=6, num_points=30, num_intrinsics=2, radial=False, obs_fraction=0.8,
                  pixel_noise=0.0, outlier_fraction=0.0):
    """Pinhole cameras (+z forward) around points near the origin, intrinsics shared by
    physical camera (camera i uses row ``i % num_intrinsics``).

    Returns a dict with ``camera_index``, ``point_index``, ``observations``, ``cameras``
    (aa, t), ``points``, ``intrinsics``, ``camera_intrinsics`` (the per-camera row) and
    ``outlier`` (per-observation flags).
    """
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.0, 1.0, (num_points, 3))
    cameras = np.zeros((num_cameras, 6))
    for i in range(num_cameras):
        angle = 2 * np.pi * i / num_cameras * 0.25 - 0.4
        center = np.array([6.0 * np.sin(angle), rng.normal(0, 0.3), -6.0 * np.cos(angle)])
        # Look at the origin: the camera z axis points from the centre to the origin.
        z = -center / np.linalg.norm(center)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world coordinates
        aa = _matrix_to_angle_axis(R)
        cameras[i, :3] = aa
        cameras[i, 3:6] = -R @ center
    dim = 6 if radial else 4
    intrinsics = np.zeros((num_intrinsics, dim))
    for j in range(num_intrinsics):
        f = 500.0 + 40.0 * j
        intrinsics[j, :4] = [f, f * 1.02, 320.0 + 5 * j, 240.0 - 3 * j]
        if radial:
            intrinsics[j, 4:] = [-0.05 + 0.01 * j, 0.01]
    camera_intrinsics = np.arange(num_cameras) % num_intrinsics
    cam_idx, pt_idx = random_views(rng, num_cameras, num_points, obs_fraction)
    obs = np.asarray(_pinhole_pixels(PinholeIntrinsicsReprojection(radial=radial), device_array(cameras[cam_idx]),
                                     device_array(points[pt_idx]), device_array(intrinsics[camera_intrinsics[cam_idx]])))
    obs = obs + pixel_noise * rng.standard_normal(obs.shape)
    outlier = rng.random(len(cam_idx)) < outlier_fraction
    obs[outlier] += rng.uniform(-80, 80, (int(outlier.sum()), 2))
    return dict(camera_index=cam_idx, point_index=pt_idx, observations=obs, cameras=cameras,
                points=points, intrinsics=intrinsics, camera_intrinsics=camera_intrinsics,
                outlier=outlier)


def random_views(rng, num_cameras, num_points, fraction):
    """Each camera sees each point with probability `fraction`, and every point is seen by at
    least two cameras. Returns ``(camera_index, point_index)`` sorted by point."""
    cam_idx, pt_idx = [], []
    for p in range(num_points):
        seen = rng.random(num_cameras) < fraction
        if seen.sum() < 2:
            seen[rng.choice(num_cameras, 2, replace=False)] = True
        for i in np.flatnonzero(seen):
            cam_idx.append(i)
            pt_idx.append(p)
    return np.array(cam_idx), np.array(pt_idx)


def _matrix_to_angle_axis(R):
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle))
    return angle * axis


def pinhole_problem(scene, fixed=None, camera_pairs=True, loss=None, weights=None):
    """``(problem, truth)`` for a `pinhole_scene`: intrinsics shared per physical camera."""
    problem = Problem.build(
        PinholeIntrinsicsReprojection(radial=scene["intrinsics"].shape[1] == 6),
        scene["camera_index"], scene["point_index"], scene["observations"],
        groups={"intrinsics": ParameterGroup(scene["camera_intrinsics"], per="camera")},
        fixed=fixed, camera_pairs=camera_pairs, loss=loss, weights=weights,
    )
    truth = BAParams(device_array(scene["cameras"]), device_array(scene["points"]),
                     {"intrinsics": device_array(scene["intrinsics"])})
    return problem, truth


def perturb(params, seed=1, pose_sigma=(0.01,) * 3 + (0.05,) * 3, point_sigma=0.05,
            intrinsics_sigma=(10.0, 10.0, 3.0, 3.0, 0.01, 0.001)):
    """Seeded Gaussian noise on poses (angle-axis, translation), points and intrinsics."""
    names = list(params.groups)
    *groups, cameras, points = _add_noise(
        np.random.default_rng(seed),
        *((params.groups[name], intrinsics_sigma[: params.groups[name].shape[1]]) for name in names),
        (params.cameras, pose_sigma),
        (params.points, point_sigma),
    )
    return BAParams(cameras, points, dict(zip(names, groups)))


def bal_scene(seed=0, num_cameras=50, num_points=10_000, min_views=4, max_views=10, pixel_noise=0.5,
              point_sigma=0.03, rotation_sigma=1e-2, translation_sigma=0.1, chunk=1_000_000):
    """A BAL-like problem (Snavely cameras) with known truth, generated in vectorised numpy.

    Cameras stand on a ring around the scene looking at its centre; every point is seen by
    ``min_views..max_views`` consecutive cameras of the ring (as in a video sequence); pixels
    get Gaussian noise of `pixel_noise`, and the initial values are the truth perturbed by
    `point_sigma` (relative to the scene radius), `rotation_sigma` (radians) and
    `translation_sigma`. Returns a `jaxba.bal.BALData` of the *initial* values and the true
    ``(cameras, points)`` as numpy arrays.
    """
    from ._camera import snavely_project

    rng = np.random.default_rng(seed)
    angle = 2 * np.pi * np.arange(num_cameras) / num_cameras
    centers = np.stack([10 * np.cos(angle), rng.normal(0, 0.5, num_cameras), 10 * np.sin(angle)], axis=1)
    # Snavely cameras look down -z: the camera z axis points from the scene centre to the camera.
    z = centers / np.linalg.norm(centers, axis=1, keepdims=True)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)  # rows are the camera axes in world coordinates
    angle_axis = np.stack([_matrix_to_angle_axis(r) for r in R])
    t = -np.einsum("nij,nj->ni", R, centers)
    cameras = np.concatenate(
        [angle_axis, t, rng.uniform(500, 1000, (num_cameras, 1)),
         rng.normal(0, 1e-2, (num_cameras, 1)), rng.normal(0, 1e-3, (num_cameras, 1))], axis=1)
    points = rng.uniform(-3, 3, (num_points, 3))
    views = rng.integers(min_views, max_views + 1, num_points)
    anchor = rng.integers(0, num_cameras, num_points)
    point_index = np.repeat(np.arange(num_points), views)
    offset = np.arange(point_index.size) - np.repeat(np.cumsum(views) - views, views)
    camera_index = (np.repeat(anchor - views // 2, views) + offset) % num_cameras
    project = jax.jit(jax.vmap(snavely_project))
    observations = np.concatenate([
        np.asarray(project(device_array(cameras[camera_index[s:s + chunk]]), device_array(points[point_index[s:s + chunk]])))
        for s in range(0, point_index.size, chunk)
    ])
    observations += pixel_noise * rng.standard_normal(observations.shape)
    start_cameras = cameras.copy()
    start_cameras[:, :3], start_cameras[:, 3:6], start_points = _add_noise(
        rng, (cameras[:, :3], rotation_sigma), (cameras[:, 3:6], translation_sigma), (points, point_sigma * 3))
    data = BALData(camera_index, point_index, observations, start_cameras, start_points)
    return data, (cameras, points)

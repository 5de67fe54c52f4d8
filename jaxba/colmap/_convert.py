"""A COLMAP model as a bundle-adjustment problem and back, and what is measured on a model
with COLMAP's projection: reprojection errors and camera centres. The projection is the
problem's residual, `ColmapReprojection`, and the poses go through `jaxba._geometry`, evaluated
on the host in float64 whatever JAX's x64 mode."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._host import device_array
from .._camera import ColmapReprojection, MixedColmapReprojection, RigColmapReprojection
from .._colmap_cameras import COLMAP_CAMERA_MODELS, colmap_model_params
from .._geometry import se3_inverse, unit_quaternion
from .._manifold import SE3Prefix
from .._problem import BAParams, Fix, ParameterGroup, Problem, float_dtype
from ._checks import check
from ._model import Reconstruction, image_pose_in_frame


@functools.lru_cache(maxsize=64)
def _jitted_rows(f):
    return jax.jit(jax.vmap(f))


def _on_rows(f, *arrays) -> np.ndarray:
    """``jax.vmap(f)`` over the rows of numpy `arrays`, in float64 (whatever JAX's x64 mode),
    compiled once per `f` (a module-level function or a residual, equal by value): op by op, a
    fisheye model's projection took seconds."""
    with jax.enable_x64(True):
        return np.asarray(_jitted_rows(f)(*(jnp.asarray(a, jnp.float64) for a in arrays)))


def _camera_centre(pose):
    return se3_inverse(pose)[4:]


def _pose_row(record) -> np.ndarray:
    """``(qw, qx, qy, qz, tx, ty, tz)`` of an image, frame or rig sensor, the quaternion
    normalised."""
    return np.concatenate([unit_quaternion(record.qvec), record.tvec])


def _poses(rec: Reconstruction, image_ids) -> np.ndarray:
    """``T_cam_world`` of the images `image_ids` (`_pose_row`): the camera rows of `to_problem`."""
    rows = [_pose_row(rec.images[i]) for i in image_ids]
    return np.stack(rows) if rows else np.zeros((0, 7))


def _pixels(rec: Reconstruction, image_ids, idxs) -> np.ndarray:
    """The keypoints ``images[image_ids[k]].xys[idxs[k]]``, one row per k."""
    return np.stack([rec.images[i].xys[k] for i, k in zip(image_ids.tolist(), idxs.tolist())])


def camera_centers(rec: Reconstruction) -> np.ndarray:
    """Camera centres ``c = -Rᵀ t`` in world coordinates, one per image in id order."""
    poses = _poses(rec, sorted(rec.images))
    return _on_rows(_camera_centre, poses)


def _observations(rec: Reconstruction, point_ids):
    """Per track element of the points `point_ids` (in that order, track order within):
    image id, keypoint index and the row of `point_ids`."""
    lengths = np.array([rec.points3D[pid].track_length for pid in point_ids], dtype=np.int64)
    if lengths.sum():
        image_ids = np.concatenate([rec.points3D[pid].image_ids for pid in point_ids])
        idxs = np.concatenate([rec.points3D[pid].point2D_idxs for pid in point_ids])
    else:
        image_ids = idxs = np.zeros(0, np.int64)
    rows = np.repeat(np.arange(len(point_ids)), lengths)
    return image_ids.astype(np.int64), idxs.astype(np.int64), rows


def reprojection_errors(rec: Reconstruction):
    """The reprojection error (pixels) of every observation, points in id order, tracks in
    order. Returns ``(point_ids (n,), image_ids (n,), point2D_idxs (n,), errors (n,))``."""
    check(rec)
    point_ids = sorted(rec.points3D)
    image_ids, idxs, rows = _observations(rec, point_ids)
    pid = np.asarray(point_ids, dtype=np.int64)[rows] if len(point_ids) else np.zeros(0, np.int64)
    errors = np.zeros(image_ids.shape[0])
    if not image_ids.size:
        return pid, image_ids, idxs, errors
    order = sorted(rec.images)
    image_row = {i: r for r, i in enumerate(order)}
    poses = _poses(rec, order)[[image_row[i] for i in image_ids.tolist()]]
    xyz = np.stack([rec.points3D[p].xyz for p in point_ids])[rows]
    observed = _pixels(rec, image_ids, idxs)
    camera_ids = np.array([rec.images[i].camera_id for i in image_ids.tolist()])
    for model in sorted({rec.cameras[c].model for c in np.unique(camera_ids).tolist()}):
        sel = np.array([rec.cameras[c].model == model for c in camera_ids.tolist()])
        params = np.stack([rec.cameras[c].params for c in camera_ids[sel].tolist()])
        r = _on_rows(ColmapReprojection(model), poses[sel], xyz[sel], observed[sel], params)
        errors[sel] = np.hypot(r[:, 0], r[:, 1])
    return pid, image_ids, idxs, errors


def mean_reprojection_errors(rec: Reconstruction) -> dict:
    """Each point's mean reprojection error in pixels (COLMAP's ERROR), ``{point3D_id: e}``.
    Points with an empty track get ``-1.0`` (COLMAP's "not computed")."""
    pid, _, _, errors = reprojection_errors(rec)
    ids, start, counts = np.unique(pid, return_index=True, return_counts=True)
    sums = np.add.reduceat(errors, start) if errors.size else np.zeros(0)
    means = {int(i): float(s / c) for i, s, c in zip(ids, sums, counts)}
    return {p: means.get(p, -1.0) for p in sorted(rec.points3D)}


@dataclasses.dataclass(eq=False)
class ProblemIndex:
    """How the rows of a `to_problem` problem map to COLMAP ids.

    - `image_ids[r]`: the COLMAP image of camera row ``r`` (sorted by id); in a rig problem,
      the images with observations, sorted.
    - `point_ids[r]`: the COLMAP point3D of point row ``r`` (sorted by id).
    - `camera_ids[r]`: the COLMAP camera of row ``r`` of the group ``"intrinsics"``.
    - `observations[k]`: ``(image_id, point2D_idx)`` of observation ``k``, in the order given
      to `Problem.build` (points by id, each track in order).
    - `model`: the camera model of all the cameras, or ``None`` where they differ.
    - `camera_models[r]`: the camera model of row ``r`` of the group ``"intrinsics"``.
    - `frame_ids[r]`: in a rig problem (see `to_problem`), the COLMAP frame of camera row ``r``
      (sorted by id), whose row is its ``rig_from_world``; ``None`` otherwise, when camera row
      ``r`` is image ``image_ids[r]``.
    - `sensors[r]`: in a rig problem, ``(rig_id, camera_id)`` of row ``r`` of the group
      ``"sensor_from_rig"``; ``None`` otherwise.
    """

    image_ids: np.ndarray
    point_ids: np.ndarray
    camera_ids: np.ndarray
    observations: np.ndarray
    model: str | None
    camera_models: tuple
    frame_ids: np.ndarray | None = None
    sensors: np.ndarray | None = None

    def __getitem__(self, key):
        return getattr(self, key)


def intrinsics_coordinates(model: str) -> dict:
    """The intrinsic parameters of a COLMAP camera model by kind, as COLMAP's
    ``BundleAdjustmentOptions`` refines them: ``{"focal_length": (...), "principal_point": (...),
    "extra_params": (...)}``, indices in COLMAP's parameter order (``PINHOLE``: ``(0, 1)``,
    ``(2, 3)``, ``()``)."""
    names = colmap_model_params(model)
    kind = lambda name: ("focal_length" if name in ("f", "fx", "fy") else
                         "principal_point" if name in ("cx", "cy") else "extra_params")
    return {k: tuple(i for i, name in enumerate(names) if kind(name) == k)
            for k in ("focal_length", "principal_point", "extra_params")}


def moves_images_together(rec: Reconstruction) -> bool:
    """Whether `rec` has a rig with a camera other than its reference sensor, which
    `to_problem` then solves with one pose per frame (a rig problem). A model without rigs, or
    with COLMAP's trivial ones (each camera its own rig, each image its own frame), has none."""
    return any(s.type == "CAMERA" for rig in rec.rigs.values() for s in rig.sensors) and bool(rec.frames)


def to_problem(rec: Reconstruction, *, refine_intrinsics: bool = True, refine_focal_length: bool = True,
               refine_principal_point: bool = True, refine_extra_params: bool = True,
               refine_sensor_from_rig: bool = True, camera_pairs="auto", dtype=None, loss=None):
    """A bundle-adjustment problem of a COLMAP model: ``(problem, params, index)``.

    One camera row per image, ``(qw, qx, qy, qz, tx, ty, tz)`` = ``T_cam_world`` on SE(3)
    (quaternions normalised); one point row per point3D; one row of the group ``"intrinsics"``
    per COLMAP camera that an image uses (its parameters in COLMAP order), shared by that
    camera's images; one observation per track element ``(image_id, point2D_idx)``, whose pixel
    is ``images[image_id].xys[point2D_idx]``. The cameras may have different models: the
    residual is then `MixedColmapReprojection`, each observation names its image's model, and
    the intrinsics rows are zero-padded to the widest model (the padding held fixed). With
    ``refine_intrinsics=False`` the intrinsics are held fixed; `refine_focal_length`,
    `refine_principal_point` and `refine_extra_params` hold those parameters of every camera
    (`intrinsics_coordinates`) when False, as COLMAP's ``BundleAdjustmentOptions`` do (whose
    defaults are True, False, True; jaxba refines all by default). `index` is a `ProblemIndex`.
    `dtype` as for `jaxba.bal.to_problem` (float64 by default; float32 with a warning when
    JAX's x64 mode is off). `loss`: a robust loss on the squared pixel error (plain least
    squares by default), as for `Problem.build`.

    **Rigs** (COLMAP 3.12+): where a rig holds a camera besides its reference sensor
    (`moves_images_together`), the problem is a rig problem: one camera row per frame that
    holds observed images, its ``rig_from_world``, and the group ``"sensor_from_rig"`` with one
    SE(3) row per ``(rig, camera)`` that took an observed image, shared by all that rig's
    frames, so that the images of one frame move together (residual `RigColmapReprojection`;
    the intrinsics are then indexed per observation). Images without observations are no
    rows: their poses follow their frames. The reference camera's row is the identity; one row
    is held per set of a rig's cameras that its frames link (`_gauge_rows`), since frame and
    sensor poses otherwise trade a rigid motion. With ``refine_sensor_from_rig=False`` every
    sensor pose is held. A camera whose ``sensor_from_rig`` COLMAP does not know (``HAS_POSE
    0``) and that took observed images is refused. A model with trivial rigs gives the problem
    of a model without rigs.
    """
    check(rec)
    image_ids = np.array(sorted(rec.images), dtype=np.int64)
    point_ids = np.array(sorted(rec.points3D), dtype=np.int64)
    if not image_ids.size or not point_ids.size:
        raise ValueError(f"the reconstruction has {image_ids.size} images and {point_ids.size} points3D; "
                         f"a problem needs at least one of each.")
    for pid in point_ids.tolist():
        if rec.points3D[pid].track_length == 0:
            raise ValueError(f"point3D {pid} has an empty track; an unobserved point cannot be adjusted.")
    obs_image, obs_idx, point_index = _observations(rec, point_ids.tolist())
    rig_problem = moves_images_together(rec)
    used = np.isin(image_ids, obs_image)
    if not used.all() and not rig_problem:
        i = int(image_ids[np.flatnonzero(~used)[0]])
        raise ValueError(f"image {i} ({rec.images[i].name}) observes no point3D; an image without "
                         f"observations cannot be adjusted.")
    # In a rig problem an image without observations (a camera facing the sky) is no row: its
    # pose follows its frame's and its sensor's.
    image_ids = image_ids[used]
    image_row = {int(i): r for r, i in enumerate(image_ids.tolist())}
    camera_index = np.array([image_row[i] for i in obs_image.tolist()], dtype=np.int64)
    camera_ids = np.array(sorted({rec.images[i].camera_id for i in image_ids.tolist()}), dtype=np.int64)
    camera_models = tuple(rec.cameras[cid].model for cid in camera_ids.tolist())
    models = tuple(sorted(set(camera_models), key=list(COLMAP_CAMERA_MODELS).index))
    pixels = _pixels(rec, obs_image, obs_idx)

    camera_row = {int(c): r for r, c in enumerate(camera_ids.tolist())}
    intrinsics_index = np.array([camera_row[rec.images[i].camera_id] for i in image_ids.tolist()], np.int64)
    dtype = float_dtype(dtype, "jaxba.colmap")
    poses = _poses(rec, image_ids.tolist())
    points = np.stack([rec.points3D[p].xyz for p in point_ids.tolist()])
    width = max(len(colmap_model_params(m)) for m in models)
    intrinsics = np.zeros((camera_ids.size, width))
    for row, cid in enumerate(camera_ids.tolist()):
        intrinsics[row, :rec.cameras[cid].params.size] = rec.cameras[cid].params
    if len(models) == 1:
        residual, observations = ColmapReprojection(models[0]), pixels.astype(dtype)
    else:
        model_of_intrinsics_row = np.array([models.index(m) for m in camera_models], np.int32)
        model_code = model_of_intrinsics_row[intrinsics_index[camera_index]]
        residual = MixedColmapReprojection(models)
        observations = {"pixel": pixels.astype(dtype), "model": model_code}

    fixed = _fixed_intrinsics(camera_models, width, refine_intrinsics, refine_focal_length,
                              refine_principal_point, refine_extra_params) or {}
    groups = {"intrinsics": ParameterGroup(intrinsics_index, per="camera")}
    group_rows = {"intrinsics": intrinsics}
    frame_ids = sensors = None
    if rig_problem:
        frame_of_image = {d: f.id for f in rec.frames.values() for d in f.image_ids}
        frame_ids, sensors, sensor_rows, sensor_index, held = _rig_layout(rec, image_ids, obs_image,
                                                                          frame_of_image)
        residual = RigColmapReprojection(residual)
        # The image's intrinsics row, per observation now that camera rows are frames.
        groups = {"intrinsics": ParameterGroup(intrinsics_index[camera_index], per="observation"),
                  "sensor_from_rig": ParameterGroup(sensor_index, manifold=SE3Prefix())}
        group_rows["sensor_from_rig"] = sensor_rows
        fixed["sensor_from_rig"] = True if not refine_sensor_from_rig else held
        frame_row = {int(f): r for r, f in enumerate(frame_ids.tolist())}
        camera_index = np.array([frame_row[frame_of_image[i]] for i in obs_image.tolist()], np.int64)
        poses = np.stack([_pose_row(rec.frames[f]) for f in frame_ids.tolist()])

    params = BAParams(
        cameras=device_array(poses, dtype),
        points=device_array(points, dtype),
        groups={name: device_array(rows, dtype) for name, rows in group_rows.items()},
    )
    problem = Problem.build(
        residual,
        camera_index,
        point_index,
        observations,
        num_cameras=int(poses.shape[0]),
        num_points=int(point_ids.size),
        camera_pairs=camera_pairs,
        params=params,
        groups=groups,
        fixed=fixed or None,
        loss=loss,
    )
    index = ProblemIndex(image_ids, point_ids, camera_ids, np.stack([obs_image, obs_idx], axis=1),
                         models[0] if len(models) == 1 else None, camera_models, frame_ids, sensors)
    return problem, params, index


def _rig_layout(rec: Reconstruction, image_ids, obs_image, frame_of_image):
    """The frames and sensors of a rig problem: ``(frame_ids, sensors, sensor_rows,
    sensor_index, held)``: the frames that hold the observed images `image_ids` (sorted by id),
    the ``(rig_id, camera_id)`` of each row of ``"sensor_from_rig"`` (sorted), those rows (the
    identity for a reference camera), each observation's row, and the rows held fixed."""
    frame_ids = np.array(sorted({frame_of_image[i] for i in image_ids.tolist()}), np.int64)
    sensor_of_image = {}
    for i in image_ids.tolist():
        rig = rec.rigs[rec.frames[frame_of_image[i]].rig_id]
        camera_id = rec.images[i].camera_id
        sensor = rig.sensor(("CAMERA", camera_id))
        if sensor is not None and not sensor.has_pose:
            raise ValueError(f"camera {camera_id} of rig {rig.id} took image {i} ({rec.images[i].name}), "
                             f"but the model holds no sensor_from_rig pose for it (HAS_POSE 0); "
                             f"calibrate the rig first (COLMAP's rig_configurator), or make that camera "
                             f"a rig of its own.")
        sensor_of_image[i] = (rig.id, camera_id)
    sensors = np.array(sorted(set(sensor_of_image.values())), np.int64).reshape(-1, 2)
    sensor_row = {tuple(k): r for r, k in enumerate(sensors.tolist())}
    identity = np.r_[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    rows = []
    for rig_id, camera_id in sensors.tolist():
        sensor = rec.rigs[rig_id].sensor(("CAMERA", camera_id))
        rows.append(identity if sensor is None else _pose_row(sensor))
    sensor_index = np.array([sensor_row[sensor_of_image[i]] for i in obs_image.tolist()], np.int64)
    return frame_ids, sensors, np.stack(rows), sensor_index, _gauge_rows(sensors, sensor_row, sensor_of_image,
                                                                          frame_of_image, rec)


def _gauge_rows(sensors, sensor_row, sensor_of_image, frame_of_image, rec) -> list:
    """The rows of ``"sensor_from_rig"`` to hold: one per set of a rig's cameras that its frames
    link (two cameras are linked when one frame holds images of both), its reference camera's
    row where the set has it, else its first: within such a set, frame poses and sensor poses
    trade one rigid motion that the images cannot see. COLMAP's rigs usually form one set per
    rig, with the reference camera in it."""
    parent = list(range(len(sensors)))

    def root(r):
        while parent[r] != r:
            parent[r] = parent[parent[r]]
            r = parent[r]
        return r

    rows_of_frame = {}
    for image_id, key in sensor_of_image.items():
        rows_of_frame.setdefault(frame_of_image[image_id], []).append(sensor_row[key])
    for rows in rows_of_frame.values():
        for r in rows[1:]:
            parent[root(r)] = root(rows[0])
    sets = {}
    for r in range(len(sensors)):
        sets.setdefault(root(r), []).append(r)
    held = []
    for members in sets.values():
        rig = rec.rigs[int(sensors[members[0], 0])]
        reference = [r for r in members if ("CAMERA", int(sensors[r, 1])) == rig.ref_sensor]
        held.append((reference or members)[0])
    return sorted(held)


def _fixed_intrinsics(camera_models, width, refine_intrinsics, refine_focal_length, refine_principal_point,
                      refine_extra_params):
    """`Problem.build`'s ``fixed`` for the intrinsics group: everything, some coordinates of
    every row (one model), a per-row mask (mixed models, whose padding is always held), or
    nothing."""
    if not refine_intrinsics:
        return {"intrinsics": True}
    refine = {"focal_length": refine_focal_length, "principal_point": refine_principal_point,
              "extra_params": refine_extra_params}
    held = np.zeros((len(camera_models), width), bool)
    for row, model in enumerate(camera_models):
        held[row, len(colmap_model_params(model)):] = True
        for kind, coordinates in intrinsics_coordinates(model).items():
            if not refine[kind]:
                held[row, list(coordinates)] = True
    if held.all():
        return {"intrinsics": True}
    if not held.any():
        return None
    if len(set(camera_models)) == 1:
        return {"intrinsics": Fix(coordinates=tuple(np.flatnonzero(held[0]).tolist()))}
    return {"intrinsics": held}


def from_params(rec: Reconstruction, index: ProblemIndex, params: BAParams) -> Reconstruction:
    """A new reconstruction with the poses (quaternions normalised), intrinsics and point
    positions of `params`, and each point's ERROR recomputed as its mean reprojection error;
    names, colours, keypoints and tracks are those of `rec`. In a rig problem the frames'
    poses and the rigs' sensor poses are updated and each image's pose is derived from them;
    otherwise, where the model has (trivial) rigs, each frame takes its image's pose."""
    cameras = np.asarray(params.cameras, dtype=np.float64)
    points = np.asarray(params.points, dtype=np.float64)
    if "intrinsics" not in params.groups:
        raise ValueError("params.groups has no 'intrinsics' (params of to_problem expected).")
    intrinsics = np.asarray(params.groups["intrinsics"], dtype=np.float64)
    n_par = max(len(colmap_model_params(m)) for m in index.camera_models)
    rig_problem = index.frame_ids is not None
    checked = [("cameras", cameras, ((index.frame_ids if rig_problem else index.image_ids).size, 7)),
               ("points", points, (index.point_ids.size, 3)),
               ("groups['intrinsics']", intrinsics, (index.camera_ids.size, n_par))]
    if rig_problem:
        if "sensor_from_rig" not in params.groups:
            raise ValueError("params.groups has no 'sensor_from_rig' (params of to_problem of a rig model expected).")
        sensor_rows = np.asarray(params.groups["sensor_from_rig"], dtype=np.float64)
        checked.append(("groups['sensor_from_rig']", sensor_rows, (index.sensors.shape[0], 7)))
    for what, array, shape in checked:
        if array.shape != shape:
            raise ValueError(f"params.{what} has shape {array.shape}, but the index expects {shape}.")
        if not np.isfinite(array).all():
            raise ValueError(f"params.{what} holds non-finite values.")
    named = [("image", index.image_ids, rec.images), ("point3D", index.point_ids, rec.points3D),
             ("camera", index.camera_ids, rec.cameras)]
    if rig_problem:
        named += [("frame", index.frame_ids, rec.frames), ("rig", index.sensors[:, 0], rec.rigs)]
    for what, ids, table in named:
        missing = [int(i) for i in ids.tolist() if int(i) not in table]
        if missing:
            raise ValueError(f"the index names {what} {missing[0]}, which is not in the reconstruction.")

    new_cameras = {cid: dataclasses.replace(c, params=c.params.copy()) for cid, c in rec.cameras.items()}
    for row, cid in enumerate(index.camera_ids.tolist()):
        model = index.camera_models[row]
        if new_cameras[cid].model != model:
            raise ValueError(f"camera {cid} has model {new_cameras[cid].model}, the index {model}.")
        new_cameras[cid].params = intrinsics[row, :len(colmap_model_params(model))].copy()
    new_images = {iid: dataclasses.replace(im, qvec=im.qvec.copy(), tvec=im.tvec.copy(), xys=im.xys.copy(),
                                           point3D_ids=im.point3D_ids.copy())
                  for iid, im in rec.images.items()}
    new_rigs = {rid: dataclasses.replace(rig, sensors=[dataclasses.replace(
        x, qvec=None if x.qvec is None else x.qvec.copy(), tvec=None if x.tvec is None else x.tvec.copy())
        for x in rig.sensors]) for rid, rig in rec.rigs.items()}
    new_frames = {fid: dataclasses.replace(fr, qvec=fr.qvec.copy(), tvec=fr.tvec.copy(), data_ids=list(fr.data_ids))
                  for fid, fr in rec.frames.items()}
    frame_of_image = {d: fid for fid, fr in rec.frames.items() for d in fr.image_ids}
    rows = index.frame_ids if rig_problem else index.image_ids
    for row, record_id in enumerate(rows.tolist()):
        q = unit_quaternion(cameras[row, :4])
        if not q.any():
            what = "frame" if rig_problem else "image"
            raise ValueError(f"params.cameras[{row}] ({what} {record_id}) has a zero quaternion.")
        if rig_problem:
            new_frames[record_id].qvec, new_frames[record_id].tvec = q, cameras[row, 4:7].copy()
            continue
        new_images[record_id].qvec = q
        new_images[record_id].tvec = cameras[row, 4:7].copy()
        if record_id in frame_of_image:  # a trivial rig: the image is its frame's reference
            frame = new_frames[frame_of_image[record_id]]
            frame.qvec, frame.tvec = q, cameras[row, 4:7].copy()
    if rig_problem:
        for row, (rig_id, camera_id) in enumerate(index.sensors.tolist()):
            sensor = new_rigs[rig_id].sensor(("CAMERA", camera_id))
            if sensor is not None:
                q = unit_quaternion(sensor_rows[row, :4])
                if not q.any():
                    raise ValueError(f"params.groups['sensor_from_rig'][{row}] (camera {camera_id} of "
                                     f"rig {rig_id}) has a zero quaternion.")
                sensor.qvec, sensor.tvec = q, sensor_rows[row, 4:7].copy()
        # Every image of a frame follows it, those without observations (no rows) included.
        for iid, image in new_images.items():
            frame = new_frames[frame_of_image[iid]]
            sensor = new_rigs[frame.rig_id].sensor(("CAMERA", image.camera_id))
            if sensor is None or sensor.has_pose:  # no known sensor pose: the image keeps its own
                pose = image_pose_in_frame(frame, sensor)
                image.qvec, image.tvec = pose[:4], pose[4:]
    new_points = {pid: dataclasses.replace(p, xyz=p.xyz.copy(), rgb=p.rgb.copy(), image_ids=p.image_ids.copy(),
                                           point2D_idxs=p.point2D_idxs.copy())
                  for pid, p in rec.points3D.items()}
    for row, pid in enumerate(index.point_ids.tolist()):
        new_points[pid].xyz = points[row].copy()
    out = Reconstruction(new_cameras, new_images, new_points, new_rigs, new_frames)
    for pid, error in mean_reprojection_errors(out).items():
        out.points3D[pid].error = error
    return out

"""COLMAP 3.12+ rigs and frames: reading and writing them (text and binary, against files
COLMAP wrote: tests/data/make_colmap_rigs.py), their checks, and rig problems, in which the
images of one frame move together."""

import copy
import dataclasses
import filecmp
import json
import re
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxba
from jaxba import colmap
from jaxba._cli import main
from jaxba._jacobian import linearize
from jaxba.colmap._model import compose_poses

DATA = Path(__file__).parent / "data" / "colmap_rigs"
RIGS, TRIVIAL = DATA / "rigs", DATA / "trivial"

solve = jax.jit(jaxba.solve, static_argnames="solver")


@pytest.fixture(scope="module")
def rigs():
    return colmap.read(RIGS / "bin")


def test_the_rig_model_holds_what_colmap_wrote(rigs):
    assert (len(rigs.rigs), len(rigs.frames), len(rigs.images), len(rigs.cameras)) == (3, 6, 12, 5)
    assert rigs.rigs[1].ref_sensor == ("CAMERA", 1) and [s.key for s in rigs.rigs[1].sensors] == [("CAMERA", 2)]
    imu_rig = rigs.rigs[7]
    assert imu_rig.ref_sensor == ("IMU", 3) and not imu_rig.sensors[0].has_pose
    assert rigs.frames[4].data_ids == [("CAMERA", 3, 7), ("CAMERA", 4, 8)] and rigs.frames[4].image_ids == [7, 8]
    assert "3 rigs, 6 frames" in repr(rigs)
    moved = dataclasses.replace(rigs, frames={**rigs.frames, 2: dataclasses.replace(rigs.frames[2], tvec=rigs.frames[2].tvec + 1e-9)},
                                rigs={**rigs.rigs, 7: colmap.Rig(7, ("IMU", 3), [colmap.RigSensor("CAMERA", 11, [1, 0, 0, 0], [0, 0, 0])])})
    assert colmap.differences(rigs, moved) == [
        "rig 7: sensor ('CAMERA', 11) pose None != [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
        f"frame 2: tvec {rigs.frames[2].tvec.tolist()} != {moved.frames[2].tvec.tolist()}"]
    assert len(colmap.differences(rigs, moved, pose_atol=1e-8)) == 1


@pytest.mark.parametrize("name", ["rigs", "trivial"])
def test_text_and_binary_round_trips_are_identical(name, tmp_path):
    text, binary = colmap.read(DATA / name / "txt"), colmap.read(DATA / name / "bin")
    assert colmap.differences(text, binary) == []
    colmap.write_binary(tmp_path / "bin", binary)
    for file in sorted((DATA / name / "bin").iterdir()):
        assert filecmp.cmp(file, tmp_path / "bin" / file.name, shallow=False), file.name
    colmap.write_text(tmp_path / "txt", text)
    assert sorted(p.name for p in (tmp_path / "txt").iterdir()) == sorted(p.name for p in (DATA / name / "txt").iterdir())
    again = colmap.read(tmp_path / "txt")
    assert again == text and colmap.differences(again, text) == []


def test_a_model_without_rigs_reads_and_writes_as_before(rigs, tmp_path):
    plain = colmap.Reconstruction(rigs.cameras, rigs.images, rigs.points3D)
    assert plain.rigs == {} and plain.frames == {}
    colmap.write_text(tmp_path, plain)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
    assert colmap.read(tmp_path).rigs == {}


def test_compose_poses_matches_jaxbas_se3_compose():
    rng = np.random.default_rng(3)
    a, b = (np.r_[q / np.linalg.norm(q), t] for q, t in ((rng.normal(size=4), rng.normal(size=3)) for _ in range(2)))
    from jaxba._geometry import se3_compose

    with jax.enable_x64(True):
        np.testing.assert_allclose(compose_poses(a, b), np.asarray(jax.jit(se3_compose)(a, b)), atol=1e-14)


def _copy(source, tmp_path):
    target = tmp_path / "model"
    shutil.copytree(source, target)
    return target


def _edit_line(path, line_no, edit):
    lines = path.read_text().splitlines(keepends=True)
    lines[line_no - 1] = edit(lines[line_no - 1])
    path.write_text("".join(lines))


# (file, line, edit of that line, what the error says); line 4 is the first record.
TEXT_CASES = [
    ("rigs.txt", 4, lambda s: s.replace("CAMERA 2", "LIDAR 2", 1), "SENSOR_TYPE of sensor 1 of rig 1 must be"),
    ("rigs.txt", 4, lambda s: s.replace("1 2 CAMERA", "1 3 CAMERA", 1), "ends before sensor 2 of rig 1"),
    ("rigs.txt", 4, lambda s: s.replace("CAMERA 2 1", "CAMERA 2 7", 1), "HAS_POSE of sensor 1 of rig 1 must be <= 1"),
    ("rigs.txt", 4, lambda s: s.rstrip("\n") + " 5\n", "values after the 2 sensors of rig 1"),
    ("rigs.txt", 4, lambda s: s.replace("CAMERA 2", "CAMERA 3", 1), "camera 3 is a sensor of rig 2 and of rig 1"),
    ("rigs.txt", 4, lambda s: s.replace("CAMERA 2", "CAMERA 1", 1), "names sensor CAMERA 1 twice"),
    ("frames.txt", 4, lambda s: s.replace("1 1 ", "1 9 ", 1), "frame 1 names rig 9, which is not in the rigs"),
    ("frames.txt", 4, lambda s: s.replace(" 2 CAMERA 1 1", " 3 CAMERA 1 1", 1), "NUM_DATA_IDS 3"),
    ("frames.txt", 4, lambda s: s.replace("CAMERA 2 2", "CAMERA 4 2", 1), "CAMERA 4, which is not a sensor of its rig 1"),
    ("frames.txt", 4, lambda s: s.replace("CAMERA 1 1 ", "CAMERA 1 3 ", 1), "image 3 is in frame 2 and in frame 1"),
    ("frames.txt", 4, lambda s: s.replace("CAMERA 2 2", "CAMERA 2 3", 1), "image 3 as taken by camera 2, but the image's camera is 1"),
    ("frames.txt", 4, lambda s: s.replace(" 2 CAMERA 1 1 CAMERA 2 2", " 1 CAMERA 1 1", 1), "image 2 (camera000002"),
]


@pytest.mark.parametrize("case", TEXT_CASES, ids=[c[3][:40] for c in TEXT_CASES])
def test_malformed_rigs_and_frames_name_file_and_line(case, tmp_path):
    name, line_no, edit, message = case
    model = _copy(RIGS / "txt", tmp_path)
    _edit_line(model / name, line_no, edit)
    with pytest.raises(ValueError, match=r"(rigs|frames|images)\.txt:\d+: .*" + re.escape(message)):
        colmap.read(model)


def test_an_image_pose_that_is_not_its_frames_composed_is_refused(tmp_path):
    model = _copy(RIGS / "txt", tmp_path)
    # Image 2 (camera 2 of rig 1, frame 1) is on line 7 of images.txt; move it by 1e-3.
    _edit_line(model / "images.txt", 7, lambda s: " ".join(
        [*s.split()[:5], repr(float(s.split()[5]) + 1e-3), *s.split()[6:]]) + "\n")
    with pytest.raises(ValueError, match=r"images\.txt:7: the pose of image 2 is not its frame 1's"):
        colmap.read(model)


def test_rigs_without_frames_and_malformed_binary_are_refused(tmp_path):
    model = _copy(RIGS / "bin", tmp_path)
    data = (model / "rigs.bin").read_bytes()
    (model / "rigs.bin").write_bytes(data[:-5])
    with pytest.raises(ValueError, match=r"rigs\.bin at byte \d+: the file is truncated"):
        colmap.read(model)
    # Sensor type 5 at the reference sensor of the first rig (byte 16).
    (model / "rigs.bin").write_bytes(data[:16] + (5).to_bytes(4, "little") + data[20:])
    with pytest.raises(ValueError, match=r"rigs\.bin at byte 16: the reference sensor of rig 1 has sensor type 5"):
        colmap.read(model)
    (model / "frames.bin").unlink()
    (model / "rigs.bin").write_bytes(data)
    with pytest.raises(FileNotFoundError, match=r"frames\.bin: no such file, but rigs\.bin is there"):
        colmap.read(model)


def test_a_model_without_rigs_is_not_written_over_another_models_rigs(rigs, tmp_path):
    colmap.write_binary(tmp_path, rigs)
    plain = colmap.Reconstruction(rigs.cameras, rigs.images, rigs.points3D)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(FileExistsError, match=r"rigs\.bin: already exists, and this model has no rigs"):
        colmap.write_binary(tmp_path, plain)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    colmap.write_binary(tmp_path, plain, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    assert colmap.read(tmp_path) == plain


def test_trivial_rigs_give_the_problem_of_a_model_without_rigs():
    trivial = colmap.read(TRIVIAL / "bin")
    assert not colmap.moves_images_together(trivial)
    plain = colmap.Reconstruction(trivial.cameras, trivial.images, trivial.points3D)
    (_, params, index), (_, plain_params, _) = colmap.to_problem(trivial), colmap.to_problem(plain)
    assert index.frame_ids is None and set(params.groups) == {"intrinsics"}
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(plain_params)):
        np.testing.assert_array_equal(a, b)
    moved = dataclasses.replace(params, cameras=params.cameras.at[:, 4].add(0.25))
    out = colmap.from_params(trivial, index, moved)
    colmap.check(out)  # each frame took its image's new pose
    for frame in out.frames.values():
        (image_id,) = frame.image_ids
        np.testing.assert_array_equal(np.r_[frame.qvec, frame.tvec], np.r_[out.images[image_id].qvec, out.images[image_id].tvec])


def _perturbed(rigs, seed=0):
    """The rig model with its frames, its non-reference sensor poses and its points moved."""
    _, params, index = colmap.to_problem(rigs)
    rng = np.random.default_rng(seed)
    cameras = np.array(params.cameras)
    cameras[:, :4] += rng.normal(0, 0.01, (cameras.shape[0], 4))
    cameras[:, 4:] += rng.normal(0, 0.05, (cameras.shape[0], 3))
    sensors = np.array(params.groups["sensor_from_rig"])
    sensors[[1, 3], 4:] += rng.normal(0, 0.01, (2, 3))
    moved = jaxba.BAParams(cameras=cameras, points=np.asarray(params.points) + rng.normal(0, 0.05, params.points.shape),
                           groups={**params.groups, "sensor_from_rig": sensors})
    return colmap.from_params(rigs, index, moved)


def test_a_rig_problem_moves_the_images_of_a_frame_together(rigs):
    start = _perturbed(rigs)
    colmap.check(start)
    problem, params, index = colmap.to_problem(start)
    assert index.frame_ids.tolist() == [1, 2, 3, 4, 5, 6] and index.sensors.tolist() == [[1, 1], [1, 2], [2, 3], [2, 4]]
    assert params.cameras.shape == (6, 7) and params.groups["sensor_from_rig"].shape == (4, 7)
    assert isinstance(problem.residual, colmap.RigColmapReprojection)
    solution = solve(problem, params, solver=jaxba.LevenbergMarquardt(max_iterations=30))
    assert float(solution.initial_cost) > 1e4 and float(solution.final_cost) < 1e-8
    sensors = np.asarray(solution.value.groups["sensor_from_rig"])
    # The reference cameras' rows stay the identity; the others were refined back.
    np.testing.assert_array_equal(sensors[[0, 2]], np.asarray(params.groups["sensor_from_rig"])[[0, 2]])
    for row in (1, 3):
        truth = rigs.rigs[int(index.sensors[row, 0])].sensor(("CAMERA", int(index.sensors[row, 1])))
        np.testing.assert_allclose(sensors[row, 4:], truth.tvec, atol=1e-3)
    out = colmap.from_params(start, index, solution.value)
    colmap.check(out)  # every image pose is its frame's composed with its sensor's
    _, _, _, errors = colmap.reprojection_errors(out)
    assert errors.max() < 1e-5
    # Rigidly: the pose of camera 2 relative to camera 1 is one and the same in all frames of rig 1.
    relative = []
    for frame in (out.frames[f] for f in (1, 2, 3)):
        first, second = (out.images[i] for i in frame.image_ids)
        inverse_first = np.r_[first.qvec * [1, -1, -1, -1], 0, 0, 0]
        inverse_first[4:] = -compose_poses(inverse_first, np.r_[1, 0, 0, 0, first.tvec])[4:]
        relative.append(compose_poses(np.r_[second.qvec, second.tvec], inverse_first))
    np.testing.assert_allclose(relative[1], relative[0], atol=1e-12)
    np.testing.assert_allclose(relative[2], relative[0], atol=1e-12)
    np.testing.assert_allclose(relative[0][4:], out.rigs[1].sensors[0].tvec, atol=1e-12)


def test_sensor_poses_held_on_request_and_unknown_ones_refused(rigs):
    # By default each rig's reference camera (rows 0 and 2) is held; on request all of them.
    for refine, held in ((True, [1, 0, 1, 0]), (False, [1, 1, 1, 1])):
        problem, _, _ = colmap.to_problem(rigs, refine_sensor_from_rig=refine)
        mask = problem.fixed["sensor_from_rig"].resolve(4, 6, np.float64, xp=np)
        np.testing.assert_array_equal(mask, np.repeat(np.array(held, float)[:, None], 6, axis=1))
    unknown = dataclasses.replace(rigs, rigs={**rigs.rigs, 1: dataclasses.replace(
        rigs.rigs[1], sensors=[colmap.RigSensor("CAMERA", 2)])})
    colmap.check(unknown)  # COLMAP may not know a sensor's pose ...
    with pytest.raises(ValueError, match=r"camera 2 of rig 1 took image 2 .* no sensor_from_rig pose for it \(HAS_POSE 0\)"):
        colmap.to_problem(unknown)  # ... but then its images cannot be adjusted with the rig


def test_cli_solves_a_rig_model_and_writes_its_rigs_and_frames(tmp_path, capsys):
    model = tmp_path / "rigs"
    colmap.write_text(model, _perturbed(colmap.read(RIGS / "txt"), seed=1))
    assert main(["solve", "--no-compilation-cache", str(model), "--json", "--quiet", "--output", str(tmp_path / "out")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["images"], summary["frames"], summary["rigs"]) == (12, 6, 2)
    assert summary["final_cost"] < 1e-8 * summary["initial_cost"]
    assert len(summary["per_image_reprojection_error_px"]) == 12
    written = Path(summary["output_model"])
    assert sorted(p.name for p in written.iterdir()) == ["cameras.txt", "frames.txt", "images.txt", "points3D.txt", "rigs.txt"]
    refined = colmap.read(written)
    assert set(refined.frames) == set(range(1, 7)) and refined.rigs[7].sensors[0].has_pose is False
    # A calibrated rig: --fix-sensor-from-rig keeps every sensor pose as it was.
    assert main(["solve", "--no-compilation-cache", str(model), "--json", "--quiet", "--max-iterations", "3",
                 "--fix-sensor-from-rig", "--output", str(tmp_path / "held")]) == 0
    held = colmap.read(json.loads(capsys.readouterr().out)["output_model"])
    start = colmap.read(model)
    for rig_id, rig in held.rigs.items():
        for sensor, before in zip(rig.sensors, start.rigs[rig_id].sensors):
            assert (sensor.qvec is None and before.qvec is None) or (
                np.array_equal(sensor.qvec, before.qvec) and np.array_equal(sensor.tvec, before.tvec))
    assert main(["solve", "data/problem-49-7776-pre.txt.bz2", "--fix-sensor-from-rig"]) == 2
    assert "--fix-sensor-from-rig: COLMAP models only" in capsys.readouterr().err


def _with_rig(rec, rig, frames=None):
    return dataclasses.replace(rec, rigs={**rec.rigs, rig.id: rig}, frames=rec.frames if frames is None else frames)


def test_one_sensor_row_is_held_per_set_of_cameras_that_frames_link(rigs):
    # Rig 2 referenced by an IMU: its cameras 3 and 4 share frames, so only camera 3's row (the
    # first) is held. Rig 1 split into frames of one image each: cameras 1 and 2 are not linked,
    # so both rows are held (camera 2's pose in the rig cannot be observed).
    identity = ([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    imu_rig = colmap.Rig(2, ("IMU", 9), [colmap.RigSensor("CAMERA", 3, *identity), rigs.rigs[2].sensors[0]])
    frames = dict(rigs.frames)
    for fid in (1, 2, 3):
        first, second = frames[fid].data_ids
        frames[fid] = dataclasses.replace(frames[fid], data_ids=[first])
        frames[10 + fid] = dataclasses.replace(frames[fid], id=10 + fid, data_ids=[second])
    model = _with_rig(rigs, imu_rig, frames)
    colmap.check(model)
    problem, params, index = colmap.to_problem(model)
    assert index.frame_ids.tolist() == [1, 2, 3, 4, 5, 6, 11, 12, 13]
    mask = problem.fixed["sensor_from_rig"].resolve(4, 6, np.float64, xp=np)[:, 0]
    assert index.sensors.tolist() == [[1, 1], [1, 2], [2, 3], [2, 4]] and mask.tolist() == [1, 1, 1, 0]
    np.testing.assert_array_equal(params.groups["sensor_from_rig"][2], [1, 0, 0, 0, 0, 0, 0])


def test_an_image_without_observations_follows_its_frame(rigs):
    # Image 2 (camera 2, frame 1) loses its observations: no row, but its pose follows frame 1.
    points = {}
    for pid, p in rigs.points3D.items():
        keep = p.image_ids != 2
        points[pid] = dataclasses.replace(p, image_ids=p.image_ids[keep], point2D_idxs=p.point2D_idxs[keep])
    images = {**rigs.images, 2: dataclasses.replace(rigs.images[2], point3D_ids=np.full_like(rigs.images[2].point3D_ids, -1))}
    model = dataclasses.replace(rigs, images=images, points3D=points)
    before = copy.deepcopy(model)
    problem, params, index = colmap.to_problem(model)
    assert 2 not in index.image_ids and index.frame_ids.tolist() == [1, 2, 3, 4, 5, 6]
    moved = dataclasses.replace(params, cameras=params.cameras.at[0, 4].add(0.5))
    out = colmap.from_params(model, index, moved)
    colmap.check(out)  # image 2 moved with frame 1
    assert out.images[2].tvec[0] != model.images[2].tvec[0]
    assert colmap.differences(model, before) == []  # from_params left its input alone
    plain = colmap.Reconstruction(model.cameras, model.images, model.points3D)
    with pytest.raises(ValueError, match=r"image 2 \(camera000002_frame000000.png\) observes no point3D"):
        colmap.to_problem(plain)  # without rigs, nothing would hold that image


def test_mixed_camera_models_in_a_rig_solve(rigs):
    # Camera 4 (rig 2's second) becomes a PINHOLE camera: a rig problem with two models.
    cameras = {**rigs.cameras, 4: colmap.Camera(4, "PINHOLE", 1024, 768, [1280.0, 1280.0, 512.0, 384.0])}
    model = dataclasses.replace(_perturbed(rigs, seed=2), cameras=cameras)
    problem, params, index = colmap.to_problem(model)
    assert isinstance(problem.residual.image_residual, colmap.MixedColmapReprojection)
    assert index.model is None and index.camera_models == ("SIMPLE_RADIAL",) * 3 + ("PINHOLE",)
    solution = solve(problem, params, solver=jaxba.LevenbergMarquardt(max_iterations=20))
    # Down to what PINHOLE cannot fit of camera 4's distortion (k = 0.05): 0.45 of 1.6e5.
    assert float(solution.initial_cost) > 1e4 and float(solution.final_cost) < 1.0
    out = colmap.from_params(model, index, solution.value)
    colmap.check(out)
    assert out.cameras[4].model == "PINHOLE" and out.cameras[4].params.size == 4


def test_header_counts_and_truncated_frames_are_refused(tmp_path):
    model = _copy(RIGS / "txt", tmp_path)
    _edit_line(model / "rigs.txt", 3, lambda s: s.replace("3", "4"))
    with pytest.raises(ValueError, match=r"rigs\.txt:3: the header says 4 rigs but the file holds 3"):
        colmap.read(model)
    binary = _copy(RIGS / "bin", tmp_path / "b")
    data = (binary / "frames.bin").read_bytes()
    (binary / "frames.bin").write_bytes(data[:100])
    with pytest.raises(ValueError, match=r"frames\.bin at byte \d+: the file is truncated"):
        colmap.read(binary)
    (binary / "frames.bin").write_bytes(data + b"\0")
    with pytest.raises(ValueError, match=r"frames\.bin at byte 608: 1 trailing bytes after the last frame"):
        colmap.read(binary)


class _RigReverseMode(colmap.RigColmapReprojection):
    """Linearized by ``jax.jacrev`` of the residual, not the closed form."""
    value_and_jacobians = None


class _OtherImageResidual(colmap.ColmapReprojection):
    """An image residual that is not jaxba's own class: the rig's closed form must not apply."""


class _RigOwnCall(colmap.RigColmapReprojection):
    """Computes another residual than the class whose closed form it inherits."""

    def __call__(self, camera, point, observation, intrinsics, sensor_from_rig):
        return 2.0 * super().__call__(camera, point, observation, intrinsics, sensor_from_rig)


_linearize = jax.jit(linearize)


@pytest.mark.parametrize("models", ["one", "two"])
def test_rig_closed_form_linearization_equals_jacrev(rigs, models):
    """The rig's closed form (both poses retracted on SE(3), the sensors' quaternions off unit
    norm, the reference sensors held, a robust loss; one COLMAP model or two) gives the
    linearization of ``jax.jacrev``, and is the one chosen; not for an image residual of
    another class."""
    from jaxba._jacobian import _closed_form_applies, closed_form_jacobians
    model = _perturbed(rigs, seed=3)
    if models == "two":
        model = dataclasses.replace(model, cameras={
            **model.cameras, 4: colmap.Camera(4, "PINHOLE", 1024, 768, [1280.0, 1280.0, 512.0, 384.0])})
    problem, params, _ = colmap.to_problem(model, loss=jaxba.CauchyLoss(1.0))
    # Quaternions off unit norm, different for the frames and the sensors: the retraction's ρ
    # then moves t by ((1 - s) I + s R) ρ, with each pose's own s = |q|².
    sensors = np.asarray(params.groups["sensor_from_rig"]).copy()
    sensors[:, :4] *= 1.1
    frames = np.asarray(params.cameras).copy()
    frames[:, :4] *= 0.9
    params = dataclasses.replace(params, cameras=frames, groups={**params.groups, "sensor_from_rig": sensors})
    assert _closed_form_applies(problem, problem.structure) and closed_form_jacobians(problem.residual) is not None
    reverse = dataclasses.replace(problem, residual=_RigReverseMode(problem.residual.image_residual))
    assert closed_form_jacobians(reverse.residual) is None
    lin, lin_reverse = _linearize(problem, params), _linearize(reverse, params)
    for got, want in zip(jax.tree_util.tree_leaves(lin), jax.tree_util.tree_leaves(lin_reverse)):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(np.asarray(want)).max()))
    names = [b.name for b in problem.structure.group_blocks]
    J_sensor = np.asarray(lin.jacobian.reduced[1 + names.index("sensor_from_rig")])
    sensor_rows = params.groups["sensor_from_rig"].shape[0]
    held_rows = problem.fixed["sensor_from_rig"].resolve(sensor_rows, 6, np.float64, xp=np)[:, 0] == 1
    held = held_rows[np.asarray(problem.group_index["sensor_from_rig"])]
    assert held_rows.sum() == 2 and np.all(J_sensor[held] == 0) and np.abs(J_sensor[~held]).max() > 0
    if models == "one":
        # Not for an image residual of another class, nor for sensor poses updated otherwise.
        other = dataclasses.replace(problem, residual=colmap.RigColmapReprojection(
            _OtherImageResidual(problem.residual.image_residual.model)))
        assert not _closed_form_applies(other, other.structure)
        added = dataclasses.replace(problem, group_manifolds={**problem.group_manifolds,
                                                              "sensor_from_rig": jaxba.Euclidean()})
        assert not _closed_form_applies(added, added.structure)
        assert closed_form_jacobians(_RigOwnCall(problem.residual.image_residual)) is None

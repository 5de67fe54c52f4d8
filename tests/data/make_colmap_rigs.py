"""Write ``colmap_rigs/``: small COLMAP 3.12+ sparse models with rigs and frames, written by
COLMAP itself (pycolmap's synthetic dataset and ``Reconstruction.write_text`` /
``write_binary``), which ``tests/test_colmap_rigs.py`` reads, round-trips and solves.
pycolmap is needed only to regenerate them (``pip install pycolmap``; written with pycolmap
4.2.1), never by jaxba or its tests:

    python tests/data/make_colmap_rigs.py

- ``rigs``: two rigs of two SIMPLE_RADIAL cameras each, three frames per rig, and a third rig
  whose reference sensor is an IMU and whose one camera (PINHOLE, id 11) has no known
  sensor-from-rig pose (COLMAP's ``HAS_POSE 0``) and took no image.
- ``trivial``: three rigs of one camera each, two frames per rig: what COLMAP writes for a
  model without rigs (each camera its own rig, each image its own frame).
"""

import shutil
from pathlib import Path

import pycolmap

OUT = Path(__file__).with_name("colmap_rigs")


def synthetic(num_rigs, cameras_per_rig, frames_per_rig, seed):
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=num_rigs, num_cameras_per_rig=cameras_per_rig, num_frames_per_rig=frames_per_rig,
        num_points3D=40)
    options.camera_model_id = pycolmap.CameraModelId.SIMPLE_RADIAL
    return pycolmap.synthesize_dataset(options)


def with_an_imu_rig(rec):
    """Add camera 11 and rig 7: an IMU (sensor 3) as reference, camera 11 with no pose."""
    camera = pycolmap.Camera.create_from_model_name(11, "PINHOLE", 400.0, 320, 240)
    rec.add_camera(camera)
    rig = pycolmap.Rig(rig_id=7)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.IMU, 3))
    rig.add_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 11), None)
    rec.add_rig(rig)
    return rec


def main():
    if OUT.exists():
        shutil.rmtree(OUT)
    models = {"rigs": with_an_imu_rig(synthetic(2, 2, 3, 1)), "trivial": synthetic(3, 1, 2, 2)}
    for name, rec in models.items():
        for fmt in ("txt", "bin"):
            directory = OUT / name / fmt
            directory.mkdir(parents=True)
            (rec.write_text if fmt == "txt" else rec.write_binary)(str(directory))
        print(name, rec.summary())


if __name__ == "__main__":
    main()

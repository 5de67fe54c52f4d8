"""Inputs that were read, written or solved without a word, each now refused with what is wrong
and where: BALData of the wrong shapes, numbers Python reads but no format writes, PLY files
that do not hold what their header says, quaternions whose norm overflows, writers that wrote
files their readers refuse, a g2o graph whose default gauge leaves a part free, and command-line
values that meant nothing. Host-side code only: nothing here compiles a solver."""

import os

import numpy as np
import pytest

from jaxba import bal, colmap, g2o, ply
from jaxba._cli import main
from jaxba._geometry import unit_quaternion

BAL_TEXT = "1 1 2\n0 0 1 2\n0 0 3 4\n1 2 3 4 5 6 7 8 9\n1 2 3\n"


def _data(**changes):
    fields = dict(camera_index=[0, 0], point_index=[0, 0], observations=np.ones((2, 2)),
                  cameras=np.ones((1, 9)), points=np.ones((1, 3)))
    fields.update(changes)
    return bal.BALData(**fields)


@pytest.mark.parametrize("changes, message", [
    (dict(cameras=np.ones((1, 8))), r"cameras must have shape \(n, 9\).*got \(1, 8\)"),
    (dict(cameras=np.ones((1, 10))), r"cameras must have shape \(n, 9\)"),
    (dict(points=np.ones(3)), r"points must have shape \(n, 3\)"),
    (dict(observations=np.ones((2, 3))), r"observations must have shape \(n, 2\)"),
    (dict(camera_index=[0.7, 0.2]), "camera_index must hold integers, got dtype float64"),
    (dict(camera_index=[np.nan, 0]), "camera_index must hold integers"),
    (dict(point_index=[0]), r"point_index must have shape \(2,\)"),
    (dict(point_index=[0, 1]), r"point_index\[1\] = 1 is outside 0..0"),
    (dict(camera_index=[0, -1]), r"camera_index\[1\] = -1 is outside"),
])
def test_bal_data_of_the_wrong_shape_or_indices_is_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        _data(**changes)


def test_bal_write_refuses_what_read_would_refuse(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(ValueError, match=r"cannot write points row 0 \(\[nan"):
        bal.write(target, _data(points=np.full((1, 3), np.nan)))
    with pytest.raises(ValueError, match="camera 1 is used by no observation"):
        bal.write(target, _data(cameras=np.ones((2, 9))))
    assert not target.exists()
    written = bal.read(bal.write(target, _data()))
    np.testing.assert_array_equal(written.cameras, np.ones((1, 9)))


def test_a_bal_header_larger_than_memory_blames_the_header(tmp_path):
    path = tmp_path / "huge.txt"
    path.write_text("1 1 99999999999999999\n0 0 1 2\n")
    with pytest.raises(ValueError, match="huge.txt: the header claims 99999999999999999 observations"):
        bal.read(path)


@pytest.mark.parametrize("token", ["1e5_0", "5_0", "-3_859.900"])
def test_digit_separators_are_not_numbers_in_bal(tmp_path, token):
    for line in (2, 4, 5):  # an observation, a camera value, a point value
        lines = BAL_TEXT.splitlines()
        parts = lines[line - 1].split()
        parts[-1] = token
        lines[line - 1] = " ".join(parts)
        path = tmp_path / f"sep{line}.txt"
        path.write_text("\n".join(lines) + "\n")
        with pytest.raises(ValueError, match=rf"sep{line}.txt:{line}: expected a number, got '{token}'"):
            bal.read(path)
    header = tmp_path / "header.txt"
    header.write_text(BAL_TEXT.replace("1 1 2", "1 1 2_0", 1))
    with pytest.raises(ValueError, match="header.txt:1: expected a number, got '2_0'"):
        bal.read(header)


def test_digit_separators_and_non_ascii_digits_are_not_numbers_in_g2o_and_colmap(tmp_path):
    graph = tmp_path / "g.g2o"
    graph.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1_0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(ValueError, match=r"g.g2o:2: VERTEX_SE2 holds '1_0', which is not a plain number"):
        g2o.read(graph)
    model = tmp_path / "model"
    model.mkdir()
    (model / "cameras.txt").write_text("\u0661 PINHOLE 640 480 500 500 320 240\n")
    (model / "images.txt").write_text("")
    (model / "points3D.txt").write_text("")
    with pytest.raises(ValueError, match=r"cameras.txt:1: CAMERA_ID must be a plain number .*'\u0661'"):
        colmap.read_text(model)
    (model / "cameras.txt").write_text("1 PINHOLE 640 480 5_00 500 320 240\n")
    with pytest.raises(ValueError, match=r"cameras.txt:1: a parameter of camera 1 must be a plain number .*'5_00'"):
        colmap.read_text(model)


def test_an_overflowing_colmap_id_names_the_token_that_overflows():
    from jaxba.colmap._text import _parse_ints

    with pytest.raises(ValueError, match="a POINT3D_ID 9223372036854775808 does not fit in 64 bits"):
        _parse_ints(["10", "9223372036854775808"], "images.txt:3", "a POINT3D_ID")


def test_quaternions_near_the_float_range_keep_their_rotation(tmp_path):
    np.testing.assert_allclose(unit_quaternion([1e308, 1e308, 0, 0]), [2 ** -0.5, 2 ** -0.5, 0, 0])
    np.testing.assert_allclose(unit_quaternion([0, 3e-320, 0, 0]), [0, 1, 0, 0])
    assert not unit_quaternion([0, 0, 0, 0]).any() and not unit_quaternion([np.inf, 0, 0, 0]).any()
    path = tmp_path / "q.g2o"
    information = " ".join("1" if (i, j) in ((0, 0), (1, 1), (2, 2), (3, 3), (4, 4), (5, 5)) else "0"
                           for i in range(6) for j in range(i, 6))
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 1e308 1e308 0 0\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                    f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {information}\n")
    np.testing.assert_allclose(g2o.read(path).poses[0, :4], [0, 2 ** -0.5, 2 ** -0.5, 0])


def test_transposed_colmap_keypoints_are_refused():
    xys = np.array([[30, 50], [1, 1], [40, 50]])
    with pytest.raises(ValueError, match=r"image 1: xys must have shape \(n, 2\).*got \(2, 3\)"):
        colmap.Image(1, [1, 0, 0, 0], [0, 0, 0], 1, "a.png", xys.T, [-1, -1, -1])
    assert colmap.Image(1, [1, 0, 0, 0], [0, 0, 0], 1, "a.png", xys, [-1, -1, -1]).xys.shape == (3, 2)
    assert colmap.Image(1, [1, 0, 0, 0], [0, 0, 0], 1, "a.png", [], []).xys.shape == (0, 2)


def test_colmap_writers_say_why_a_destination_cannot_hold_a_model(tmp_path):
    rec = colmap.Reconstruction({}, {}, {})
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="file: exists and is not a directory"):
        colmap.write_text(tmp_path / "file", rec)
    with pytest.raises(NotADirectoryError, match=r"cannot be created, .*file is a file"):
        colmap.write_binary(tmp_path / "file" / "model", rec)


PLY_HEAD = "ply\nformat ascii 1.0\n"
XYZ = "property double x\nproperty double y\nproperty double z\n"


@pytest.mark.parametrize("text, message", [
    (PLY_HEAD + "element vertex 5\n" + XYZ + "end_header\n1 2 3\n4 5 6\n", "ends after 2 of the 5 vertices"),
    (PLY_HEAD + "element vertex 1\n" + XYZ + "1 2 3\n", ":7: unexpected header line '1 2 3'"),
    (PLY_HEAD + "element vertex 1\nproperty double x\nproperty double y\nend_header\n1 2\n", "has no z property"),
    (PLY_HEAD + "element vertex 1\n" + XYZ + "end_header\nnan inf 3\n", ":8: vertex 0 is not finite"),
    (PLY_HEAD + "element vertex abc\nend_header\n", ":3: expected 'element NAME COUNT'"),
    (PLY_HEAD + "element vertex 2\n" + XYZ + "end_header\n1 2 3\n1 2\n", ":9: vertex 1 has 2 values"),
    (PLY_HEAD + "element vertex 1\n" + XYZ + "end_header\n1 x 3\n", ":8: vertex 0 holds a value that is not a plain"),
    (PLY_HEAD + "element vertex 1\n" + XYZ + "end_header\n1 2 3\n4 5 6\n", ":9: more rows than the header declares"),
    ("ply\nformat binary_little_endian 1.0\nelement vertex 1\n" + XYZ + "end_header\n", ":2: only ASCII PLY"),
    ("PLY\n", ":1: not a PLY file"),
])
def test_a_ply_file_must_hold_what_its_header_declares(tmp_path, text, message):
    path = tmp_path / "p.ply"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        ply.read_points(path)


def test_ply_vertices_after_another_element_and_with_colours_are_read(tmp_path):
    path = tmp_path / "p.ply"
    colour = "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    path.write_text(PLY_HEAD + "element face 1\nproperty list uchar int vertex_indices\nelement vertex 1\n" + XYZ
                    + colour + "end_header\n3 0 0 0\n7 8 9 1 2 3\n")
    np.testing.assert_array_equal(ply.read_points(path), [[7, 8, 9]])
    empty = tmp_path / "empty.ply"
    ply.write_points(empty, np.zeros((0, 3)), np.zeros((0, 3)))
    assert ply.read_points(empty).shape == (0, 3)


def test_ply_write_refuses_non_finite_points_and_fractional_colours(tmp_path):
    with pytest.raises(ValueError, match="points row 0 is not finite"):
        ply.write_points(tmp_path / "a.ply", np.full((1, 3), np.nan))
    for colours in (np.full((1, 3), 12.9), np.full((1, 3), np.nan)):
        with pytest.raises(ValueError, match="colors must be whole numbers in 0..255"):
            ply.write_points(tmp_path / "a.ply", np.ones((1, 3)), colours)
    assert not (tmp_path / "a.ply").exists()


def _square_graph(tmp_path, text):
    path = tmp_path / "graph.g2o"
    path.write_text(text)
    return g2o.read(path)


TWO_PARTS = ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 0 1 0\nVERTEX_SE2 3 1 1 0\n"
             "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 2 3 1 0 0 1 0 0 1 0 1\n")


def test_a_g2o_graph_with_a_part_that_no_fixed_vertex_holds_is_refused(tmp_path):
    graph = _square_graph(tmp_path, TWO_PARTS)
    with pytest.raises(ValueError, match=r"2 connected parts, and 1 of them holds no fixed vertex \(vertex 2 and 1"):
        g2o.to_problem(graph)
    g2o.to_problem(graph, fixed=[0, 2])  # the caller's gauge: both parts held
    g2o.to_problem(_square_graph(tmp_path, TWO_PARTS + "FIX 0 2\n"))


def test_g2o_write_refuses_non_finite_poses(tmp_path):
    graph = _square_graph(tmp_path, TWO_PARTS)
    poses = graph.poses.copy()
    poses[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"pose 3 \(vertex 3\) is not finite"):
        g2o.write(tmp_path / "out.g2o", graph, poses)
    assert not (tmp_path / "out.g2o").exists()


@pytest.mark.parametrize("option, value, message", [
    ("--eta", "nan", "argument --eta: must lie in (0, 1], got nan"),
    ("--eta", "0", "argument --eta: must lie in (0, 1]"),
    ("--function-tolerance", "-1", "argument --function-tolerance: must be >= 0"),
    ("--gradient-tolerance", "nan", "argument --gradient-tolerance: must be >= 0"),
    ("--parameter-tolerance", "x", "argument --parameter-tolerance: expected a number, got 'x'"),
    ("--blas-threads", "x", "argument --blas-threads: expected an integer, got 'x'"),
    ("--seed", "-1", "argument --seed: must be >= 0, got -1"),
    ("--time-limit", "abc", "argument --time-limit: expected a number, got 'abc'"),
])
def test_cli_values_that_mean_nothing_are_refused_naming_the_option(capsys, option, value, message):
    with pytest.raises(SystemExit) as exit_:
        main(["solve", "missing.txt", option, value])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_refuses_a_dangling_output_link_and_sparse_on_a_colmap_model(tmp_path, capsys):
    bal_file = tmp_path / "p.txt"
    bal_file.write_text(BAL_TEXT)
    os.symlink(tmp_path / "nowhere", tmp_path / "link")
    assert main(["solve", str(bal_file), "--output", str(tmp_path / "link")]) == 2
    assert "is a symbolic link to nothing" in capsys.readouterr().err
    model = tmp_path / "model"
    colmap.write_text(model, colmap.Reconstruction({}, {}, {}))
    assert main(["solve", str(model), "--linear-solver", "sparse"]) == 2
    refusal = "--linear-solver sparse: solves problems whose only reduced unknowns are the cameras"
    assert refusal in capsys.readouterr().err


def test_a_text_model_beside_a_stray_binary_file_is_read_and_written_as_text(tmp_path):
    from jaxba.colmap._io import model_format

    model = tmp_path / "model"
    colmap.write_text(model, colmap.Reconstruction({}, {}, {}))
    (model / "images.bin").write_bytes(b"")
    assert model_format(model) == "text"
    colmap.write_binary(tmp_path / "binary", colmap.Reconstruction({}, {}, {}))
    assert model_format(tmp_path / "binary") == "binary"


def test_problem_sizes_must_be_ints_and_nested_lists_of_observations_are_one_array():
    import jaxba

    for keyword in (dict(num_cameras=2.0), dict(num_points=True)):
        with pytest.raises(TypeError, match=r"num_(cameras|points) must be an int, got (float 2.0|bool True)"):
            jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 0], [0, 0], np.ones((2, 2)), **keyword)
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 0], [0, 1], [[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(problem.observations, [[1, 2], [3, 4]])


def test_a_byte_order_mark_does_not_hide_the_first_colmap_record(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    (model / "cameras.txt").write_text("\ufeff1 PINHOLE 640 480 500 500 320 240\n", encoding="utf-8")
    (model / "images.txt").write_text("")
    (model / "points3D.txt").write_text("")
    assert colmap.read_text(model).cameras[1].params.tolist() == [500, 500, 320, 240]


def test_an_image_name_without_its_nul_is_named_not_misread(tmp_path):
    rec = colmap.Reconstruction(
        {1: colmap.Camera(1, "PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])},
        {1: colmap.Image(1, [1, 0, 0, 0], [0, 0, 0], 1, "a.png", [[1.0, 2.0]], [-1]),
         2: colmap.Image(2, [1, 0, 0, 0], [0, 0, 1], 1, "b.png", [[3.0, 4.0]], [-1])}, {})
    colmap.write_binary(tmp_path / "model", rec)
    images = tmp_path / "model" / "images.bin"
    images.write_bytes(images.read_bytes().replace(b"a.png\0", b"a.png", 1) + b"\0")
    with pytest.raises(ValueError, match=r"the name of image 1 holds the control byte .*terminating NUL is missing"):
        colmap.read_binary(tmp_path / "model")


def test_a_big_endian_count_in_a_colmap_binary_file_is_explained(tmp_path):
    import struct

    rec = colmap.Reconstruction({1: colmap.Camera(1, "PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])}, {}, {})
    colmap.write_binary(tmp_path / "model", rec)
    cameras = tmp_path / "model" / "cameras.bin"
    cameras.write_bytes(struct.pack(">Q", 1) + cameras.read_bytes()[8:])
    with pytest.raises(ValueError, match=r"cameras.bin at byte \d+: the file is truncated: .*; the file claims "
                                         r"72057594037927936 cameras, more than its 64 bytes can hold \(2\).*"
                                         r"not a little-endian COLMAP cameras.bin"):
        colmap.read_binary(tmp_path / "model")

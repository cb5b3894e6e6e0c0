"""`jointfusion convert-gt`: ScanNet labels.ply and Replica mesh_semantic.ply + info_semantic.json
into labelled GT meshes that `eval` scores; class tables; culling; the TF buffer."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ros"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import dataset_fixtures as fx  # noqa: E402
from ros_helpers import room_frames, room_gt_mesh  # noqa: E402

from jointfusion_ros.cli import main  # noqa: E402
from jointfusion_ros.core.meshing import Mesh  # noqa: E402
from jointfusion_ros.data.bags import write_bag  # noqa: E402
from jointfusion_ros.data.datasets.ground_truth import cull_to_views, load_remap, replica_gt  # noqa: E402
from jointfusion_ros.data.tf_buffer import TfBuffer, TfError  # noqa: E402
from jointfusion_ros.evaluation.io import read_labelled_ply  # noqa: E402
from jointfusion_ros.resources import config_dir, load_label_map  # noqa: E402


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("gt")
    gt = room_gt_mesh(root / "gt.ply")
    frames = room_frames(n=12, size=64)
    write_bag(root / "bag", frames)
    assert main(["replay", str(root / "bag"), "--out", str(root / "out"), "--voxel-size", "0.03", "--fusion", "tsdf",
                 "--semantics", "topic", "--min-weight", "0.5", "--quiet"]) == 0
    return {"root": root, "gt": gt, "mesh": read_labelled_ply(gt), "pred": root / "out" / "mesh.ply"}


def evaluate(gt: Path, pred: Path, out: Path) -> dict:
    assert main(["eval", "--gt", str(gt), str(pred), "--out", str(out)]) == 0
    return json.loads(out.read_text())


@pytest.mark.parametrize("label_dtype", ["u2", "i4"])
def test_scannet_labels_ply_becomes_our_labels_and_scores_like_the_original(room, label_dtype):
    root = room["root"]
    src = fx.write_labels_ply(root / f"scene_vh_clean_2.labels.{label_dtype}.ply", room["mesh"], label_dtype)
    assert PlyData.read(str(src))["vertex"]["label"].dtype == np.dtype(label_dtype).newbyteorder("<")
    out = root / f"gt_scannet_{label_dtype}.ply"
    assert main(["convert-gt", "scannet", str(src), "--out", str(out)]) == 0
    conv = read_labelled_ply(out)
    assert np.array_equal(conv.labels, room["mesh"].labels) and np.allclose(conv.vertices, room["mesh"].vertices)
    ref = evaluate(room["gt"], room["pred"], root / "e_ref.json")
    got = evaluate(out, room["pred"], root / "e_conv.json")
    assert got["geometry"]["fscore"] == pytest.approx(ref["geometry"]["fscore"], abs=0.5)
    assert got["semantics"]["miou"] == pytest.approx(ref["semantics"]["miou"], abs=0.5)
    assert got["semantics"]["miou"] > 60


def test_nyu40_ids_outside_the_benchmark_are_ignored(room, tmp_path):
    m = room["mesh"]
    src = fx.write_labels_ply(tmp_path / "l.ply", m)
    ply = PlyData.read(str(src))
    lab = np.array(ply["vertex"]["label"])
    lab[:100] = 22  # ceiling: not a ScanNet-20 class
    lab[100:200] = 40  # otherprop
    lab[200:300] = 999  # not a nyu40 id at all
    ply["vertex"]["label"] = lab
    ply.write(str(tmp_path / "l2.ply"))  # (the read file is memory-mapped)
    assert main(["convert-gt", "scannet", str(tmp_path / "l2.ply"), "--out", str(tmp_path / "g.ply")]) == 0
    conv = read_labelled_ply(tmp_path / "g.ply")
    assert (conv.labels[:300] == 0).all() and np.array_equal(conv.labels[300:], m.labels[300:])


@pytest.mark.parametrize("id_dtype", ["i4", "u2"])
def test_replica_quads_keep_their_face_labels_and_score_like_the_original(room, id_dtype):
    root = room["root"]
    mesh_path, info_path = root / f"mesh_semantic_{id_dtype}.ply", root / f"info_semantic_{id_dtype}.json"
    fx.write_replica_semantic_mesh(mesh_path, info_path, room["mesh"], id_dtype)
    ply = PlyData.read(str(mesh_path))
    assert ply["face"]["object_id"].dtype.kind == ("i" if id_dtype == "i4" else "u")
    assert len(ply["face"]["vertex_indices"][0]) == 4  # quads
    out = root / f"gt_replica_{id_dtype}.ply"
    assert main(["convert-gt", "replica", str(mesh_path), "--info", str(info_path), "--out", str(out)]) == 0
    conv = read_labelled_ply(out)
    face_lab = conv.labels[conv.faces]
    assert (face_lab == face_lab[:, :1]).all()  # each triangle's three vertices carry its label
    ref = evaluate(room["gt"], room["pred"], root / "e_ref2.json")
    got = evaluate(out, room["pred"], root / "e_rep.json")
    assert got["geometry"]["fscore"] == pytest.approx(ref["geometry"]["fscore"], abs=0.5)
    assert got["semantics"]["miou"] == pytest.approx(ref["semantics"]["miou"], abs=1.0)


def test_replica_per_face_labels_survive_on_shared_vertices_and_minus_one_is_unlabelled(tmp_path):
    # two quads sharing an edge, of different objects; a third of object 3, whose class is -1
    v = np.zeros(8, [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    v["x"] = [0, 1, 1, 0, 2, 2, 3, 3]
    v["y"] = [0, 0, 1, 1, 0, 1, 0, 1]
    f = np.zeros(3, [("vertex_indices", "i4", (4,)), ("object_id", "i4")])
    f["vertex_indices"] = [[0, 1, 2, 3], [1, 4, 5, 2], [4, 6, 7, 5]]
    f["object_id"] = [1, 2, 3]
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face", len_types={"vertex_indices": "u1"})],
            byte_order="<").write(str(tmp_path / "m.ply"))
    (tmp_path / "info.json").write_text(json.dumps({"classes": [], "objects": [], "id_to_label": [-1, 93, 40, -1]}))
    label_map = load_label_map()
    mesh, stats = replica_gt(tmp_path / "m.ply", tmp_path / "info.json", label_map,
                             load_remap("replica", label_map, "scannet20", config_dir()))
    assert mesh.n_faces == 6 and stats["unlabelled_faces"] == 1
    face_labels = mesh.labels[mesh.faces]
    assert (face_labels == face_labels[:, :1]).all()
    assert face_labels[:, 0].tolist() == [1, 1, 2, 2, 0, 0]  # wall, wall, floor, floor, unlabelled x2
    # [a, b, c, d] -> [a, b, c], [a, c, d]: the first quad's triangles in original coordinates
    xy = mesh.vertices[mesh.faces[:2]][..., :2]
    assert xy[0].tolist() == [[0, 0], [1, 0], [1, 1]] and xy[1].tolist() == [[0, 0], [1, 1], [0, 1]]
    assert len(mesh.vertices) == 4 + 4 + 4  # the shared edges are split between differently labelled faces


def test_class_tables_name_real_classes(room):
    s20, r30 = load_label_map("scannet20"), load_label_map("replica30")
    assert r30.num_classes == 30 and r30.names[0] == "undefined" and r30.names[-1] == "window"
    nyu = load_remap("nyu40", s20, "scannet20", config_dir())
    valid = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39]
    assert nyu[valid].tolist() == list(range(1, 21)) and (np.delete(nyu, valid) == 0).all()
    rep = load_remap("replica", s20, "scannet20", config_dir())
    assert len(rep) == 102 and rep[93] == 1 and rep[40] == 2 and rep[97] == 9 and rep[0] == 0
    rep30 = load_remap("replica", r30, "replica30", config_dir())
    assert r30.names[rep30[94]] == "wall-cabinet" and r30.names[rep30[59]] == "wall-decoration"


def test_culling_drops_faces_no_frame_sees(room, tmp_path):
    m = room["mesh"]
    # a copy 20 m above: every camera looks down at the room (there is no occlusion test, so a copy
    # beside the room would be seen through the walls)
    far = Mesh(m.vertices + np.array([0, 0, 20.0], np.float32), m.faces, m.colors, m.labels, m.confidence)
    both = Mesh(np.concatenate([m.vertices, far.vertices]), np.concatenate([m.faces, m.faces + len(m.vertices)]),
                np.concatenate([m.colors, m.colors]), np.concatenate([m.labels, m.labels]),
                np.concatenate([m.confidence, m.confidence]))
    frames = room_frames(n=12, size=64)
    views = [(np.asarray(f.K), np.asarray(f.T_W_C), 64, 64) for f in frames]
    culled, removed = cull_to_views(both, views)
    assert removed >= m.n_faces and culled.vertices[:, 2].max() < 5  # the copy is gone
    assert culled.n_faces > 0.5 * m.n_faces
    # through the command, with the views read from a bag
    fx.write_labels_ply(tmp_path / "l.ply", both)
    assert main(["convert-gt", "scannet", str(tmp_path / "l.ply"), "--out", str(tmp_path / "c.ply"),
                 "--cull-to", str(room["root"] / "bag")]) == 0
    assert read_labelled_ply(tmp_path / "c.ply").n_faces == culled.n_faces


@pytest.mark.parametrize("bad, message", [("missing", "mesh file not found"), ("garbage", "not a readable PLY"),
                                          ("no_label", "no vertex 'label'")])
def test_bad_ground_truth_files_are_one_line_errors(tmp_path, capsys, bad, message):
    src = tmp_path / "x.ply"
    if bad == "garbage":
        src.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\x00")
    elif bad == "no_label":
        v = np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4")])
        f = np.zeros(1, [("vertex_indices", "i4", (3,))])
        f["vertex_indices"] = [[0, 1, 2]]
        PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(src))
    assert main(["convert-gt", "scannet", str(src), "--out", str(tmp_path / "o.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and not (tmp_path / "o.ply").exists()


def test_tf_buffer_interpolates_chains_and_refuses_to_extrapolate():
    from scipy.spatial.transform import Rotation

    buf = TfBuffer(tolerance_ns=0)
    buf.add("map", "odom", 0, [1.0, 0, 0], [0, 0, 0, 1], static=True)
    q0, q1 = Rotation.from_euler("z", 0).as_quat(), Rotation.from_euler("z", 90, degrees=True).as_quat()
    buf.add("odom", "base", 1_000, [0, 0, 0], q0)
    buf.add("odom", "base", 3_000, [2.0, 0, 0], q1)
    buf.add("base", "cam", 0, [0, 1.0, 0], [0, 0, 0, 1], static=True)
    T = buf.lookup("map", "cam", 2_000)
    # halfway: odom->base at x=1 rotated 45 degrees; cam 1 m along base's y
    c = np.cos(np.pi / 4)
    assert np.allclose(T[:3, 3], [1 + 1 - c, c, 0], atol=1e-9)
    assert np.allclose(Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True), [0, 0, 45])
    assert np.allclose(buf.lookup("cam", "map", 2_000), np.linalg.inv(T))
    with pytest.raises(TfError, match="no transform odom -> base"):
        buf.lookup("map", "cam", 3_001)
    buf.add("other_root", "x", 0, [0, 0, 0], [0, 0, 0, 1])
    with pytest.raises(TfError, match="different trees"):
        buf.lookup("map", "x", 0)
    with pytest.raises(TfError, match="two parents"):
        buf.add("map", "base", 0, [0, 0, 0], [0, 0, 0, 1])
    buf.add("map", "nan", 0, [np.nan, 0, 0], [0, 0, 0, 1])
    assert buf.n_rejected == 1

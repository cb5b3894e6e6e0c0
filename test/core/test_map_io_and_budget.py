"""Persistence, the memory budget, incremental meshing, frame checks and PLY export."""

import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from conftest import make_mapper, render_frames

from jointfusion_ros.core import Frame
from jointfusion_ros.core.export import write_ply
from jointfusion_ros.core.frame import FrameError
from jointfusion_ros.core.mapper import MapFileError
from jointfusion_ros.data import analytic

SCENE = analytic.AnalyticScene((
    analytic.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), label=2),
    analytic.Sphere((0.0, 0.0, 0.2), 0.2, label=5),
))
POSES = analytic.orbit_poses(6, np.array([0.0, 0.0]), 0.9, 0.7, 0.1)


@pytest.fixture(scope="module")
def frames():
    return render_frames(SCENE, POSES, 64, 64)


def _mesh_key(mesh):
    order = np.lexsort(mesh.vertices.T)
    return mesh.vertices[order], mesh.labels[order]


def test_save_and_load_round_trip_gives_the_same_mesh(label_map, frames, tmp_path):
    a = make_mapper(label_map)
    for f in frames:
        a.integrate(f)
    a.save(tmp_path / "map.npz")
    b = make_mapper(label_map)
    b.load(tmp_path / "map.npz")
    assert b.map.n_blocks == a.map.n_blocks and b.n_frames == len(frames)
    va, la = _mesh_key(a.extract_mesh())
    vb, lb = _mesh_key(b.extract_mesh())
    assert np.array_equal(va, vb) and np.array_equal(la, lb)
    # mapping continues on the loaded map
    b.integrate(frames[0])
    assert b.n_frames == len(frames) + 1


def test_bad_map_files_give_one_line_errors(label_map, frames, tmp_path):
    m = make_mapper(label_map)
    with pytest.raises(MapFileError, match="not found"):
        m.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 definitely not a zip")
    with pytest.raises(MapFileError, match="not a readable map file") as exc:
        m.load(tmp_path / "junk.npz")
    assert "\n" not in str(exc.value)
    a = make_mapper(label_map)
    a.integrate(frames[0])
    a.save(tmp_path / "map.npz")
    data = (tmp_path / "map.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(MapFileError):
        m.load(tmp_path / "cut.npz")
    other = make_mapper(label_map, voxel_size_m=0.03)
    with pytest.raises(MapFileError, match="voxel_size_m"):
        other.load(tmp_path / "map.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(MapFileError, match="missing"):
        m.load(tmp_path / "other.npz")
    # a failed load leaves the map as it was
    a.load(tmp_path / "map.npz")
    n = a.map.n_blocks
    with pytest.raises(MapFileError):
        a.load(tmp_path / "junk.npz")
    assert a.map.n_blocks == n


@pytest.mark.parametrize("change, message", [
    ("npy", "single .npy array"), ("vector_voxel", "voxel_size_m must be one number"),
    ("label_30000", "labels [30000] are not in the label map"), ("nan_scores", "not finite"),
    ("negative_weights", "negative weights"), ("float_labels", "labels has dtype float64"),
])
def test_map_files_are_validated_on_load(label_map, frames, tmp_path, change, message):
    """Labels 30000, NaN scores or negative weights used to load and reach the mesh; a .npy or a
    vector voxel size raised a TypeError."""
    a = make_mapper(label_map)
    a.integrate(frames[0])
    a.save(tmp_path / "map.npz")
    with np.load(tmp_path / "map.npz") as data:
        arrays = {k: data[k] for k in data.files}
    path = tmp_path / "bad.npz"
    if change == "npy":
        path = tmp_path / "bad.npy"
        np.save(path, arrays["values"])
    else:
        if change == "vector_voxel":
            arrays["voxel_size_m"] = np.array([0.02, 0.02])
        elif change == "label_30000":
            arrays["labels"][0, 0] = 30000
        elif change == "nan_scores":
            arrays["scores"][0, 3] = np.nan
        elif change == "negative_weights":
            arrays["weights"][0, 3] = -1.0
        elif change == "float_labels":
            arrays["labels"] = arrays["labels"].astype(np.float64)
        np.savez(path, **arrays)
    m = make_mapper(label_map)
    with pytest.raises(MapFileError, match=message.replace("[", r"\[").replace("]", r"\]")) as exc:
        m.load(path)
    assert "\n" not in str(exc.value) and m.map.n_blocks == 0


def test_memory_budget_evicts_far_blocks_with_a_warning(label_map, frames, caplog):
    free = make_mapper(label_map)
    for f in frames:
        free.integrate(f)
    budget = free.map.n_blocks // 2
    m = make_mapper(label_map, max_blocks=budget)
    with caplog.at_level(logging.WARNING):
        results = [m.integrate(f) for f in frames]
    assert m.map.n_blocks <= budget
    assert sum(r.n_blocks_evicted for r in results) > 0
    assert any("memory budget" in r.message for r in caplog.records)
    mesh = m.extract_mesh()
    assert mesh.n_faces > 0
    d = np.abs(SCENE.sdf(mesh.vertices.astype(np.float64)))
    assert np.percentile(d, 99) < 0.02
    # a budget smaller than one frame still never crashes
    tiny = make_mapper(label_map, max_blocks=10)
    r = tiny.integrate(frames[0])
    assert tiny.map.n_blocks <= 10 and r.n_valid_rays > 0


def test_incremental_meshing_touches_only_changed_chunks(label_map, frames):
    m = make_mapper(label_map)
    m.integrate(frames[0])
    first = m.update_mesh()
    assert first.updated and not first.removed
    again = m.update_mesh()
    assert not again.updated and not again.removed
    before = set(m.chunk_meshes())
    far = render_frames(SCENE, [analytic.look_at(np.array([2.0, 2.0, 0.6]), np.array([2.6, 2.6, 0.0]))], 64, 64)[0]
    m.integrate(far)
    third = m.update_mesh()
    assert third.updated
    assert len(third.updated) < len(m.chunk_meshes())
    assert not before & set(third.updated)  # the first view's chunks were not re-meshed
    m.reset()
    assert m.map.n_blocks == 0 and m.extract_mesh().n_vertices == 0


def test_two_refreshes_finishing_out_of_order_keep_the_newer_chunks(label_map, frames):
    """The node re-meshes from two threads (mesh and point timers): a slow refresh that copied
    older voxels and finishes last must not put its stale chunks back over the newer ones."""
    m = make_mapper(label_map)
    m.integrate(frames[0])
    slow = m.begin_mesh_refresh()  # copies the one-frame volumes
    m.integrate(frames[1])  # touches the same chunks again
    fast = m.begin_mesh_refresh()
    m.finish_mesh_refresh(fast, m.mesher.mesh_volumes(fast.volumes))
    m.finish_mesh_refresh(slow, m.mesher.mesh_volumes(slow.volumes))  # finishes last
    ref = make_mapper(label_map)
    for f in frames[:2]:
        ref.integrate(f)
    got, want = _mesh_key(m.extract_mesh()), _mesh_key(ref.extract_mesh())
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    # the other order installs both, the newer last
    m.integrate(frames[2])
    first = m.begin_mesh_refresh()
    m.integrate(frames[3])
    second = m.begin_mesh_refresh()
    m.finish_mesh_refresh(first, m.mesher.mesh_volumes(first.volumes))
    m.finish_mesh_refresh(second, m.mesher.mesh_volumes(second.volumes))
    for f in frames[2:4]:
        ref.integrate(f)
    got, want = _mesh_key(m.extract_mesh()), _mesh_key(ref.extract_mesh())
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_skimage_mask_marks_the_upper_corner_of_a_cube():
    # ChunkMesher relies on this: the cube [i, i+1] is evaluated where mask[i + 1] is True
    from skimage.measure import marching_cubes

    v = np.ones((6, 6, 6), np.float32)
    v[:3] = -1.0
    mask = np.zeros_like(v, bool)
    mask[3, 3, 3] = True
    verts, faces, _, _ = marching_cubes(v, 0.0, mask=mask)
    assert len(faces) == 2 and np.allclose(verts[:, 0], 2.5)
    assert verts[:, 1].min() == 2.0 and verts[:, 1].max() == 3.0


def test_frame_checks_reject_bad_input_and_mark_bad_depth_invalid():
    K = analytic.pinhole(4, 3)
    depth = np.array([[1.0, np.nan, np.inf, -2.0], [0.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]], np.float32)
    f = Frame(depth, K, np.eye(4))
    assert f.depth_m[0, 1] == 0 and f.depth_m[0, 2] == 0 and f.depth_m[0, 3] == 0
    with pytest.raises(FrameError, match="depth_m"):
        Frame(np.zeros((2, 2, 2)), K, np.eye(4))
    with pytest.raises(FrameError, match="K"):
        Frame(depth, np.zeros((3, 3)), np.eye(4))
    bad_pose = np.eye(4)
    bad_pose[0, 0] = 2.0
    with pytest.raises(FrameError, match="orthonormal"):
        Frame(depth, K, bad_pose)
    with pytest.raises(FrameError, match="rgb"):
        Frame(depth, K, np.eye(4), rgb=np.zeros((3, 5, 3), np.uint8))
    with pytest.raises(FrameError, match="labels"):
        Frame(depth, K, np.eye(4), labels=np.zeros((2, 4), np.int64))
    with pytest.raises(FrameError, match="finite"):
        Frame(depth, K, np.full((4, 4), np.nan))


def test_ply_files_are_readable_by_trimesh_with_all_properties(label_map, frames, tmp_path):
    m = make_mapper(label_map)
    for f in frames[:3]:
        m.integrate(f)
    mesh = m.extract_mesh()
    write_ply(tmp_path / "mesh.ply", mesh)
    write_ply(tmp_path / "points.ply", mesh, with_faces=False)
    tm = trimesh.load(tmp_path / "mesh.ply", process=False)
    assert len(tm.vertices) == mesh.n_vertices and len(tm.faces) == mesh.n_faces
    assert np.allclose(tm.vertices, mesh.vertices, atol=1e-6)
    assert np.array_equal(np.asarray(tm.faces), mesh.faces)
    raw = tm.metadata["_ply_raw"]["vertex"]["data"]
    assert np.array_equal(raw["label"], mesh.labels) and np.allclose(raw["confidence"], mesh.confidence)
    assert np.array_equal(tm.visual.vertex_colors[:, :3], mesh.colors)
    pts = trimesh.load(tmp_path / "points.ply", process=False)
    assert len(pts.vertices) == mesh.n_vertices
    header = (tmp_path / "mesh.ply").read_bytes()[:400].decode("ascii", "replace")
    assert "binary_little_endian" in header and "property ushort label" in header
    assert json.loads(json.dumps(label_map.to_dict()))["classes"][1]["name"] == "wall"
    assert torch.is_tensor(m.map.weights)


def test_device_storage_and_rgb_colours(label_map):
    from jointfusion_ros.core import IntegratorConfig, MapConfig, Mapper, MapperConfig, MeshConfig

    scene = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), label=2),))
    K = analytic.pinhole(48, 48, 60.0)
    T = analytic.look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    depth, labels = scene.render(K, T, 48, 48)
    rgb = np.zeros((48, 48, 3), np.uint8)
    rgb[:, :24] = (200, 30, 10)  # left half of the image red, right half blue
    rgb[:, 24:] = (10, 40, 220)
    meshes = []
    for storage in ("host", "device"):
        cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, storage=storage),
                           integrator=IntegratorConfig(), mesh=MeshConfig(min_weight=0.5, color_mode="rgb"))
        m = Mapper(cfg, label_map)
        for _ in range(3):
            m.integrate(Frame(depth, K, T, rgb=rgb, labels=labels))
        meshes.append(m.extract_mesh())
    assert np.array_equal(meshes[0].vertices, meshes[1].vertices)
    mesh = meshes[0]
    # image left (u small) is world -x for this camera (x right, looking down the -z axis from above)
    cam_x = (mesh.vertices.astype(np.float64) - T[:3, 3]) @ T[:3, 0]
    left, right = mesh.colors[cam_x < -0.05], mesh.colors[cam_x > 0.05]
    assert len(left) > 20 and len(right) > 20
    assert np.abs(left.astype(int) - (200, 30, 10)).max() <= 2 and np.abs(right.astype(int) - (10, 40, 220)).max() <= 2


def test_reset_and_a_mesh_config_change_between_copy_and_publish_keep_the_mesh_state_consistent(label_map, frames):
    """`reset()` and `set_mesh_config()` left stale chunk versions, so the next
    `mesh_changes_since(refresh=False)` raised KeyError (a ~/reset or `ros2 param set min_weight`
    landing between the node's lock sections made that publish fail)."""
    from jointfusion_ros.core.config import MeshConfig

    for change in ("reset", "mesh_config"):
        m = make_mapper(label_map)
        m.integrate(frames[0])
        update, v1 = m.mesh_changes_since(0)
        assert update.updated
        job = m.begin_mesh_refresh()  # a refresh copied before the change...
        m.integrate(frames[1])
        if change == "reset":
            m.reset()
        else:
            m.set_mesh_config(MeshConfig(min_weight=0.2))
        m.finish_mesh_refresh(job, m.mesh.build(job))  # ...and installed after it: discarded
        assert m.mesh_changes_since(0, refresh=False)[0].updated == {}  # a late subscriber's resend (KeyError)
        update, v2 = m.mesh_changes_since(v1, refresh=False)
        assert update.updated == {}
        update, v3 = m.mesh_changes_since(v1)  # the next refresh: every old chunk goes out as removed
        assert v3 > v1 and set(update.removed) >= set(m.mesh_changes_since(0, refresh=False)[0].updated) - set(
            update.updated)
        if change == "reset":
            assert not update.updated and update.removed and m.mesh.chunks() == {}
        else:
            assert update.updated  # re-meshed with the new threshold


def test_a_reused_slot_starts_empty():
    """A freed slot handed to a new block holds +truncation and zero weight, colour, label and
    score again, whatever its old block left there."""
    from jointfusion_ros.core import MapConfig
    from jointfusion_ros.core.block_map import BlockMap

    m = BlockMap(MapConfig(voxel_size_m=0.02, truncation_m=0.08, block_size=8, max_blocks=1024))
    camera = torch.zeros(3)
    first = m.allocate(torch.stack(torch.meshgrid(*[torch.arange(n) for n in (16, 8, 8)], indexing="ij"),
                                   dim=-1).reshape(-1, 3), camera).slots
    assert m._free.numel() == 0  # the next blocks can only take freed slots
    for name in ("values", "weights", "labels", "scores", "colors"):
        getattr(m, name)[first] = 7
    m.remove(first[:10])
    again = m.allocate(torch.tensor([[100, 0, k] for k in range(10)]), camera).slots
    assert sorted(again.tolist()) == sorted(first[:10].tolist())
    assert torch.all(m.values[again] == torch.tensor(0.08, dtype=m.values.dtype))
    for name in ("weights", "labels", "scores", "colors"):
        assert torch.all(getattr(m, name)[again] == 0), name
    assert torch.all(m.colors[first[10:]] == 7)  # the others are untouched


def _resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def _cubes(n: int, z0: int = 0) -> torch.Tensor:
    return torch.stack(torch.meshgrid(torch.arange(n), torch.arange(n), torch.arange(z0, z0 + n), indexing="ij"),
                       dim=-1).reshape(-1, 3)


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="needs /proc (Linux)")
def test_host_storage_is_reserved_once_and_costs_memory_only_where_written():
    """CPU storage takes the whole budget's address space at once: allocating never moves it
    (no copy as the map grows) and the unwritten part holds no memory."""
    from jointfusion_ros.core import MapConfig
    from jointfusion_ros.core.block_map import BlockMap

    before = _resident_mb()
    m = BlockMap(MapConfig(voxel_size_m=0.02, truncation_m=0.08, max_blocks=400_000))  # 2.6 GB of storage
    assert m.capacity == 400_000
    reserved_mb = 400_000 * m.config.voxels_per_block * m.bytes_per_voxel / 1e6
    assert _resident_mb() - before < 0.05 * reserved_mb  # the bookkeeping (coordinates, flags), not the voxels
    pointers = {name: getattr(m, name).data_ptr() for name in ("values", "weights", "labels", "scores", "colors")}
    for z0 in range(0, 40, 8):  # 2560 blocks, 8 frames' worth: past the first doublings of a growing map
        m.allocate(_cubes(8, z0), torch.zeros(3))
    assert {name: getattr(m, name).data_ptr() for name in pointers} == pointers
    assert m.n_blocks == 2560 and m.capacity == 400_000
    slots = m.lookup(_cubes(8, 16))
    assert torch.all(m.values[slots] == m.config.truncation_m) and torch.all(m.weights[slots] == 0)
    written_mb = m.storage_bytes / 1e6
    assert _resident_mb() - before < written_mb + 0.05 * reserved_mb


def test_storage_grows_on_demand_where_the_reservation_is_refused(monkeypatch):
    """Where the system refuses the budget's address space, the map grows by doubling and keeps
    every block's voxels across the copies."""
    from jointfusion_ros.core import MapConfig
    from jointfusion_ros.core import block_map as bm

    real = bm.BlockMap._storage_empty

    def refuse_large(self, shape, dtype):
        if shape[0] >= 100_000:
            raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 2 GB")
        return real(self, shape, dtype)

    monkeypatch.setattr(bm.BlockMap, "_storage_empty", refuse_large)
    m = bm.BlockMap(MapConfig(voxel_size_m=0.02, truncation_m=0.08, max_blocks=100_000))
    assert m.capacity == 0
    first = m.allocate(_cubes(8), torch.zeros(3)).slots
    m.values[first] = 0.01 * torch.arange(first.numel(), dtype=torch.float32).unsqueeze(1).to(m.values.dtype)
    m.allocate(_cubes(8, 8), torch.zeros(3))
    m.allocate(_cubes(12, 16), torch.zeros(3))  # 2752 blocks: two doublings past 1024
    assert 2752 <= m.capacity < 100_000 and m.n_blocks == 2752
    expected = (0.01 * torch.arange(first.numel(), dtype=torch.float32)).to(m.values.dtype)
    assert torch.equal(m.values[m.lookup(_cubes(8))][:, 0], expected)


def test_freed_slots_are_taken_before_fresh_ones():
    """A new block takes a freed slot (already written memory) before an untouched one."""
    from jointfusion_ros.core import MapConfig
    from jointfusion_ros.core.block_map import BlockMap

    m = BlockMap(MapConfig(voxel_size_m=0.02, truncation_m=0.08))
    first = m.allocate(_cubes(4), torch.zeros(3)).slots
    m.remove(first[:5])
    again = m.allocate(torch.tensor([[100, 0, k] for k in range(5)]), torch.zeros(3)).slots
    assert sorted(again.tolist()) == sorted(first[:5].tolist())

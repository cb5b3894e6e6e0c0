"""Blocks count as changed for meshing only where an update can move the mesh (issue 16): the
kernels and the eager reference mark the same blocks, the incremental mesh stays equal to a full
re-mesh, and repeated observations or voxels below the outlier threshold re-mesh nothing."""

import dataclasses

import numpy as np
import pytest
from test_kernels import _frames, _mapper

from jointfusion_ros.core import Mapper


def _changed(m: Mapper) -> set[tuple[int, int, int]]:
    dirty, _ = m.map.take_changed_blocks()
    return {tuple(c) for c in dirty.tolist()}


def _with_min_weight(m: Mapper, min_weight: float) -> Mapper:
    m.set_mesh_config(dataclasses.replace(m.config.mesh, min_weight=min_weight))
    m.map.take_changed_blocks()
    return m


@pytest.mark.parametrize("path", ["projective", "ray_splat", "learned"])
def test_kernels_and_eager_mark_the_same_blocks(path):
    frames = _frames(n=4)
    maps = {k: _with_min_weight(_mapper(k, mode="ray_splat" if path == "ray_splat" else "projective",
                                        learned=path == "learned"), 1.5) for k in ("eager", "warp")}
    seen = 0
    for f in frames:
        marked = {k: (m.integrate(f), _changed(m))[1] for k, m in maps.items()}
        assert marked["eager"] == marked["warp"]
        seen += len(marked["warp"])
        assert len(marked["warp"]) <= maps["warp"].map.n_blocks
    assert seen > 0


@pytest.mark.parametrize("kernels", ["warp", "eager"])
def test_the_incremental_mesh_equals_a_full_remesh(kernels):
    m = _with_min_weight(_mapper(kernels), 2.0)
    for f in _frames(n=5):
        m.integrate(f)
        m.refresh_mesh()  # chunk by chunk, from the blocks marked changed
    incremental = m.mesh.chunks()
    m.mesh.clear()
    m.map.mark_all_changed()
    m.refresh_mesh()
    full = m.mesh.chunks()
    assert set(incremental) == set(full) and len(full) > 3
    for key, mesh in full.items():
        assert np.array_equal(incremental[key].vertices, mesh.vertices), key
        assert np.array_equal(incremental[key].colors, mesh.colors) and np.array_equal(incremental[key].labels,
                                                                                         mesh.labels)


@pytest.mark.parametrize("kernels", ["warp", "eager"])
def test_voxels_below_the_outlier_threshold_and_repeated_views_re_mesh_nothing(kernels):
    frames = _frames(n=1)
    m = _with_min_weight(_mapper(kernels, dtype="float32"), 3.0)
    m.integrate(frames[0])
    assert m.map.n_blocks > 10 and _changed(m) == set()  # new blocks, weight 1 < 3: no mesh can change
    m.integrate(frames[0])
    assert _changed(m) == set()
    m.integrate(frames[0])  # weight 3 reaches the threshold: the surface appears
    third = _changed(m)
    assert len(third) > 0.3 * m.map.n_blocks
    m.integrate(frames[0])  # the same view again: values, colours and labels unchanged
    assert len(_changed(m)) < 0.05 * len(third)
    m.map.mark_all_changed()  # (every touched block, as before this rule)
    m.refresh_mesh()
    assert m.mesh.chunks()  # the view does hold a surface


def test_a_loaded_map_is_meshed_whole(tmp_path):
    m = _mapper("warp")
    for f in _frames(n=2):
        m.integrate(f)
    m.save(tmp_path / "map.npz")
    again = _mapper("warp")
    again.load(tmp_path / "map.npz")
    assert np.array_equal(again.extract_mesh().vertices, m.extract_mesh().vertices)
    assert sum(c.n_vertices for c in again.chunk_meshes().values()) == sum(c.n_vertices
                                                                            for c in m.chunk_meshes().values())


def test_chunk_volumes_hold_exactly_the_map_voxels_they_cover():
    """The mesher gathers a chunk's (C+1)^3 volume straight from the blocks it covers (its own and
    one voxel layer of its neighbours); it must equal reading those voxels one by one. A chunk
    whose observed voxels are all on one side of zero has no surface: it gets the one-voxel
    volume that meshes to nothing, and exactly those chunks do."""
    import torch

    from jointfusion_ros.core.meshing import _NO_SURFACE

    m = _mapper("warp")
    for f in _frames(n=2):
        m.integrate(f)
    mesher = m.mesher
    chunks = mesher.chunks_of_blocks(m.map.block_coords[m.map.active_slots()])
    c = mesher.chunk_voxels + 1
    x = torch.arange(c)
    grid = torch.stack(torch.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)
    held = culled = 0
    for key, vol in mesher.volumes(chunks):
        coords = grid + torch.tensor(key) * mesher.chunk_voxels
        ref = m.map.read_voxels(coords)
        values = ref.values.numpy().reshape(c, c, c).copy()
        values[values == 0.0] = 1e-6 * m.config.map.truncation_m  # (the mesher's exact-zero rule)
        weights = ref.weights.numpy().reshape(c, c, c)
        valid = (weights > 0) & (weights >= m.config.mesh.min_weight)
        if not ((values[valid] < 0).any() and (values[valid] > 0).any()):
            assert vol is _NO_SURFACE, key
            assert mesher.mesh_volumes([(key, vol)])[key].n_faces == 0
            culled += 1
            continue
        held += 1
        assert np.array_equal(vol.values, values), key
        assert np.array_equal(vol.labels, ref.labels.numpy().reshape(c, c, c)), key
        assert np.array_equal(vol.valid, valid), key
    assert held > 0 and culled > 0, (held, culled)


@pytest.mark.parametrize("band", [(0.05, 0.1, 1.8, 0.5), (0.03, 0.4, 0.9, 1.5), (0.1, -1.0, 5.0, 0.0)])
def test_the_occupancy_grid_equals_the_voxel_by_voxel_reference(band):
    from jointfusion_ros.core.occupancy import occupancy_grid
    from jointfusion_ros.core.reference import occupancy_grid_reference

    m = _mapper("warp")
    for f in _frames(n=3):
        m.integrate(f)
    fast, slow = occupancy_grid(m.map, *band), occupancy_grid_reference(m.map, *band)
    assert np.array_equal(fast.cells, slow.cells) and fast.origin_xy_m == slow.origin_xy_m
    assert (fast.cells == 100).sum() > 10 and (fast.cells == 0).sum() > 10


def test_the_occupancy_snapshot_copies_values_in_the_storage_dtype():
    """The copy taken under the node's lock keeps float16 values (half the bytes); the grid from
    it equals the grid from float32 copies, the voxel-by-voxel reference's."""
    import torch

    from jointfusion_ros.core.occupancy import OccupancySnapshot, occupancy_grid_from, occupancy_snapshot

    m = _mapper("warp")
    for f in _frames(n=3):
        m.integrate(f)
    snap = occupancy_snapshot(m.map, 0.1, 1.8)
    assert m.map.values.dtype == torch.float16 and snap.values.dtype == torch.float16
    wide = OccupancySnapshot(snap.coords, snap.values.float(), snap.weights, snap.voxel_size_m, 0.1, 1.8)
    a, b = occupancy_grid_from(snap, 0.05, 0.5), occupancy_grid_from(wide, 0.05, 0.5)
    assert np.array_equal(a.cells, b.cells) and (a.cells == 100).sum() > 10


def test_a_chunk_limit_meshes_the_oldest_changes_first_and_catches_up():
    """`copy_dirty(max_chunks)` bounds a refresh; the chunks left wait in the backlog, changed
    longest ago first, and later refreshes reach the mesh a full refresh makes."""
    m, twin = (_with_min_weight(_mapper("warp"), 0.5) for _ in range(2))
    frames = _frames(n=4)
    m.integrate(frames[0])
    twin.integrate(frames[0])
    order = [key for key, _ in twin.mesh.copy_dirty(twin.map).volumes]  # everything, unlimited
    first = m.mesh.copy_dirty(m.map, max_chunks=3)  # the first frame's chunks: 3 now, the rest wait
    m.mesh.install(first, m.mesh.build(first))
    waiting = m.mesh.backlog
    assert [key for key, _ in first.volumes] == order[:3] and waiting == len(order) - 3 > 0
    m.integrate(frames[1])
    second = m.mesh.copy_dirty(m.map, max_chunks=waiting)  # exactly the first frame's leftovers
    assert [key for key, _ in second.volumes] == order[3:]
    assert m.mesh.backlog > 0  # the second frame's new chunks wait behind them
    m.mesh.install(second, m.mesh.build(second))
    for f in frames[2:]:
        m.integrate(f)
    while True:  # small refreshes until the backlog is empty
        job = m.mesh.copy_dirty(m.map, max_chunks=5)
        m.mesh.install(job, m.mesh.build(job))
        if m.mesh.backlog == 0:
            break
    limited = m.mesh.chunks()
    m.mesh.clear()
    m.map.mark_all_changed()
    m.refresh_mesh()
    full = m.mesh.chunks()
    assert set(limited) == set(full)
    for key, mesh in full.items():
        assert np.array_equal(limited[key].vertices, mesh.vertices), key
    m.integrate(frames[0])
    m.mesh.copy_dirty(m.map, max_chunks=1)
    m.reset()  # a reset forgets the backlog with the map
    assert m.mesh.backlog == 0


class _Publisher:
    """A stand-in for the rclpy publisher of `~/mesh`: its matched subscribers, what it was sent."""

    def __init__(self, subscribers: int = 1) -> None:
        self.subscribers, self.sent = subscribers, []

    def get_subscription_count(self) -> int:
        return self.subscribers

    def publish(self, raw) -> None:  # noqa: ANN001
        self.sent.append(raw)


def test_the_marker_stream_keeps_each_refresh_within_its_budget():
    """The node's mesh stream measures the CPU time per chunk and then meshes only the chunks its
    budget affords; everything still reaches the subscribers over the next refreshes."""
    import threading

    from jointfusion_ros.ros.mesh_publisher import PRIOR_MS_PER_CHUNK, MeshPublisher

    m = _with_min_weight(_mapper("warp"), 0.5)
    lock = threading.Lock()
    unbounded = MeshPublisher(_Publisher(), "map")
    stream = MeshPublisher(_Publisher(), "map", budget_ms=1e-9)
    frames = _frames(n=3)
    m.integrate(frames[0])
    # no measurement yet: the prior cost bounds the first refresh (it would take all, however many)
    assert stream.chunk_limit() == 1 and unbounded.chunk_limit() is None
    assert MeshPublisher(_Publisher(), "map", budget_ms=250.0).chunk_limit() == int(250.0 / PRIOR_MS_PER_CHUNK)
    sizes, build = [], m.mesh.build
    m.mesh.build = lambda job: (sizes.append(len(job.volumes)), build(job))[1]
    stream.publish(m, lock, 1)
    assert sizes == [1] and m.mesh.backlog > 0
    assert stream.ms_per_chunk > 0 and stream.chunk_limit() == 1 and unbounded.chunk_limit() is None
    sizes.clear()
    m.integrate(frames[1])
    stream.publish(m, lock, 2)
    assert sizes == [1] and m.mesh.backlog > 0  # one chunk meshed, the rest wait
    n = 0
    while m.mesh.backlog and n < 10_000:
        stream.publish(m, lock, 3 + n)
        n += 1
    assert m.mesh.backlog == 0


def test_the_marker_stream_meshes_nothing_without_subscribers_and_resends_all_to_the_first():
    import threading

    from jointfusion_ros.ros.mesh_publisher import MeshPublisher

    m = _with_min_weight(_mapper("warp"), 0.5)
    lock = threading.Lock()
    idle, watched = MeshPublisher(_Publisher(0), "map"), MeshPublisher(_Publisher(1), "map")
    built = []
    build = m.mesh.build
    m.mesh.build = lambda job: (built.append(len(job.volumes)), build(job))[1]
    frames = _frames(n=3)
    m.integrate(frames[0])
    assert idle.publish(m, lock, 1) == 0 and idle.publisher.sent == [] and built == []  # no marching cubes
    m.integrate(frames[1])
    sent = watched.publish(m, lock, 2)  # everything so far
    m.integrate(frames[2])
    sent_next = watched.publish(m, lock, 3)  # the third frame's chunks only
    assert 0 < sent_next and built
    assert idle.publish(m, lock, 4) == 0 and idle.publisher.sent == []
    idle.publisher.subscribers = 1  # a first subscriber: the whole mesh, as one resend
    n_all = len(m.mesh.chunks())
    assert idle.publish(m, lock, 5) == n_all and len(idle.publisher.sent) == 1
    assert n_all >= sent > 0


@pytest.mark.parametrize("extent_m, quantum", [(4.0, 4e-6), (1e9, 1e-3)])  # an int64 key; rows, where keys overflow
def test_welding_merges_the_vertices_chunk_borders_duplicate(extent_m, quantum):
    from jointfusion_ros.core.meshing import Mesh

    rng = np.random.default_rng(0)
    v = (rng.random((300, 3)) * extent_m).astype(np.float64)
    dup = rng.integers(0, 300, 200)
    vertices = np.concatenate([v, v[dup]])  # (neighbouring chunks compute a border vertex alike)
    faces = rng.integers(0, 500, (400, 3)).astype(np.int32)
    n = len(vertices)
    mesh = Mesh(vertices, faces, rng.integers(0, 255, (n, 3)).astype(np.uint8), rng.integers(0, 20, n).astype(np.int16),
                rng.random(n).astype(np.float32))
    welded = mesh.welded(quantum)
    # reference: a vertex is the first of its rounded position (rows compared as tuples)
    q = [tuple(r) for r in np.round(vertices / quantum).astype(np.int64)]
    firsts = {}
    for i, r in enumerate(q):
        firsts.setdefault(r, i)
    order = sorted(firsts.values(), key=lambda i: q[i])
    assert len(welded.vertices) == 300 and np.array_equal(welded.vertices, vertices[order])
    index = {q[i]: j for j, i in enumerate(order)}
    ref = np.array([[index[q[i]] for i in f] for f in faces])
    ref = ref[(ref[:, 0] != ref[:, 1]) & (ref[:, 1] != ref[:, 2]) & (ref[:, 0] != ref[:, 2])]
    assert np.array_equal(welded.faces, ref) and np.array_equal(welded.labels, mesh.labels[order])

"""The device block cache (`DeviceBlockCache`, host storage on CUDA), run with CPU lines.

A CPU map with a cache attached takes the cached path of the kernels (the lines are the kernels'
storage, misses copied in, dirty lines written back on eviction or when the host storage is
read), so these tests check, on a CPU-only machine, that a cached map is the same map, bit for
bit, as one integrated in place: every fusion path, a cache smaller than the map (LRU eviction),
a frame larger than the cache (the per-frame copy fallback), the map's own memory budget (freed
slots reused), host reads in between (meshing, saving) and the eager path.
"""

import numpy as np
import pytest
import torch
from test_kernels import _assert_same_maps
from test_kernels import _frames as kernel_frames

from jointfusion_ros.core import IntegratorConfig, MapConfig, Mapper, MapperConfig
from jointfusion_ros.core.device_cache import FIELDS, DeviceBlockCache
from jointfusion_ros.core.fusion import NetworkFusion, ProjectiveSdfNet
from jointfusion_ros.resources import load_label_map

LM = load_label_map()


def _frames(n=6):
    return kernel_frames(n, width=48, height=36, seed=1)


def _mapper(path="projective", kernels="warp", max_blocks=400_000, cache_blocks=0):
    cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, max_blocks=max_blocks),
                       integrator=IntegratorConfig(kernels=kernels,
                                                   classic_mode="ray_splat" if path == "ray_splat" else "projective"))
    fusion = NetworkFusion(ProjectiveSdfNet(9, 0.02, 0.08), 9, 7) if path == "learned" else None
    m = Mapper(cfg, LM, fusion=fusion)
    if cache_blocks:
        m.map.enable_device_cache(cache_blocks)
    return m


@pytest.mark.parametrize("path", ["projective", "ray_splat", "learned"])
def test_a_cached_map_is_the_map_integrated_in_place(path):
    frames = _frames()
    probe = _mapper(path)
    for f in frames:
        probe.integrate(f)
    plain = _mapper(path)
    cached = _mapper(path, cache_blocks=max(64, probe.map.n_blocks // 2))  # smaller than the map: LRU evictions
    for i, f in enumerate(frames):
        plain.integrate(f)
        r = cached.integrate(f)
        assert r.n_blocks_touched <= cached.map.cache.n_lines
        if i == 2:  # a host read in between (the mesh) flushes the dirty lines
            assert cached.map.cache.n_dirty > 0
            assert np.array_equal(plain.extract_mesh().vertices, cached.extract_mesh().vertices)
            assert cached.map.cache.n_dirty == 0
    stats = cached.map.cache.stats
    assert stats.hits > 0 and stats.misses > 0 and stats.evicted > 0 and stats.written_back > 0
    _assert_same_maps(plain, cached)
    mesh = cached.extract_mesh()
    assert len(mesh.faces) > 100 and np.array_equal(plain.extract_mesh().vertices, mesh.vertices)


def test_a_frame_larger_than_the_cache_is_copied_and_stays_identical():
    frames = _frames(3)
    plain, cached = _mapper("learned"), _mapper("learned", cache_blocks=4)
    for f in frames:
        plain.integrate(f)
        assert cached.integrate(f).n_blocks_touched > 4
    assert cached.map.cache.stats.misses == 0  # every frame took the copy path
    _assert_same_maps(plain, cached)


def test_the_memory_budget_reuses_slots_without_stale_lines(tmp_path):
    """Map eviction frees slots whose lines the cache must forget: new blocks in those slots start
    empty, not with the evicted block's cached voxels; saving reads the current voxels."""
    frames = _frames(6)
    plain = _mapper("projective", max_blocks=700)
    cached = _mapper("projective", max_blocks=700, cache_blocks=1024)
    evicted = 0
    for f in frames:
        plain.integrate(f)
        evicted += cached.integrate(f).n_blocks_evicted
    assert evicted > 0
    _assert_same_maps(plain, cached)
    plain.save(tmp_path / "plain.npz")
    cached.save(tmp_path / "cached.npz")
    a, b = np.load(tmp_path / "plain.npz"), np.load(tmp_path / "cached.npz")
    for key in ("block_coords", *FIELDS):
        assert np.array_equal(a[key], b[key]), key


def test_the_eager_path_and_a_reset_see_the_cached_voxels():
    frames = _frames(4)
    plain = _mapper("projective")
    cached = _mapper("projective", cache_blocks=4096)
    for f in frames[:2]:
        plain.integrate(f)
        cached.integrate(f)
    cached.integrator.config = IntegratorConfig(kernels="eager")  # reads and writes the host storage
    cached.integrator._kernels = None
    plain.integrator.config = IntegratorConfig(kernels="eager")
    plain.integrator._kernels = None
    for f in frames[2:]:
        plain.integrate(f)
        cached.integrate(f)
    _assert_same_maps(plain, cached)
    cached.reset()
    assert cached.map.cache.n_dirty == 0 and int((cached.map.cache.line_slot >= 0).sum()) == 0


def test_lines_are_evicted_least_recently_used_and_written_back():
    host = {"values": torch.zeros(10, 8), "weights": torch.zeros(10, 8), "colors": torch.zeros(10, 8, 3, dtype=torch.uint8),
            "labels": torch.zeros(10, 8, dtype=torch.int16), "scores": torch.zeros(10, 8)}
    cache = DeviceBlockCache(3, host, torch.device("cpu"))
    a = cache.acquire(host, torch.tensor([0, 1]))
    cache.lines["values"][a.long()] = torch.tensor([[1.0] * 8, [2.0] * 8])
    cache.mark_dirty(a)
    cache.acquire(host, torch.tensor([2]))  # slot 2 fills the last free line
    cache.acquire(host, torch.tensor([1]))  # slot 1 used again: slot 0 is now the oldest
    assert host["values"][0, 0] == 0.0  # not written back yet
    cache.acquire(host, torch.tensor([3]))  # evicts slot 0 (least recently used), dirty: written back
    assert host["values"][0, 0] == 1.0 and host["values"][1, 0] == 0.0
    assert cache.slot_line[0] == -1 and cache.slot_line[1] >= 0 and cache.slot_line[3] >= 0
    assert cache.stats.evicted == 1 and cache.stats.written_back == 1
    assert cache.write_back(host) == 1 and host["values"][1, 0] == 2.0  # slot 1's line, still cached
    assert cache.acquire(host, torch.tensor([0, 1, 2, 3])) is None  # more than the cache holds
    cache.drop(torch.tensor([1]))
    assert cache.slot_line[1] == -1
    with pytest.raises(ValueError, match="at least one line"):
        DeviceBlockCache(0, host, torch.device("cpu"))

"""Extraction and integration: the per-frame read and write of the block map, as compiled kernels.

Per frame: the valid depth pixels become world rays and T samples per ray (`geometry`); one
kernel marks every block holding a trilinear corner of a sample in a dense table over the frame's
block bounding box; the blocks are allocated (`BlockMap.allocate`) and the table maps each to its
row in the frame. Then, by fusion mode:

- learned (and ray-splat classic): extraction reads the trilinear value and weight of every
  sample, the fusion strategy makes observations, the splat sends every sample to its 8 corners
  (weight, weight x observation, colour and the best label key in the label band), and an apply
  step runs `V <- (W V + sum w v) / (W + sum w)`, `W <- min(W + sum w, max_weight)` and the label
  rule on the voxels it touched. On CUDA one kernel splats into per-row accumulators and one pass
  applies them. On the CPU the splat runs binned by block (`splat_kernels.py`): the marking
  counts every ray into the bins of the blocks its samples reach, extraction files it there,
  and one kernel splats and applies block by block in a scratch block that stays in cache (same
  bits);
- projective classic: one kernel projects every voxel of the frame's blocks into the depth image
  and updates it in place, each observation of the fusion's `observation_weight` (1, or the
  share of a learned-plus-classic blend, which `Mapper` runs as a second pass of the frame).

The support filter of projective fusion and the rays are kernels too
(`projective_kernels.py`). The kernels (NVIDIA Warp) read and write the map's flat storage where it lives on
the compute device; with CUDA and host storage the frame's blocks travel to the device and back.
`IntegratorConfig.kernels = "eager"` runs the PyTorch reference (`eager.py`) instead.
"""

from __future__ import annotations

import logging
import os
import time

import torch

from jointfusion_ros.core import kernel_runtime as kr
from jointfusion_ros.core.binned_splat import INDEX_MAX, BinnedSplat, Bins, entries_fit, ray_bounds
from jointfusion_ros.core.block_map import BlockMap
from jointfusion_ros.core.config import IntegratorConfig
from jointfusion_ros.core.eager import EagerIntegrator, floor_div
from jointfusion_ros.core.frame import Frame, IntegrationResult, StageTimings
from jointfusion_ros.core.frame_work import (Accumulators, FrameBlocks, FrameSamples, FrameStore, WorkBuffers,
                                             block_shift)
from jointfusion_ros.core.fusion import Fusion, FusionInputs
from jointfusion_ros.core.geometry import SUPPORT_MAX_REL_DIFF, Rays, incidence_cosines, intrinsics64, valid_pixel_index
from jointfusion_ros.core.integration_parts import (ProjectiveCamera, fusion_input, inputs_from_images,
                                                    integration_result, label_keys, profile_centres, profile_window,
                                                    ray_scales)

_LOG = logging.getLogger(__name__)

# Largest dense block table per frame (int32 entries): 2**25 is a 128 MiB table, a 32 m cube of
# 8 cm blocks. A frame whose blocks span more is integrated by the eager path.
DENSE_TABLE_MAX = 1 << 25


class Integrator:
    """Runs extraction, fusion and integration of one frame against a `BlockMap`.

    Args:
        block_map: the map.
        config: ray window, depth range, label rule and kernel backend.
        label_band_vox: samples (ray-splat) or voxels (projective) within this many voxels of the
            measured depth update labels and colours (the geometry window is wider; labelling free
            space in front of a surface would overwrite thin objects there).
    """

    def __init__(self, block_map: BlockMap, config: IntegratorConfig, label_band_vox: float = 2.0) -> None:
        self.map = block_map
        self.config = config
        self.label_band_vox = label_band_vox
        self.eager = EagerIntegrator(block_map, config, label_band_vox)
        self._acc = Accumulators(block_map.compute_device)
        self._kernels = None
        self._warned_fallback = False
        self._row_changed = torch.zeros(0, dtype=torch.int32, device=block_map.compute_device)  # per frame block
        self._threads = config.kernel_threads or (os.cpu_count() or 1)
        if config.kernels == "warp":
            cap = block_map.config.max_blocks * block_map.config.voxels_per_block * 3
            if cap > INDEX_MAX:
                raise ValueError(f"max_blocks {block_map.config.max_blocks} is too large for the kernels "
                                 f"(at most {INDEX_MAX // (3 * block_map.config.voxels_per_block)} blocks "
                                 f"of {block_map.config.block_size}^3 voxels)")
            self._kernels = kr.kernels_module()
            self._projective = kr.projective_kernels_module()
        self._buffers = WorkBuffers(block_map.compute_device)
        # on the CPU the splat runs binned by block (`splat_kernels`); False keeps the CUDA layout
        # (per-row accumulators, then the apply pass) there too, as the tests do
        self.binned_splat = block_map.compute_device.type == "cpu" and self._kernels is not None
        self._bin_splat = BinnedSplat(self._threads, self._buffers) if self.binned_splat else None

    def warm_up(self) -> None:
        """Load (or compile, the first time on a machine) the kernels for the compute device."""
        if self._kernels is not None:
            kr.warm_up(self.map.compute_device)

    def integrate(self, frame: Frame, fusion: Fusion) -> IntegrationResult:
        """Fuse one frame into the map (see the module docstring)."""
        if self.map.geometry_only:  # no colour or label fields (the kernels would write past them); the
            frame = frame.depth_only()  # eager path, and its fallback below, get the stripped frame too
        if self._kernels is None:
            return self.eager.integrate(frame, fusion)
        mcfg = self.map.config
        dev = self.map.compute_device
        t0 = time.perf_counter()
        given = frame  # the eager fallback below transforms the frame itself
        frame = self._fusion_input(frame, fusion)
        rays = self._rays(frame)
        if rays.n == 0:
            return IntegrationResult(frame.stamp_ns, 0, 0, 0, 0, self.map.n_blocks, StageTimings())
        offsets = fusion.offsets_vox.to(dev, torch.float32).contiguous()
        # the kernels make every sample `centres[ray] + offsets[s] * dirs[ray]` themselves (the
        # float32 operations of `geometry.sample_points_vox`): no (rays x samples x 3) tensor
        samples = FrameSamples.of(rays, offsets, mcfg.voxel_size_m)
        t1 = time.perf_counter()

        binned = (not fusion.projective and self.config.splat_weight != "projective"
                  and self._use_binned(rays.n, fusion.n_integrate))
        blocks, table_counts = self._mark_blocks(samples, not fusion.projective, fusion.n_integrate if binned else 0)
        if blocks is None:
            if not self._warned_fallback:
                _LOG.warning("a frame's blocks span more than %d table entries: integrating it eagerly "
                             "(slower); a smaller max_depth_m or larger voxels avoid this", DENSE_TABLE_MAX)
                self._warned_fallback = True
            return self.eager.integrate(given, fusion)
        alloc = self.map.allocate(blocks.coords, rays.origin_W)
        ok = alloc.slots >= 0
        refused = not bool(ok.all())
        if table_counts is not None:  # the bins' sizes by row; a refused block has no row: recount
            table_counts = None if refused else table_counts[:, blocks.lin]
        blocks.lin, blocks.coords = blocks.lin[ok], blocks.coords[ok]
        blocks.slots = alloc.slots[ok].to(torch.int32)
        if not fusion.projective:  # the samples find their blocks' rows here; projective kernels walk the rows
            blocks.table.fill_(-1)
            blocks.table[blocks.lin] = torch.arange(blocks.n_rows, dtype=torch.int32, device=dev)
        store = FrameStore.open(self.map, blocks.slots)
        if self._row_changed.shape[0] < blocks.n_rows or self._row_changed.device != dev:
            self._row_changed = torch.zeros(max(blocks.n_rows, 2 * self._row_changed.shape[0]), dtype=torch.int32,
                                            device=dev)
        self._row_changed.zero_()
        t2 = time.perf_counter()

        try:
            if fusion.projective:
                t3 = t4 = t2
                self._integrate_projective(frame, blocks, store, fusion.observation_weight)
            else:
                inputs = None
                bins = (self._bin_splat.bins(samples, fusion.n_integrate, self._table_args(blocks), blocks.n_rows,
                                             table_counts, refused) if binned else None)
                if fusion.needs_extraction:
                    inputs = self._extract(frame, rays, samples, blocks, store, bins)
                t3 = time.perf_counter()
                cos = incidence_cosines(frame.depth_m, frame.K, rays) if fusion.needs_incidence else None
                observed = fusion.observe(rays.n, inputs, cos)
                obs = observed.values.to(dev, torch.float32).contiguous()
                t4 = time.perf_counter()
                if self.config.splat_weight == "projective":  # weight 1 per voxel: confidences unused
                    self._integrate_profiles(frame, rays, offsets[:fusion.n_integrate], obs, blocks, store)
                else:
                    self._splat_and_apply(frame, rays, samples, fusion.n_integrate, obs, blocks, store, bins,
                                          observed.ray_weights)
        except BaseException:
            self._acc.discard()
            if self._bin_splat is not None:
                self._bin_splat.discard()
            if store.lines is not None:  # as in place: what the kernels wrote stays (and reaches the host)
                self.map.cache.mark_dirty(store.lines)
            raise
        store.close(self.map)
        self.map.mark_changed(blocks.slots.to(torch.int64)[self._row_changed[: blocks.n_rows].bool()])
        t5 = time.perf_counter()
        return integration_result(frame, rays.n, blocks.n_rows, alloc.n_new, alloc.n_evicted, self.map.n_blocks,
                                  (t0, t1, t2, t3, t4, t5))

    # ------------------------------------------------------------------ stages
    def _fusion_input(self, frame: Frame, fusion: Fusion) -> Frame:
        """`integration_parts.fusion_input`, with the support filter of projective fusion as a kernel."""
        min_support = self.config.classic_min_support
        if not fusion.projective or min_support == 0:
            return fusion_input(frame, fusion, self.config)
        dev = self.map.compute_device
        depth = frame.depth_m.to(dev, torch.float32).contiguous()  # (H, W): a Frame checks it
        out = torch.empty_like(depth)
        h, w = depth.shape
        kr.launch(self._projective.support_filter, h * w, kr.items_per_thread(dev, w),
                  [depth.reshape(-1), w, h, min_support, SUPPORT_MAX_REL_DIFF, out.reshape(-1)], dev, self._threads)
        return frame.with_depth(out)

    def _rays(self, frame: Frame) -> Rays:
        """`geometry.rays_from_depth` (the same bits), the rays made by a kernel."""
        cfg, dev = self.config, self.map.compute_device
        depth = frame.depth_m.to(dev, torch.float32).contiguous()
        pixel_index = valid_pixel_index(depth, cfg.min_depth_m, cfg.max_depth_m)
        n = int(pixel_index.shape[0])
        points = torch.empty((n, 3), dtype=torch.float32, device=dev)
        dirs = torch.empty((n, 3), dtype=torch.float32, device=dev)
        T = frame.T_W_C.to("cpu", torch.float64)
        wp = kr.warp_module()
        R = wp.mat33d(*T[:3, :3].reshape(-1).tolist())
        kr.launch(self._projective.rays_from_pixels, n, kr.items_per_thread(dev, 256),
                  [pixel_index, depth.reshape(-1), frame.width, *intrinsics64(frame.K), R,
                   wp.vec3d(*T[:3, 3].tolist()), wp.from_torch(points, dtype=wp.vec3), wp.from_torch(dirs, dtype=wp.vec3)],
                  dev, self._threads)
        return Rays(pixel_index=pixel_index, points_W=points, dirs_W=dirs, origin_W=T[:3, 3].to(dev, torch.float32))

    def _mark_blocks(self, samples: FrameSamples, apron: bool, n_count: int = 0
                     ) -> tuple[FrameBlocks | None, torch.Tensor | None]:
        """Every block holding a trilinear corner of a sample (`apron=False`: a sample, enough
        for projective fusion), in packed-key order (the table index runs x, y, z like the packed
        key), or None when the box exceeds the table limit; with `n_count` > 0 also the binned
        splat's (runs, table entries) bin sizes for the first `n_count` samples of every ray."""
        b = self.map.config.block_size
        centres, dirs, offsets = samples.centres, samples.dirs, samples.offsets
        dev = centres.device
        # samples are monotonic along each ray: the box of the first and last
        low, high = torch.aminmax(torch.cat([centres + offsets[0] * dirs, centres + offsets[-1] * dirs]), dim=0)
        lo_t = floor_div(torch.floor(low).to(torch.int64), b)
        hi_t = floor_div(torch.floor(high).to(torch.int64) + 1, b)
        lo = tuple(int(v) for v in lo_t.tolist())
        dims = tuple(int(v) for v in (hi_t - lo_t + 1).tolist())
        n_table = dims[0] * dims[1] * dims[2]
        if n_table > DENSE_TABLE_MAX:
            return None, None
        table = self._buffers.get("table", n_table, torch.int32).zero_()
        n, t = samples.n_rays, samples.n_samples
        wp = kr.warp_module()
        args = [*samples.args(), int(apron), b, block_shift(b), wp.vec3i(*lo), wp.vec3i(*dims), table]
        counts = None
        if n_count > 0:
            runs = self._bin_splat.runs(n)
            counts = self._buffers.get("table_counts", runs * n_table, torch.int32).zero_()
            kr.launch_runs(self._kernels.mark_blocks, ray_bounds(n, runs, t), t,
                           [*args, n_count, n_table, counts])
            counts = counts.view(runs, n_table)
        else:
            kr.launch(self._kernels.mark_blocks, n * t, kr.items_per_thread(dev, t),
                      [0, *args, 0, 0, table], dev, self._threads)
        lin = torch.nonzero(table, as_tuple=True)[0]
        lo_d = torch.tensor(lo, dtype=torch.int64, device=dev)
        coords = torch.stack([lin // (dims[1] * dims[2]), (lin // dims[2]) % dims[1], lin % dims[2]], dim=1) + lo_d
        return FrameBlocks(lo, dims, table, lin, coords, torch.zeros(0, dtype=torch.int32, device=dev)), counts

    def _table_args(self, blocks: FrameBlocks) -> list:
        wp = kr.warp_module()
        b = self.map.config.block_size
        return [b, block_shift(b), wp.vec3i(*blocks.lo), wp.vec3i(*blocks.dims), blocks.table]

    def _extract(self, frame: Frame, rays: Rays, samples: FrameSamples, blocks: FrameBlocks, store: FrameStore,
                 bins: Bins | None) -> FusionInputs:
        """The samples' trilinear values and weights; with `bins` it also files the samples into
        the binned splat's bins (in the marking's runs of rays)."""
        k = self._kernels
        dev = samples.centres.device
        n, t = samples.n_rays, samples.n_samples
        hw = frame.height * frame.width  # the kernel writes the network's images in place
        values = torch.full((hw, t), self.map.config.truncation_m, device=dev)
        weights = torch.zeros((hw, t), device=dev)
        common = [*samples.args(), *self._table_args(blocks), store.row_slot, store.values, store.weights,
                  self.map.config.truncation_m, rays.pixel_index.to(torch.int32), values.view(-1), weights.view(-1)]
        if bins is not None:
            kr.launch_runs(k.extract_samples, ray_bounds(n, bins.runs, t), t,
                           [*common, bins.n_int, bins.t_bits, blocks.n_rows, bins.cursors.view(-1), bins.entries])
            bins.filled = True
        else:
            none = torch.zeros(1, dtype=torch.int32, device=dev)
            kr.launch(k.extract_samples, n * t, kr.items_per_thread(dev, t), [0, *common, 0, 0, 0, none, none], dev,
                      self._threads)
        return inputs_from_images(frame, rays, values, weights)

    def _splat_and_apply(self, frame: Frame, rays: Rays, samples: FrameSamples, n_int: int, obs: torch.Tensor,
                         blocks: FrameBlocks, store: FrameStore, bins: Bins | None,
                         ray_weights: torch.Tensor | None = None) -> None:
        """The ray-splat integration of `obs` (N, n_int), each ray's weights times its
        `ray_weights` where given: binned by block where `bins` are given (the CPU), else through
        the per-row accumulators (CUDA's layout)."""
        k = self._kernels
        dev = samples.centres.device
        n, offsets = samples.n_rays, samples.offsets
        if obs.shape != (n, n_int):
            raise ValueError(f"observations have shape {tuple(obs.shape)}, expected {(n, n_int)}")
        has_color, has_labels = frame.rgb is not None, frame.labels is not None
        rgb = (frame.rgb.to(dev).reshape(-1, 3)[rays.pixel_index].to(torch.float32).reshape(-1)
               if has_color else torch.zeros(1, device=dev))
        key = (label_keys(frame.labels.to(dev).reshape(-1)[rays.pixel_index],
                          frame.confidence.to(dev).reshape(-1)[rays.pixel_index])
               if has_labels else torch.zeros(1, dtype=torch.int64, device=dev))
        band = (offsets[:n_int].abs() <= self.label_band_vox).to(torch.int32)
        # `kernels.ray_weight`: 0 unit, 1 one factor per ray (density, or any confidences), 2 one per frame
        has_scale = 1 if ray_weights is not None else {"density": 1, "frame": 2}.get(self.config.splat_weight, 0)
        scale = ray_scales(frame, rays, self.map.config.voxel_size_m, self.config.splat_weight, ray_weights)
        scale = torch.zeros(1, device=dev) if scale is None else scale[:1].contiguous() if has_scale == 2 else scale
        nv = self.map.config.voxels_per_block
        cfg = self.config
        label_args = [self.map.config.max_weight, int(cfg.label_update == "vote"), cfg.label_score_max]
        if bins is not None:  # the CPU's binned splat (`integrate` made the bins)
            self._bin_splat.splat(samples, self._table_args(blocks), blocks, bins,
                                  [obs.reshape(-1), band, int(has_color), rgb, int(has_labels), key, has_scale,
                                   scale], store, label_args, self._dirty_args())
            return
        acc = self._acc.get(blocks.n_rows * nv, has_color, has_labels)
        per = kr.items_per_thread(dev, n_int)
        # corners of different rays collide: the threads split the blocks, not the rays
        kr.launch_partitioned(k.splat_samples, n * n_int, per,
                              [*samples.args(), n_int, *self._table_args(blocks),
                               obs.reshape(-1), band, int(has_color), rgb, int(has_labels), key, has_scale, scale,
                               *acc], dev,
                              self._threads)
        per = kr.items_per_thread(dev, nv)
        kr.launch(k.apply_accumulators, blocks.n_rows * nv, per,
                  [self.map.config.block_size, store.row_slot, store.values, store.weights,
                   store.colors, store.labels, store.scores, *label_args, int(has_color), int(has_labels), *acc,
                   *self._dirty_args()], dev, self._threads)

    def _use_binned(self, n_rays: int, n_int: int) -> bool:
        """Whether this frame's splat runs binned: on the CPU (`binned_splat`), unless its bin
        entries would overflow int32."""
        return self.binned_splat and self._bin_splat is not None and entries_fit(n_rays, n_int)

    def _integrate_profiles(self, frame: Frame, rays: Rays, offsets: torch.Tensor, obs: torch.Tensor,
                            blocks: FrameBlocks, store: FrameStore) -> None:
        mcfg, dev = self.map.config, self.map.compute_device
        wp = kr.warp_module()
        n, n_obs = obs.shape
        cam = ProjectiveCamera.from_frame(frame, mcfg.voxel_size_m)
        first, step = profile_window(offsets)
        ray_of_pixel = torch.full((frame.height * frame.width,), -1, dtype=torch.int32, device=dev)
        ray_of_pixel[rays.pixel_index] = torch.arange(n, dtype=torch.int32, device=dev)
        centres = profile_centres(rays, cam, mcfg.voxel_size_m)
        self._launch_per_voxel(self._projective.integrate_profiles, frame, blocks, store, cam,
                               [ray_of_pixel, wp.from_torch(centres, dtype=wp.vec3),
                                wp.from_torch(rays.dirs_W.contiguous(), dtype=wp.vec3), obs.reshape(-1), n_obs, first,
                                step, mcfg.voxel_size_m, self.label_band_vox])

    def _integrate_projective(self, frame: Frame, blocks: FrameBlocks, store: FrameStore, weight: float) -> None:
        mcfg, cfg = self.map.config, self.config
        cam = ProjectiveCamera.from_frame(frame, mcfg.voxel_size_m)
        self._launch_per_voxel(self._projective.integrate_projective, frame, blocks, store, cam,
                               [frame.depth_m.to(self.map.compute_device).reshape(-1).contiguous(), cfg.min_depth_m,
                                cfg.max_depth_m, mcfg.voxel_size_m, mcfg.truncation_m,
                                self.label_band_vox * mcfg.voxel_size_m, float(weight)])

    def _launch_per_voxel(self, kernel, frame: Frame, blocks: FrameBlocks, store: FrameStore,  # noqa: ANN001
                          cam: ProjectiveCamera, middle: list) -> None:
        """Launch a per-voxel kernel of `projective_kernels` over the frame's blocks: the block and
        camera arguments both kernels take first, the kernel's own `middle` ones, then the storage,
        colour, label and mesh-relevance arguments both take last."""
        wp = kr.warp_module()
        mcfg, cfg = self.map.config, self.config
        dev = self.map.compute_device
        has_color, has_labels = frame.rgb is not None, frame.labels is not None
        rgb = frame.rgb.to(dev).reshape(-1) if has_color else torch.zeros(1, dtype=torch.uint8, device=dev)
        key = (label_keys(frame.labels.to(dev).reshape(-1), frame.confidence.to(dev).reshape(-1))
               if has_labels else torch.zeros(1, dtype=torch.int64, device=dev))
        nv = mcfg.voxels_per_block
        coords = blocks.coords.to(torch.int32).contiguous()
        kr.launch(kernel, blocks.n_rows * nv, kr.items_per_thread(dev, nv),
                  [mcfg.block_size, block_shift(mcfg.block_size), store.row_slot, wp.from_torch(coords, dtype=wp.vec3i),
                   wp.vec3i(*cam.origin_vox), wp.vec3(*cam.origin_frac_m), wp.mat33(*[c for r in cam.R_C_W for c in r]),
                   cam.fx, cam.fy, cam.cx, cam.cy, cam.skew, frame.width, frame.height, *middle, mcfg.max_weight,
                   store.values, store.weights, int(has_color), rgb, store.colors, int(has_labels), key,
                   store.labels, store.scores, int(cfg.label_update == "vote"), cfg.label_score_max,
                   *self._dirty_args()], dev, self._threads)

    def _dirty_args(self) -> list:
        """The kernels' arguments of the mesh-relevance rule (`BlockMap.dirty_rule`)."""
        return [self.map.dirty_min_weight, self.map.dirty_near_m, self._row_changed]



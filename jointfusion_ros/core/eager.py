"""Eager PyTorch extraction and integration: the reference the compiled kernels are tested against.

`jointfusion_ros.core.integrator.Integrator` runs the Warp kernels (`kernels.py`) by default; this
module is the vectorised PyTorch implementation they replaced (selected with
`IntegratorConfig.kernels = "eager"`), itself checked against the slow loops of `reference.py`.

Extraction reads, for every ray sample, the trilinear interpolation of the map's values and
weights. Integration is its exact adjoint: each sample's observation is splatted to the same 8
corners with the same weights into a running weighted average,
`V <- (W V + sum w v) / (W + sum w)`, `W <- min(W + sum w, max_weight)`. Several rays touching a
voxel in one frame are summed (`index_add_`), never raced. The semantic update takes per voxel
the frame's best (confidence, label) (ties between rays: the smaller id wins), then applies the
configured rule (`IntegratorConfig.label_update`): "max" keeps the most confident label (the
frame wins when its confidence is at least the stored score), "vote" a confidence-weighted
running vote.

Speed: all 8 corners of a sample lie in the one-voxel-padded block of its floor voxel, so their
padded indices are the floor voxel's plus 8 constants; a per-frame table maps padded indices to
the working set (apron voxels to the neighbour blocks), so each sample needs one block lookup.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from jointfusion_ros.core.block_map import BlockMap, WorkingSet, pack_block_keys, unpack_block_keys
from jointfusion_ros.core.config import IntegratorConfig
from jointfusion_ros.core.frame import Frame, IntegrationResult, StageTimings
from jointfusion_ros.core.fusion import Fusion, FusionInputs
from jointfusion_ros.core.geometry import Rays, incidence_cosines, rays_from_depth, sample_points_vox
from jointfusion_ros.core.integration_parts import (LABEL_TOUCH_MIN_WEIGHT, ProjectiveCamera, apply_label_rule,
                                                    fusion_input, image_inputs, integration_result, label_keys,
                                                    profile_centres, profile_window, ray_scales)

_DENSE_TABLE_MAX = 1 << 24
# Apron directions (dx, dy, dz) != 0 with entries in {0, 1}.
_APRON_DIRS = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1) if dx or dy or dz]


def floor_div(x: torch.Tensor, d: int) -> torch.Tensor:
    """Integer floor division (an arithmetic shift when d is a power of two: much faster)."""
    if d & (d - 1) == 0:
        return x >> (d.bit_length() - 1)
    return torch.div(x, d, rounding_mode="floor")


def corner_blocks(points_vox: torch.Tensor, block_size: int, apron: bool = True) -> torch.Tensor:
    """Unique blocks holding any trilinear corner of the (..., 3) samples (with `apron=False`:
    only the samples' own voxels, as projective fusion needs), sorted by packed key.

    Returns:
        (M, 3) int64 block coordinates.
    """
    base = torch.floor(points_vox.reshape(-1, 3)).to(torch.int64)
    lo_blocks = floor_div(base, block_size)
    hi_blocks = floor_div(base + 1, block_size)
    lo = lo_blocks.amin(dim=0)
    dims = (hi_blocks.amax(dim=0) - lo + 1).tolist()
    if dims[0] * dims[1] * dims[2] <= _DENSE_TABLE_MAX:
        marks = torch.zeros(dims[0] * dims[1] * dims[2], dtype=torch.bool, device=base.device)
        rel = lo_blocks - lo
        lin = (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]
        marks[lin] = True
        # corners spill into the +x/+y/+z neighbours only from a block's last voxel layer
        edge = lo_blocks != hi_blocks
        for d in _APRON_DIRS if apron else ():
            sel = torch.ones_like(lin, dtype=torch.bool)
            for axis in range(3):
                if d[axis]:
                    sel &= edge[:, axis]
            marks[lin[sel] + (d[0] * dims[1] + d[1]) * dims[2] + d[2]] = True
        lin = torch.nonzero(marks, as_tuple=False).squeeze(1)
        coords = torch.stack([lin // (dims[1] * dims[2]), (lin // dims[2]) % dims[1], lin % dims[2]], dim=1) + lo
        return coords[torch.argsort(pack_block_keys(coords))]
    if not apron:
        return unpack_block_keys(torch.unique(pack_block_keys(lo_blocks)))
    blocks = (lo_blocks, hi_blocks)
    keys = [
        torch.unique(pack_block_keys(torch.stack([blocks[dx][:, 0], blocks[dy][:, 1], blocks[dz][:, 2]], dim=1)))
        for dx in (0, 1)
        for dy in (0, 1)
        for dz in (0, 1)
    ]
    return unpack_block_keys(torch.unique(torch.cat(keys)))


class PaddedLayout:
    """Working-set rows (padded blocks) and the lookups between samples, rows and neighbours.

    Args:
        coords: (R, 3) block coordinates of the working-set rows, sorted by packed key.
        block_size: B; a padded row holds (B + 1)**3 voxels.
    """

    def __init__(self, coords: torch.Tensor, block_size: int) -> None:
        self.coords = coords
        self.block_size = block_size
        self.keys = pack_block_keys(coords)
        self.n_rows = int(coords.shape[0])
        p = block_size + 1
        dev = coords.device
        self.corner_offsets = torch.tensor(
            [(dx * p + dy) * p + dz for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], dtype=torch.int64, device=dev
        )
        # neighbours[d][r]: row of block coords[r] + _APRON_DIRS[d], or -1.
        self.neighbours = [self.rows_of(coords + torch.tensor(d, device=dev)) for d in _APRON_DIRS]
        # padded voxel (row, i, j, k) -> index into the unpadded (R + 1) * B**3 arrays; apron voxels
        # map into the neighbour block, or into the void row R where there is none.
        b = block_size
        g = torch.arange(p, device=dev)
        lx, ly, lz = (a.reshape(-1) for a in torch.meshgrid(g, g, g, indexing="ij"))
        code = (lx // b) * 4 + (ly // b) * 2 + (lz // b)
        local = ((lx % b) * b + (ly % b)) * b + (lz % b)
        void = self.n_rows
        nb = torch.full((self.n_rows + 1, 8), void, dtype=torch.int64, device=dev)
        nb[: self.n_rows, 0] = torch.arange(self.n_rows, device=dev)
        for i, rows in enumerate(self.neighbours):
            nb[: self.n_rows, i + 1] = torch.where(rows < 0, torch.full_like(rows, void), rows)
        self.padded_to_flat = (nb[:, code] * b**3 + local).reshape(-1)

    def rows_of(self, blocks: torch.Tensor) -> torch.Tensor:
        """(..., 3) block coordinates -> (...) rows, -1 where not in the working set."""
        keys = pack_block_keys(blocks.reshape(-1, 3))
        if self.n_rows == 0:
            return torch.full(blocks.shape[:-1], -1, dtype=torch.int64, device=blocks.device)
        pos = torch.searchsorted(self.keys, keys).clamp_max(self.n_rows - 1)
        rows = torch.where(self.keys[pos] == keys, pos, torch.full_like(pos, -1))
        return rows.reshape(blocks.shape[:-1])

    def sample_stencil(self, points_vox: torch.Tensor, void_row: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Corner flat indices into the padded layout and trilinear weights.

        Args:
            points_vox: (n, T, 3) sample positions in voxel coordinates.
            void_row: the row used for samples whose block has no row.

        Returns:
            flat: (n, T, 8) int64 indices into the unpadded working set, `row * B**3 + voxel`
                (corners in blocks without a row point into the void row).
            weights: (n, T, 8) float32 trilinear weights (sum 1 per sample).
        """
        b, p = self.block_size, self.block_size + 1
        base_f = torch.floor(points_vox)
        frac = points_vox - base_f
        base = base_f.to(torch.int64)
        blocks = floor_div(base, b)
        local = base - blocks * b
        rows = self.rows_of(blocks)
        rows = torch.where(rows < 0, torch.full_like(rows, void_row), rows)
        flat0 = rows * (p**3) + (local[..., 0] * p + local[..., 1]) * p + local[..., 2]
        flat = self.padded_to_flat[flat0[..., None] + self.corner_offsets]
        fx, fy, fz = frac[..., 0:1], frac[..., 1:2], frac[..., 2:3]
        wx = torch.cat([1 - fx, fx], dim=-1)[..., :, None, None]
        wy = torch.cat([1 - fy, fy], dim=-1)[..., None, :, None]
        wz = torch.cat([1 - fz, fz], dim=-1)[..., None, None, :]
        weights = (wx * wy * wz).reshape(points_vox.shape[:-1] + (8,))
        return flat, weights


@dataclass
class _Accumulators:
    w: torch.Tensor
    wv: torch.Tensor
    wc: torch.Tensor | None
    cw: torch.Tensor | None
    sem_key: torch.Tensor | None


class EagerIntegrator:
    """Runs extraction, fusion and integration of one frame against a `BlockMap`, eagerly.

    Args:
        block_map: the map.
        config: ray window, depth range and chunking.
        label_band_vox: samples within this many voxels of the measured depth update labels
            and colours (the geometry window is wider; labelling free space in front of a
            surface would overwrite thin objects there).
    """

    def __init__(self, block_map: BlockMap, config: IntegratorConfig, label_band_vox: float = 2.0) -> None:
        self.map = block_map
        self.config = config
        self.label_band_vox = label_band_vox

    def integrate(self, frame: Frame, fusion: Fusion) -> IntegrationResult:
        """Fuse one frame into the map (see the module docstring)."""
        cfg, mcfg = self.config, self.map.config
        dev = self.map.compute_device
        t0 = time.perf_counter()
        frame = fusion_input(frame, fusion, cfg)
        rays = rays_from_depth(frame.depth_m, frame.K, frame.T_W_C, cfg.min_depth_m, cfg.max_depth_m, dev)
        if rays.n == 0:
            return IntegrationResult(frame.stamp_ns, 0, 0, 0, 0, self.map.n_blocks, StageTimings())
        offsets = fusion.offsets_vox.to(dev)
        points = sample_points_vox(rays, offsets, mcfg.voxel_size_m)
        t1 = time.perf_counter()

        layout, ws, alloc_new, alloc_evicted = self._prepare_working_set(points, rays, apron=not fusion.projective)
        t2 = time.perf_counter()

        if fusion.projective:
            t3 = t4 = t2
            self._integrate_projective(frame, layout, ws, fusion.observation_weight)
        else:
            inputs = None
            if fusion.needs_extraction:
                inputs = self._extract(frame, rays, points, layout, ws)
            t3 = time.perf_counter()
            cos = incidence_cosines(frame.depth_m, frame.K, rays) if fusion.needs_incidence else None
            observed = fusion.observe(rays.n, inputs, cos)
            obs = observed.values.to(dev)
            t4 = time.perf_counter()
            n_int = fusion.n_integrate
            if cfg.splat_weight == "projective":  # weight 1 per voxel: confidences unused
                self._integrate_profiles(frame, rays, offsets[:n_int], obs, layout, ws)
            else:
                scale = ray_scales(frame, rays, mcfg.voxel_size_m, cfg.splat_weight, observed.ray_weights)
                self._integrate(frame, rays, points[:, :n_int], offsets[:n_int], obs, layout, ws, scale)
        t5 = time.perf_counter()
        return integration_result(frame, rays.n, layout.n_rows, alloc_new, alloc_evicted, self.map.n_blocks,
                                  (t0, t1, t2, t3, t4, t5))

    # ------------------------------------------------------------------ stages
    def _prepare_working_set(self, points: torch.Tensor, rays: Rays, apron: bool = True
                             ) -> tuple[PaddedLayout, WorkingSet, int, int]:
        """Allocate every block that holds a trilinear corner of a sample (`apron=False`: a
        sample) and gather them as float32 rows, plus a void row at the end (for blocks the
        memory budget refused)."""
        coords = corner_blocks(points, self.map.config.block_size, apron)
        alloc = self.map.allocate(coords, rays.origin_W)
        ok = alloc.slots >= 0
        layout = PaddedLayout(coords[ok], self.map.config.block_size)
        ws = self.map.gather(alloc.slots[ok])
        return layout, _with_void_row(ws, self.map.config.truncation_m), alloc.n_new, alloc.n_evicted

    def _extract(self, frame: Frame, rays: Rays, points: torch.Tensor, layout: PaddedLayout, ws: WorkingSet) -> FusionInputs:
        dev = points.device
        trunc = self.map.config.truncation_m
        r1 = ws.values.shape[0]
        pv, pw = ws.values.reshape(-1), ws.weights.reshape(-1)
        n, t = points.shape[:2]
        values = torch.empty((n, t), device=dev)
        weights = torch.empty((n, t), device=dev)
        for start in range(0, n, self.config.ray_chunk):
            sl = slice(start, start + self.config.ray_chunk)
            flat, w = layout.sample_stencil(points[sl], void_row=r1 - 1)
            values[sl] = (pv[flat] * w).sum(-1)
            weights[sl] = (pw[flat] * w).sum(-1)
        return image_inputs(frame, rays, values, weights, trunc)

    def _integrate(
        self,
        frame: Frame,
        rays: Rays,
        points: torch.Tensor,
        offsets: torch.Tensor,
        obs: torch.Tensor,
        layout: PaddedLayout,
        ws: WorkingSet,
        scale: torch.Tensor | None = None,
    ) -> None:
        dev = points.device
        r1 = ws.values.shape[0]
        n_pad = ws.values.numel()
        rgb = None if frame.rgb is None else frame.rgb.to(dev).reshape(-1, 3)[rays.pixel_index].to(torch.float32)
        labels = None if frame.labels is None else frame.labels.to(dev).reshape(-1)[rays.pixel_index]
        conf = None if frame.confidence is None else frame.confidence.to(dev).reshape(-1)[rays.pixel_index]
        acc = _Accumulators(
            w=torch.zeros(n_pad, device=dev),
            wv=torch.zeros(n_pad, device=dev),
            wc=None if rgb is None else torch.zeros((n_pad, 3), device=dev),
            cw=None if rgb is None else torch.zeros(n_pad, device=dev),
            sem_key=None if labels is None else torch.full((n_pad,), -1, dtype=torch.int64, device=dev),
        )
        band = offsets.abs() <= self.label_band_vox  # (T,) samples near the surface
        for start in range(0, rays.n, self.config.ray_chunk):
            sl = slice(start, start + self.config.ray_chunk)
            flat, cw = layout.sample_stencil(points[sl], void_row=r1 - 1)  # (n, T, 8) corner weights
            w = cw if scale is None else cw * scale[sl, None, None]  # what the corners gain
            acc.w.index_add_(0, flat.reshape(-1), w.reshape(-1))
            acc.wv.index_add_(0, flat.reshape(-1), (w * obs[sl, :, None]).reshape(-1))
            if rgb is None and labels is None:
                continue
            band_flat, band_w = flat[:, band].reshape(-1), w[:, band]
            if rgb is not None and acc.wc is not None and acc.cw is not None:
                acc.wc.index_add_(0, band_flat, (band_w[..., None] * rgb[sl, None, None, :]).reshape(-1, 3))
                acc.cw.index_add_(0, band_flat, band_w.reshape(-1))
            if labels is not None and conf is not None and acc.sem_key is not None:
                key = label_keys(labels[sl], conf[sl])[:, None, None].expand_as(band_w).reshape(-1)
                touched = cw[:, band].reshape(-1) > LABEL_TOUCH_MIN_WEIGHT  # the unscaled corner weight
                acc.sem_key.scatter_reduce_(0, band_flat[touched], key[touched], reduce="amax")
        self._apply(ws, acc)
        self.map.scatter(_without_void_row(ws))

    def _apply(self, ws: WorkingSet, acc: _Accumulators) -> None:
        """Running averages and the label rule on the voxels this frame touched (in place)."""
        max_w = self.map.config.max_weight
        W, V = ws.weights.view(-1), ws.values.view(-1)
        hit = torch.nonzero(acc.w > 0, as_tuple=True)[0]
        w_old = W[hit]
        w_new = w_old + acc.w[hit]
        if acc.wc is not None and acc.cw is not None:
            C = ws.colors.view(-1, 3)
            col = torch.nonzero(acc.cw > 0, as_tuple=True)[0]
            w_c = W[col]
            C[col] = (w_c[:, None] * C[col] + acc.wc[col]) * (1.0 / (w_c + acc.cw[col]))[:, None]
        V[hit] = (w_old * V[hit] + acc.wv[hit]) / w_new
        W[hit] = w_new.clamp_max(max_w)
        if acc.sem_key is not None:
            S, L = ws.scores.view(-1), ws.labels.view(-1)
            seen = torch.nonzero(acc.sem_key >= 0, as_tuple=True)[0]
            L[seen], S[seen] = apply_label_rule(L[seen], S[seen], acc.sem_key[seen], self.config)

    def _project_voxels(self, frame: Frame, layout: PaddedLayout, cam: ProjectiveCamera
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every voxel of the working set projected to its nearest pixel (the kernels' float32
        operations): (V, 3) voxel coordinates relative to the camera's voxel, (V,) camera z in
        metres, (V,) flat pixel index (clamped into the image) and (V,) whether it is in the image."""
        mcfg = self.map.config
        dev = layout.coords.device
        b, vs = mcfg.block_size, mcfg.voxel_size_m
        g = torch.arange(b, device=dev)
        local = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), dim=-1).reshape(-1, 3)
        vox = (layout.coords[:, None, :] * b + local[None]).reshape(-1, 3)
        q_int = vox - torch.tensor(cam.origin_vox, device=dev)
        q = q_int.to(torch.float32)
        # the centre of each voxel line's first voxel (k = 0 of its block), then a step per voxel
        # along the line (`projective_kernels.line_start`)
        k = local[:, 2].repeat(layout.coords.shape[0])
        start = q_int.clone()
        start[:, 2] -= k
        rel = start.to(torch.float32) * vs - torch.tensor(cam.origin_frac_m, dtype=torch.float32, device=dev)
        R = torch.tensor(cam.R_C_W, dtype=torch.float32, device=dev)
        x, y, z = rel[:, 0], rel[:, 1], rel[:, 2]
        dline = R[:, 2] * vs
        pc = [(R[r, 0] * x + R[r, 1] * y + R[r, 2] * z) + k.to(torch.float32) * dline[r] for r in range(3)]
        zc = pc[2]
        front = zc > 0
        inv_z = 1.0 / torch.where(front, zc, torch.ones_like(zc))
        u = torch.round((cam.fx * pc[0] + cam.skew * pc[1]) * inv_z + cam.cx)
        v = torch.round(cam.fy * pc[1] * inv_z + cam.cy)
        h, w = frame.height, frame.width
        inside = front & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        pix = (v.clamp(0, h - 1) * w + u.clamp(0, w - 1)).to(torch.int64)
        return q, zc, pix, inside

    def _integrate_projective(self, frame: Frame, layout: PaddedLayout, ws: WorkingSet, weight: float) -> None:
        """Voxel-projective TSDF fusion of every voxel of the working set, each observation of
        weight `weight` (the kernel's reference)."""
        mcfg, cfg = self.map.config, self.config
        dev = ws.values.device
        vs, trunc = mcfg.voxel_size_m, mcfg.truncation_m
        _, zc, pix, inside = self._project_voxels(frame, layout, ProjectiveCamera.from_frame(frame, vs))
        depth = frame.depth_m.to(dev).reshape(-1)[pix]
        sdf = depth - zc
        upd = inside & (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m) & (sdf >= -trunc)
        idx = torch.nonzero(upd, as_tuple=True)[0]
        sdf, pix = sdf[idx], pix[idx]
        W, V = ws.weights.view(-1), ws.values.view(-1)
        w_old = W[idx]
        w_new = w_old + weight
        near = sdf.abs() <= self.label_band_vox * vs
        self._pixel_semantics(frame, ws, idx[near], pix[near], w_old[near], w_new[near], weight)
        V[idx] = (w_old * V[idx] + weight * sdf.clamp_max(trunc)) * (1.0 / w_new)
        W[idx] = w_new.clamp_max(mcfg.max_weight)
        self.map.scatter(_without_void_row(ws))

    def _pixel_semantics(self, frame: Frame, ws: WorkingSet, idx: torch.Tensor, pix: torch.Tensor,
                         w_old: torch.Tensor, w_new: torch.Tensor, weight: float = 1.0) -> None:
        """Colour (running average, the pixels of weight `weight`) and the label rule of voxels
        `idx` from pixels `pix`."""
        dev = ws.values.device
        if frame.rgb is not None:
            C = ws.colors.view(-1, 3)
            rgb = frame.rgb.to(dev).reshape(-1, 3)[pix].to(torch.float32)
            C[idx] = ((w_old[:, None] * C[idx] + weight * rgb) * (1.0 / w_new)[:, None]).round().clamp(0, 255)
        if frame.labels is not None and frame.confidence is not None:
            key = label_keys(frame.labels.to(dev).reshape(-1)[pix], frame.confidence.to(dev).reshape(-1)[pix])
            L, S = ws.labels.view(-1), ws.scores.view(-1)
            L[idx], S[idx] = apply_label_rule(L[idx], S[idx], key, self.config)

    def _integrate_profiles(self, frame: Frame, rays: Rays, offsets: torch.Tensor, obs: torch.Tensor,
                            layout: PaddedLayout, ws: WorkingSet) -> None:
        """Ray observations fused per voxel (`splat_weight: "projective"`, the kernel's reference):
        each voxel of the working set takes the observation of its pixel's ray, interpolated at
        its position along the ray, where that lies inside the observation window; weight 1."""
        mcfg = self.map.config
        dev = ws.values.device
        n, n_obs = obs.shape
        first, step = profile_window(offsets)
        cam = ProjectiveCamera.from_frame(frame, mcfg.voxel_size_m)
        q, _, pix, inside = self._project_voxels(frame, layout, cam)
        ray_of_pixel = torch.full((frame.height * frame.width,), -1, dtype=torch.int64, device=dev)
        ray_of_pixel[rays.pixel_index] = torch.arange(n, device=dev)
        ray = torch.where(inside, ray_of_pixel[pix], torch.full_like(pix, -1))
        idx = torch.nonzero(ray >= 0, as_tuple=True)[0]
        ray, pix = ray[idx], pix[idx]
        centres = profile_centres(rays, cam, mcfg.voxel_size_m)
        d = q[idx] - centres[ray]
        e = rays.dirs_W[ray]
        along = d[:, 0] * e[:, 0] + d[:, 1] * e[:, 1] + d[:, 2] * e[:, 2]
        t = (along - first) / step
        keep = (t >= 0) & (t <= n_obs - 1)
        idx, ray, pix, along, t = idx[keep], ray[keep], pix[keep], along[keep], t[keep]
        j = torch.floor(t).to(torch.int64).clamp_max(n_obs - 2)
        fr = t - j.to(torch.float32)
        o = obs[ray, j] * (1.0 - fr) + obs[ray, j + 1] * fr
        W, V = ws.weights.view(-1), ws.values.view(-1)
        w_old = W[idx]
        w_new = w_old + 1.0
        near = along.abs() <= self.label_band_vox
        self._pixel_semantics(frame, ws, idx[near], pix[near], w_old[near], w_new[near])
        V[idx] = (w_old * V[idx] + o) * (1.0 / w_new)
        W[idx] = w_new.clamp_max(mcfg.max_weight)
        self.map.scatter(_without_void_row(ws))


def _with_void_row(ws: WorkingSet, truncation_m: float) -> WorkingSet:
    """Append one unobserved block (value +truncation, weight 0) for samples without a row."""
    v = ws.values.shape[1]
    dev = ws.values.device
    return WorkingSet(
        slots=ws.slots,
        values=torch.cat([ws.values, torch.full((1, v), truncation_m, device=dev)]),
        weights=torch.cat([ws.weights, torch.zeros((1, v), device=dev)]),
        labels=torch.cat([ws.labels, torch.zeros((1, v), dtype=torch.int64, device=dev)]),
        scores=torch.cat([ws.scores, torch.zeros((1, v), device=dev)]),
        colors=torch.cat([ws.colors, torch.zeros((1, v, 3), device=dev)]),
    )


def _without_void_row(ws: WorkingSet) -> WorkingSet:
    return WorkingSet(
        slots=ws.slots,
        values=ws.values[:-1],
        weights=ws.weights[:-1],
        labels=ws.labels[:-1],
        scores=ws.scores[:-1],
        colors=ws.colors[:-1],
    )

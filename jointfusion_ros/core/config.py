"""Typed, frozen configuration of the mapping core.

Every field carries its unit in its name where it has one. The ROS parameter table
(`jointfusion_ros/ros/params.py`) and `config/mapper.yaml` mirror these fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

STORAGE_DTYPES = ("float16", "float32")
STORAGE_LOCATIONS = ("host", "device")
LABEL_UPDATES = ("max", "vote")
FUSION_MODES = ("tsdf", "v1", "v2", "v3")
COLOR_MODES = ("label", "rgb")
CLASSIC_MODES = ("projective", "ray_splat")
KERNEL_BACKENDS = ("warp", "eager")
NETWORK_PRECISIONS = ("float32", "bfloat16", "auto")
SPLAT_WEIGHTS = ("unit", "frame", "density", "projective")
BLEND_LAYERS = ("separate", "shared")
SPLAT_SCALE_MAX = 16.0  # cap of the "density" splat weight scale (rays 4x sparser than voxels)


def _floats_as_float(config: object) -> None:
    """Store whole numbers given for float fields (`max_weight=64`, a YAML `5`) as floats: the
    kernels take float arguments only."""
    for f in fields(config):
        value = getattr(config, f.name)
        if f.type == "float" and isinstance(value, int) and not isinstance(value, bool):
            object.__setattr__(config, f.name, float(value))


@dataclass(frozen=True)
class MapConfig:
    """Sparse block map storage.

    Attributes:
        voxel_size_m: edge length of one voxel in metres.
        truncation_m: TSDF truncation distance in metres; unobserved voxels read +truncation.
        block_size: voxels per block edge, a power of two (a block holds block_size**3 voxels).
        storage_dtype: dtype of TSDF values and label scores in storage ("float16" or "float32").
            Weights are always stored in float32: float16 loses increments once the weight
            passes ~2048 (its spacing there is 2), and per-frame increments are often below 1.
        storage: "host" keeps the volumes in (pinned, when CUDA is used) host memory and moves
            only the touched blocks to the compute device per frame; "device" keeps everything
            on the compute device.
        device_cache_blocks: with CUDA and host storage, blocks kept on the device between frames
            (least recently used out, `DeviceBlockCache`); only misses are copied in, and dirty
            blocks go back when evicted or read on the host. 0 = copy every frame's blocks both
            ways.
        device: compute device ("cpu", "cuda", "cuda:1", ...).
        max_blocks: memory budget in blocks; past it the blocks farthest from the camera are
            evicted with a warning.
        max_weight: cap of the accumulated weight per voxel, so the map keeps adapting.
        origin_m: world position of the map's origin (x, y, z) [m]. The map is stored relative
            to it, so that poses far from the world origin (UTM-referenced robots) keep full
            precision; outputs are given in world coordinates again.
    """

    voxel_size_m: float = 0.01
    truncation_m: float = 0.1
    block_size: int = 8
    storage_dtype: str = "float16"
    storage: str = "host"
    device: str = "cpu"
    max_blocks: int = 400_000
    max_weight: float = 1000.0
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    device_cache_blocks: int = 16384

    def __post_init__(self) -> None:
        _floats_as_float(self)
        origin = tuple(self.origin_m)
        if len(origin) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in origin):
            raise ValueError(f"origin_m must be three finite numbers (x, y, z in metres), got {self.origin_m!r}")
        object.__setattr__(self, "origin_m", tuple(float(v) for v in origin))
        if not (self.voxel_size_m > 0 and math.isfinite(self.voxel_size_m)):
            raise ValueError(f"voxel_size_m must be a positive number, got {self.voxel_size_m}")
        if not self.truncation_m >= self.voxel_size_m:
            raise ValueError(
                f"truncation_m ({self.truncation_m}) must be at least voxel_size_m ({self.voxel_size_m})"
            )
        if self.block_size not in (2, 4, 8, 16, 32, 64):
            raise ValueError(f"block_size must be a power of two in [2, 64], got {self.block_size}")
        if self.storage_dtype not in STORAGE_DTYPES:
            raise ValueError(f"storage_dtype must be one of {STORAGE_DTYPES}, got {self.storage_dtype!r}")
        if self.storage not in STORAGE_LOCATIONS:
            raise ValueError(f"storage must be one of {STORAGE_LOCATIONS}, got {self.storage!r}")
        if self.max_blocks < 1:
            raise ValueError(f"max_blocks must be positive, got {self.max_blocks}")
        if not self.max_weight > 0:
            raise ValueError(f"max_weight must be positive, got {self.max_weight}")
        if self.device_cache_blocks < 0:
            raise ValueError(f"device_cache_blocks must be non-negative, got {self.device_cache_blocks}")

    @property
    def block_size_m(self) -> float:
        """Edge length of one block in metres."""
        return self.voxel_size_m * self.block_size

    @property
    def voxels_per_block(self) -> int:
        return self.block_size**3


@dataclass(frozen=True)
class IntegratorConfig:
    """Ray sampling, fusion and semantic update.

    Attributes:
        fusion: "tsdf" (classic clamped signed distance) or a learned variant "v1", "v2", "v3".
        classic_front_m: classic fusion integrates from this far in front of the surface ...
        classic_back_m: ... to this far behind it (both rounded to whole voxels).
        classic_mode: "projective" (voxel-projective TSDF, as Open3D, voxblox and nvblox; the
            default) or "ray_splat" (the paper's TSDF baseline: clamped along-ray distances of
            the ray samples, splatted trilinearly).
        classic_min_support: projective only: a depth pixel is fused when at least this many of
            its 8 neighbours are valid and within 3 % of its depth (removes speckles and flying
            pixels at depth edges, which projective fusion would otherwise turn into surface
            patches of full weight); 0 = off (as Open3D).
        classic_distance: ray_splat only: "ray" (distance along the ray) or "normal" (distance
            to the tangent plane from depth-image normals).
        kernels: "warp" (compiled kernels, one source for CPU and CUDA; the default) or "eager"
            (the PyTorch reference they are tested against).
        fusion_resolution: learned fusion only: the network and the extraction run on the frame
            downsampled by the smallest integer factor that brings its width to at most this many
            pixels (nearest-valid depth; colour and labels of the same pixels; K scaled), the
            paper's speed trade (128 vs 256 px); 0 = the full image. Classic fusion always uses
            the full image.
        network_precision: learned fusion only: "float32", "bfloat16" (the network's convolutions
            in bfloat16: 1.7x faster on CPUs with AMX or AVX512-BF16 and on recent GPUs, slower
            where it is emulated) or "auto" (bfloat16 where the device computes it natively).
        kernel_threads: CPU threads of the kernels whose work items are independent (block
            marking, extraction, the apply pass, projective fusion; the splat is split by
            block ownership, with the same bits as one thread);
            0 = one per core. Ignored on CUDA.
        min_depth_m: depths below this are invalid.
        max_depth_m: depths above this are invalid (also bounds the per-frame work).
        ray_chunk: rays processed at once (bounds peak memory at large inputs).
        label_update: the per-voxel label rule. "max" (published): the frame's label replaces
            the stored one when its confidence is at least the stored score, and the score
            becomes the larger of both. "vote": a confidence-weighted running vote in the same
            two fields: a frame that agrees adds its confidence to the score, one that disagrees
            subtracts it, and the label flips when the score would go negative (uncapped, this
            ends on the weighted majority whenever one label holds more than half the weight).
        splat_weight: ray-splat integration (learned fusion and `classic_mode: ray_splat`):
            "unit" (every sample splats total weight 1 to its 8 corners, the paper's rule: a voxel
            gains about (f * voxel / z)**2 per frame, so near observations count more),
            "frame" (the default: unit weights, every ray of a frame scaled by the one factor
            (z_med / (f * voxel))**2, z_med the median depth of its rays, at most
            `SPLAT_SCALE_MAX`: a frame adds about 1 to a voxel at its median depth, near
            observations still count more than far ones, and `min_weight` counts about as many
            frames for every camera and voxel size) or
            "density" (each ray's weights scaled by (z / (f * voxel))**2, at most
            `SPLAT_SCALE_MAX`, so that a frame adds about 1 to every voxel it observes, as
            projective fusion does, whatever the range). Measured (docs/measurements.md, shipped v1, ToF-like
            noise, 256x256, 1 cm): against "unit", "frame" gains 8.1 points of F@1cm at 24 frames
            and 1.6 at 60 and loses about 1.5 at 150; "density" gains 7.7 at 24 and loses 2.4 at 60
            and 7.5 at 150 (precision). "projective": no splat; every voxel of
            the frame's blocks is projected to its nearest pixel and takes that pixel's ray
            observation interpolated at its position along the ray, where it lies inside the
            observation window, weight 1 per frame (as projective classic fusion; no scatter
            collisions, so one kernel pass replaces the splat and the apply pass).
        classic_blend: learned fusion only (classic fusion ignores it): each frame is also fused
            by projective classic fusion (`classic_*` settings, geometry only: labels and colour
            stay the network's), each voxel observation of weight `classic_blend`; so every
            voxel is the weighted average of the network's observations (weight ~1 a frame) and
            the depth's own (this share a frame). 0 = off.
        classic_blend_layer: where the classic observations of `classic_blend` go: "separate"
            (a layer of their own, `ClassicLayer`, blended into the map's outputs when read: the
            network reads only its own observations; twice the map's memory) or "shared" (into
            the learned map, after each learned frame: the network reads the blend).
        classic_blend_cap: "separate" only ("shared" ignores it: one map cannot tell the classic
            share's weight apart): the classic share's weight of a voxel, `classic_blend` times
            its classic weight, is at most this, so that where the network has observed a voxel
            many times its own observations decide (0 = no cap).
            Measured (docs/benchmarks/learned_blend_session19.md, shipped v1 with ground-truth
            labels, ToF-like noise, 256x256, 1 cm, scenes 100-102): the defaults (0.25,
            separate, cap 1) give F@1cm 73.65 -> 75.62 over 24 frames and 77.01 -> 78.43 over
            150 (projective classic 70.9 and 69.9); shared at 0.125, 74.7 over 24 frames.
        label_score_max: the vote score is clamped here, so that old evidence can be outvoted.
            Under "vote" the stored score (the confidence of meshes and points) is the vote
            margin, not a probability.
    """

    fusion: str = "tsdf"
    classic_front_m: float = 0.1
    classic_back_m: float = 0.04
    classic_mode: str = "projective"
    classic_min_support: int = 5
    classic_distance: str = "ray"
    kernels: str = "warp"
    kernel_threads: int = 2
    fusion_resolution: int = 0
    network_precision: str = "float32"
    min_depth_m: float = 0.05
    max_depth_m: float = 5.0
    ray_chunk: int = 32768
    label_update: str = "max"
    label_score_max: float = 100.0
    splat_weight: str = "frame"
    classic_blend: float = 0.25
    classic_blend_layer: str = "separate"
    classic_blend_cap: float = 1.0

    def __post_init__(self) -> None:
        _floats_as_float(self)
        if self.classic_blend_layer not in BLEND_LAYERS:
            raise ValueError(f"classic_blend_layer must be one of {BLEND_LAYERS}, got {self.classic_blend_layer!r}")
        if not (0.0 <= self.classic_blend <= 100.0):  # also refuses NaN
            raise ValueError(f"classic_blend must be in [0, 100] (0 = off), got {self.classic_blend}")
        if not (0.0 <= self.classic_blend_cap < math.inf):
            raise ValueError(f"classic_blend_cap must be a number >= 0 (0 = none), got {self.classic_blend_cap}")
        if self.splat_weight not in SPLAT_WEIGHTS:
            raise ValueError(f"splat_weight must be one of {SPLAT_WEIGHTS}, got {self.splat_weight!r}")
        if self.fusion not in FUSION_MODES:
            raise ValueError(f"fusion must be one of {FUSION_MODES}, got {self.fusion!r}")
        if self.classic_distance not in ("ray", "normal"):
            raise ValueError(f"classic_distance must be 'ray' or 'normal', got {self.classic_distance!r}")
        if self.classic_mode not in CLASSIC_MODES:
            raise ValueError(f"classic_mode must be one of {CLASSIC_MODES}, got {self.classic_mode!r}")
        if not 0 <= self.classic_min_support <= 8:
            raise ValueError(f"classic_min_support must be in [0, 8], got {self.classic_min_support}")
        if self.kernels not in KERNEL_BACKENDS:
            raise ValueError(f"kernels must be one of {KERNEL_BACKENDS}, got {self.kernels!r}")
        if self.network_precision not in NETWORK_PRECISIONS:
            raise ValueError(f"network_precision must be one of {NETWORK_PRECISIONS}, got {self.network_precision!r}")
        if self.fusion_resolution < 0:
            raise ValueError(f"fusion_resolution must be >= 0 (0 = full image), got {self.fusion_resolution}")
        if self.kernel_threads < 0:
            raise ValueError(f"kernel_threads must be >= 0 (0 = one per core), got {self.kernel_threads}")
        if self.classic_front_m < 0 or self.classic_back_m < 0:
            raise ValueError("classic_front_m and classic_back_m must be non-negative")
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ValueError(
                f"need 0 <= min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}"
            )
        if self.ray_chunk < 1:
            raise ValueError(f"ray_chunk must be positive, got {self.ray_chunk}")
        if self.label_update not in LABEL_UPDATES:
            raise ValueError(f"label_update must be one of {LABEL_UPDATES}, got {self.label_update!r}")
        if not 1.0 <= self.label_score_max <= 60000.0:
            raise ValueError(f"label_score_max must be in [1, 60000] (float16 storage), got {self.label_score_max}")


@dataclass(frozen=True)
class MeshConfig:
    """Meshing and point extraction.

    Attributes:
        min_weight: outlier filter; voxels with accumulated weight below it are ignored by
            meshing and point extraction (the paper uses 2 at 256² input, 0.5 at 128²).
        color_mode: "label" (label palette) or "rgb" (fused colour).
        chunk_blocks: a mesh chunk (one marker, one meshing unit) spans chunk_blocks**3 blocks.
        label_vote_radius: label cleaning at meshing: each voxel takes the majority label of its
            (2r+1)^3 neighbourhood (within its chunk); 0 = off.
    """

    min_weight: float = 2.0
    color_mode: str = "label"
    chunk_blocks: int = 2
    label_vote_radius: int = 0

    def __post_init__(self) -> None:
        _floats_as_float(self)
        if self.min_weight < 0:
            raise ValueError(f"min_weight must be non-negative, got {self.min_weight}")
        if self.color_mode not in COLOR_MODES:
            raise ValueError(f"color_mode must be one of {COLOR_MODES}, got {self.color_mode!r}")
        if self.chunk_blocks < 1:
            raise ValueError(f"chunk_blocks must be positive, got {self.chunk_blocks}")
        if not 0 <= self.label_vote_radius <= 3:
            raise ValueError(f"label_vote_radius must be in [0, 3], got {self.label_vote_radius}")


@dataclass(frozen=True)
class MapperConfig:
    """Everything the `Mapper` needs."""

    map: MapConfig = field(default_factory=MapConfig)
    integrator: IntegratorConfig = field(default_factory=IntegratorConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)

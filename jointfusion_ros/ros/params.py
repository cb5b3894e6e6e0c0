"""The node's one parameter table (name, default, description, read-only), mirrored by
`config/mapper.yaml` (a test keeps the two equal).

This module imports nothing from ROS, so `mapper --help` and the tests can read it anywhere.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from jointfusion_ros.core.config import NETWORK_PRECISIONS, IntegratorConfig, MapConfig, MapperConfig, MeshConfig


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    read_only: bool = False


def _param(default: Any, description: str, read_only: bool = False) -> Any:
    return field(default=default, metadata={"description": description, "read_only": read_only})


@dataclass(frozen=True)
class NodeParams:
    """The node's parameters, typed and validated (`validate`): the one table (name, default,
    description, read-only) that `PARAMS`, `mapper --help` and `config/mapper.yaml` mirror."""

    # map (structural: fixed at start)
    voxel_size_m: float = _param(0.01, "voxel edge length [m]", True)
    truncation_m: float = _param(0.1, "TSDF truncation distance [m]", True)
    block_size: int = _param(8, "voxels per block edge", True)
    storage_dtype: str = _param("float16", "storage of TSDF values and label scores: float16 | float32", True)
    storage: str = _param("host", "host (touched blocks move per frame) | device (all on the compute device)", True)
    device: str = _param("cpu", "compute device: cpu | cuda | cuda:N", True)
    max_blocks: int = _param(400000, "memory budget [blocks]; farthest blocks are evicted past it", True)
    max_weight: float = _param(1000.0, "cap of the accumulated weight per voxel", True)
    device_cache_blocks: int = _param(16384, "CUDA with host storage: blocks kept on the GPU between frames "
          "(least recently used out); 0 = copy each frame's blocks both ways", True)
    map_origin_m: tuple[float, float, float] = _param((0.0, 0.0, 0.0), "world position [x, y, z] of the map's "
          "origin [m]: the map is stored relative to it (UTM-sized poses keep full precision); outputs are in "
          "world coordinates", True)
    # fusion
    fusion: str = _param("auto", "fusion: auto (v1 on CUDA; tsdf on the CPU, where the network cannot keep up with a "
          "camera) | tsdf (classic) | v1 | v2 | v3 (learned)", True)
    checkpoint: str = _param("", "fusion network checkpoint; empty = the shipped weights", True)
    classic_mode: str = _param("projective", "classic fusion: projective (voxel-projective TSDF, as Open3D and nvblox) | "
          "ray_splat (the paper's ray-sample splat)", True)
    classic_min_support: int = _param(5, "projective fusion: neighbours (of 8) within 3 % a depth pixel needs to be fused "
          "(drops speckles and flying pixels); 0 = off", True)
    classic_distance: str = _param("ray", "ray_splat distance: ray (along the ray) | normal (tangent plane)", True)
    classic_front_m: float = _param(0.1, "classic fusion window in front of the surface [m]", True)
    classic_back_m: float = _param(0.04, "classic fusion window behind the surface [m]", True)
    fusion_resolution: int = _param(0, "learned fusion runs on the image downsampled to at most this width [px]; "
          "0 = full image", True)
    network_precision: str = _param("auto", "learned fusion's network: float32 | bfloat16 (1.7x faster where native) | "
          "auto (bfloat16 where the device computes it natively)", True)
    kernels: str = _param("warp", "map kernels: warp (compiled, CPU and CUDA) | eager (PyTorch reference, slow)", True)
    kernel_threads: int = _param(2, "CPU threads of the map kernels; 0 = one per core", True)
    min_depth_m: float = _param(0.05, "depths below are invalid [m]", True)
    max_depth_m: float = _param(5.0, "depths above are invalid [m]", True)
    semantics: str = _param("net", "net (own segmenter, needs color_topic) | topic (label and confidence images from "
          "topics) | none", True)
    seg_checkpoint: str = _param("", "segmentation weights for semantics net; empty = the shipped light net", True)
    seg_flip: bool = _param(True, "semantics net also segments the mirrored image and averages (+0.7 to 1.2 points of "
          "2D mIoU here; about 2x its time)", True)
    seg_scales: tuple[float, ...] = _param((1.0,), "semantics net: focal lengths to segment at, as multiples of the "
          "weights' training focal length (1 to 4 values, each in [0.25, 4]); their class probabilities are averaged",
          True)
    label_update: str = _param("max", "voxel label rule: max (most confident label, published) | vote "
          "(confidence-weighted running vote)", True)
    label_score_max: float = _param(100.0, "cap of the vote rule's score, so that old labels can be outvoted", True)
    splat_weight: str = _param("frame", "ray-splat integration (learned fusion, classic_mode ray_splat): frame (unit "
          "weights scaled by one factor per frame, (z_med / (f voxel))^2 of its median depth, so min_weight counts "
          "frames for any camera) | unit (each sample splats weight 1, the paper) | density (weights scaled by (z / (f voxel))^2 so a frame adds about 1 "
          "per observed voxel) | projective (no splat: each voxel takes its pixel's ray observation at its place "
          "along the ray, weight 1)", True)
    classic_blend: float = _param(0.25, "learned fusion: after each learned frame the same depth is fused again by "
          "projective classic fusion (geometry only), each voxel observation of this weight, so every voxel averages "
          "the network's observations (about 1 a frame) with the depth's own; 0 = off (measured better with 2 cm "
          "voxels); classic fusion ignores it", True)
    classic_blend_layer: str = _param("separate", "classic_blend: separate (a classic layer of its own, blended "
          "into meshes, points and the occupancy grid when read: the network reads only its own observations; values "
          "and weights only, 6 bytes a voxel beside the map's 13) | shared (into the learned map: the network reads "
          "the blend)", True)
    classic_blend_cap: float = _param(1.0, "classic_blend_layer separate only: a voxel's classic share (classic_blend "
          "times its classic weight) is at most this, so where the network has observed a voxel many times its own "
          "observations decide; 0 = no cap", True)
    label_map: str = _param("scannet20", "label map name (config/labels/NAME.yaml) or path", True)
    # meshing and outputs
    min_weight: float = _param(2.0, "outlier filter: voxels with less accumulated weight are not meshed")
    color_mode: str = _param("label", "mesh and point colours: label (palette) | rgb (fused colour)")
    mesh_chunk_blocks: int = _param(2, "blocks per mesh chunk edge (one marker per chunk)", True)
    label_vote_radius: int = _param(0, "label cleaning at meshing: majority of the (2r+1)^3 neighbours; 0 = off")
    world_frame: str = _param("map", "frame id of the published map")
    mesh_rate_hz: float = _param(1.0, "mesh marker publishing rate [Hz], while subscribed; 0 = off", True)
    mesh_budget_ms: float = _param(250.0, "CPU time one mesh refresh may spend copying and meshing chunks [ms]; "
          "the chunks left wait for the next (changed longest ago first); 0 = unbounded", True)
    points_rate_hz: float = _param(0.5, "point cloud publishing rate [Hz], while subscribed; 0 = off", True)
    occupancy_rate_hz: float = _param(0.5, "occupancy grid publishing rate [Hz], while subscribed; 0 = off", True)
    diagnostics_rate_hz: float = _param(1.0, "diagnostics publishing rate [Hz]; 0 = off", True)
    occupancy_resolution_m: float = _param(0.05, "occupancy grid cell size [m]")
    occupancy_z_min_m: float = _param(0.1, "lowest height of the occupancy band [m]")
    occupancy_z_max_m: float = _param(1.8, "highest height of the occupancy band [m]")
    # inputs
    depth_topic: str = _param("/camera/depth/image_raw", "depth image (16UC1 mm or 32FC1 m); a name ending in "
                              "/compressedDepth or /compressed: CompressedImage", True)
    color_topic: str = _param("/camera/color/image_raw", "colour image (rgb8, bgr8, rgba8, bgra8; /compressed: JPEG or "
                              "PNG); empty = none", True)
    info_topic: str = _param("/camera/depth/camera_info", "camera info of the depth image", True)
    pose_topic: str = _param("/camera/pose", "pose T_W_C of the optical frame", True)
    pose_type: str = _param("pose", "pose message: pose (PoseStamped) | odometry (nav_msgs/Odometry)", True)
    label_topic: str = _param("/camera/semantic/image_raw", "label image (mono8 or 16UC1 ids; /compressed: PNG)", True)
    confidence_topic: str = _param("/camera/semantic/confidence", "label confidence (32FC1); empty = 1", True)
    input_qos: str = _param("sensor", "input QoS: sensor (best effort, matches both) | reliable", True)
    sync_tolerance_s: float = _param(0.02, "largest stamp difference of one frame's messages [s]")
    sync_timeout_s: float = _param(1.0, "a depth image waits this long for its pose and images [s]")
    queue_policy: str = _param("latest", "latest (drop backlog, live robots) | all (every frame, replay)")
    queue_size: int = _param(8, "synchroniser buffer per input [messages]", True)
    max_pose_jump_m: float = _param(1.0, "frames whose pose jumps farther within 1 s are dropped [m]")
    max_stamp_jump_s: float = _param(10.0, "messages whose stamp jumps from their stream by more than this (beyond the "
          "time that passed) are dropped; 3 in a row start a new timeline [s]; 0 = off")
    # persistence
    output_dir: str = _param("jointfusion_output", "where ~/save_map writes mesh.ply, map.npz, ...")
    save_on_shutdown: bool = _param(False, "save the map to output_dir on SIGINT / SIGTERM")
    load_map_path: str = _param("", "map.npz to continue from at start; empty = new map", True)

    def mapper_config(self) -> MapperConfig:
        """The core configuration these parameters describe (runs the core's own checks)."""
        return mapper_config_from(dataclasses.asdict(self))

    def replace(self, **changes: Any) -> "NodeParams":
        return dataclasses.replace(self, **changes)


def _ros_default(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value  # ROS arrays are lists


PARAMS: tuple[Param, ...] = tuple(Param(f.name, _ros_default(f.default), f.metadata["description"],
                                        f.metadata["read_only"]) for f in dataclasses.fields(NodeParams))


def resolved_fusion(fusion: str, device: str) -> str:
    """The fusion mode `fusion` names on `device`: "auto" is the learned v1 on CUDA and projective
    classic fusion ("tsdf") on the CPU. On 2 CPU cores v1 with the segmenter takes about 0.45 s a
    frame, so the node fed a 5 Hz camera integrates 40 % of the frames and its mesh scores lower
    than classic fusion's from 80 % of them (docs/measurements.md, *The node in real time*)."""
    if fusion != "auto":
        return fusion
    return "v1" if str(device).startswith("cuda") else "tsdf"


def mapper_config_from(values: dict[str, Any]) -> MapperConfig:
    """Build the core configuration from parameter values (missing ones take defaults; `fusion`
    "auto" resolved for the device, `resolved_fusion`)."""
    v = {p.name: values.get(p.name, p.default) for p in PARAMS}
    return MapperConfig(
        map=MapConfig(
            voxel_size_m=float(v["voxel_size_m"]),
            truncation_m=float(v["truncation_m"]),
            block_size=int(v["block_size"]),
            storage_dtype=str(v["storage_dtype"]),
            storage=str(v["storage"]),
            device=str(v["device"]),
            max_blocks=int(v["max_blocks"]),
            max_weight=float(v["max_weight"]),
            origin_m=tuple(float(x) for x in v["map_origin_m"]),
            device_cache_blocks=int(v["device_cache_blocks"]),
        ),
        integrator=IntegratorConfig(
            fusion=resolved_fusion(str(v["fusion"]), str(v["device"])),
            classic_mode=str(v["classic_mode"]),
            classic_min_support=int(v["classic_min_support"]),
            classic_distance=str(v["classic_distance"]),
            kernels=str(v["kernels"]),
            fusion_resolution=int(v["fusion_resolution"]),
            network_precision=str(v["network_precision"]),
            kernel_threads=int(v["kernel_threads"]),
            classic_front_m=float(v["classic_front_m"]),
            classic_back_m=float(v["classic_back_m"]),
            min_depth_m=float(v["min_depth_m"]),
            max_depth_m=float(v["max_depth_m"]),
            label_update=str(v["label_update"]),
            label_score_max=float(v["label_score_max"]),
            splat_weight=str(v["splat_weight"]),
            classic_blend=float(v["classic_blend"]),
            classic_blend_layer=str(v["classic_blend_layer"]),
            classic_blend_cap=float(v["classic_blend_cap"]),
        ),
        mesh=MeshConfig(
            min_weight=float(v["min_weight"]),
            color_mode=str(v["color_mode"]),
            chunk_blocks=int(v["mesh_chunk_blocks"]),
            label_vote_radius=int(v["label_vote_radius"]),
        ),
    )


CHOICES = {"input_qos": ("sensor", "reliable"), "pose_type": ("pose", "odometry"), "queue_policy": ("latest", "all"),
           "semantics": ("none", "topic", "net"), "color_mode": ("label", "rgb"),
           "network_precision": NETWORK_PRECISIONS}
VARIABLE_LENGTH = ("seg_scales",)  # number arrays of any length (the others have their default's)
POSITIVE = ("sync_timeout_s", "occupancy_resolution_m", "queue_size")
NON_NEGATIVE = ("sync_tolerance_s", "max_pose_jump_m", "max_stamp_jump_s", "mesh_rate_hz", "mesh_budget_ms",
                "points_rate_hz", "occupancy_rate_hz", "diagnostics_rate_hz")
NON_EMPTY = ("world_frame", "depth_topic", "info_topic", "pose_topic", "output_dir")


def coerce(values: dict[str, Any]) -> dict[str, Any]:
    """Integers given for float parameters become floats (`voxel_size_m:=1` is 1.0), number
    arrays (ROS gives lists or `array.array`) tuples of floats."""
    out = dict(values)
    for p in PARAMS:
        v = out.get(p.name)
        if isinstance(p.default, float) and isinstance(v, int) and not isinstance(v, bool):
            out[p.name] = float(v)
        elif isinstance(p.default, list) and not isinstance(v, (str, bytes)) and hasattr(v, "__len__"):
            items = list(v)
            if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in items):
                out[p.name] = tuple(float(x) for x in items)
    return out


def unknown_names(names: Any) -> list[str]:
    """Names that are not parameters of the node, each with the nearest known name when one is close."""
    import difflib

    known = [p.name for p in PARAMS]
    out = []
    for name in sorted(set(names) - set(known)):
        near = difflib.get_close_matches(name, known, n=1)
        out.append(f"{name} (did you mean {near[0]}?)" if near else name)
    return out


def validate(values: dict[str, Any]) -> NodeParams:
    """Check parameter values (after `coerce`; missing ones take defaults): types, ranges and
    choices here, the rest by building the core configuration from them.

    Raises:
        ValueError: one line naming the parameter, its value and what it must be.
    """
    import math

    for p in PARAMS:
        if p.name not in values:
            continue
        v, d = values[p.name], p.default
        if isinstance(d, bool):
            ok = isinstance(v, bool)
        elif isinstance(d, list):
            ok = isinstance(v, tuple) and (len(v) == len(d) or p.name in VARIABLE_LENGTH and len(v) >= 1)
        elif isinstance(d, (int, float)):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and (isinstance(d, float) or isinstance(v, int))
        else:
            ok = isinstance(v, type(d))
        if not ok:
            what = ("list of numbers" if p.name in VARIABLE_LENGTH else f"list of {len(d)} numbers"
                    ) if isinstance(d, list) else type(d).__name__
            raise ValueError(f"{p.name} must be a {what} (default {d!r}), got {v!r}")
        if not all(math.isfinite(x) for x in (v if isinstance(v, tuple) else (v,)) if isinstance(x, float)):
            raise ValueError(f"{p.name} must be finite, got {v!r}")
    for name, allowed in CHOICES.items():
        if name in values and values[name] not in allowed:
            raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {values[name]!r}")
    for name in POSITIVE:
        if name in values and not values[name] > 0:
            raise ValueError(f"{name} must be positive, got {values[name]!r}")
    for name in NON_NEGATIVE:
        if name in values and not values[name] >= 0:
            raise ValueError(f"{name} must not be negative, got {values[name]!r}")
    for name in NON_EMPTY:
        if name in values and not str(values[name]).strip():
            raise ValueError(f"{name} must not be empty")
    import re

    if "device" in values and not re.fullmatch(r"cpu|cuda(:\d+)?", str(values["device"])):
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {values['device']!r}")
    if values.get("fusion", NodeParams.fusion) == "auto" and str(values.get("checkpoint", "")).strip():
        raise ValueError("checkpoint needs fusion set to the checkpoint's variant (v1, v2 or v3), not auto")
    if "seg_scales" in values:
        from jointfusion_ros.models.segmenter import check_scales

        check_scales(values["seg_scales"])
    params = NodeParams(**{p.name: values[p.name] for p in PARAMS if p.name in values})
    params.mapper_config()
    return params


def help_text() -> str:
    """The parameter table as `mapper --help` prints it."""
    width = max(len(p.name) for p in PARAMS)
    lines = [
        "usage: mapper [--ros-args --params-file config/mapper.yaml -p NAME:=VALUE -r FROM:=TO ...]",
        "",
        "jointfusion_ros mapper node: depth + colour + pose in, semantic mesh markers, labelled point",
        "cloud, occupancy grid and diagnostics out. Services: ~/save_map, ~/reset (std_srvs/Trigger).",
        "",
        "parameters (name, default, description; [ro] = read-only after start):",
    ]
    for p in PARAMS:
        ro = " [ro]" if p.read_only else ""
        lines.append(f"  {p.name:<{width}}  {p.default!r:<28} {p.description}{ro}")
    return "\n".join(lines)

"""Writers of exact-format dataset fixtures (ScanNet, Replica, TUM, a TF-chain bag) from generated
frames, following the format facts of docs/datasets.md. Test-only: the package reads these
formats, it never writes them."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
from plyfile import PlyData, PlyElement

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.core.meshing import Mesh

# our ScanNet-20 ids -> nyu40 ids (the benchmark's VALID_CLASS_IDS order)
NYU40_OF_OURS = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39])
# our ScanNet-20 ids -> a Replica class id that config/labels/remap/replica_to_scannet20.yaml maps back
# (16, shower curtain, has no Replica class: 0)
REPLICA_OF_OURS = np.array([0, 93, 40, 18, 7, 20, 76, 80, 37, 97, 71, 59, 33, 34, 30, 67, 0, 84, 74, 4, 88])


def _upscaled_colour(f: FrameArrays, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """A colour image `factor` times larger than the depth image, with its own K (as ScanNet's)."""
    h, w = f.depth_m.shape
    rgb = cv2.resize(f.rgb, (w * factor, h * factor), interpolation=cv2.INTER_NEAREST)
    K = np.asarray(f.K, np.float64)
    Kc = np.array([[K[0, 0] * factor, 0, (K[0, 2] + 0.5) * factor - 0.5],
                   [0, K[1, 1] * factor, (K[1, 2] + 0.5) * factor - 0.5], [0, 0, 1]])
    return rgb, Kc


def _mat44(K3: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = K3
    return M


def _depth_mm(f: FrameArrays) -> np.ndarray:
    return np.clip(np.round(np.nan_to_num(f.depth_m) * 1000.0), 0, 65535).astype(np.uint16)


def write_sens(path: Path, frames: list[FrameArrays], color: str = "jpeg", depth: str = "zlib",
               invalid: tuple[int, ...] = (), factor: int = 2, name: str = "StructureSensor") -> Path:
    """A ScanNet .sens v4 file (header offsets as SensorData.py reads them)."""
    c_code, d_code = {"raw": 0, "png": 1, "jpeg": 2}[color], {"raw": 0, "zlib": 1}[depth]
    h, w = frames[0].depth_m.shape
    _, Kc = _upscaled_colour(frames[0], factor)
    with path.open("wb") as fh:
        fh.write(struct.pack("<I", 4))
        fh.write(struct.pack("<Q", len(name)))
        fh.write(name.encode())
        for M in (_mat44(Kc), np.eye(4), _mat44(np.asarray(frames[0].K)), np.eye(4)):
            fh.write(M.astype("<f4").tobytes())  # row-major
        fh.write(struct.pack("<ii", c_code, d_code))
        fh.write(struct.pack("<4I", w * factor, h * factor, w, h))
        fh.write(struct.pack("<f", 1000.0))
        fh.write(struct.pack("<Q", len(frames)))
        assert fh.tell() == 304 + len(name)
        for i, f in enumerate(frames):
            rgb, _ = _upscaled_colour(f, factor)
            if color == "raw":
                c_bytes = rgb.tobytes()
            else:
                ok, enc = cv2.imencode(".jpg" if color == "jpeg" else ".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, 98] if color == "jpeg" else [])
                c_bytes = enc.tobytes()
            d_bytes = _depth_mm(f).astype("<u2").tobytes()
            if depth == "zlib":
                d_bytes = zlib.compress(d_bytes)
            T = np.full((4, 4), -np.inf) if i in invalid else np.asarray(f.T_W_C, np.float64)
            fh.write(T.astype("<f4").tobytes())
            fh.write(struct.pack("<4Q", 1000 * i, 1000 * i, len(c_bytes), len(d_bytes)))
            fh.write(c_bytes)
            fh.write(d_bytes)
        fh.write(struct.pack("<Q", 0))  # no IMU frames
    return path


def write_scannet_export(root: Path, frames: list[FrameArrays], factor: int = 2) -> Path:
    """The tree ScanNet's reader.py exports (non-padded names, "%f" matrices, mm depth)."""
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    fmt = lambda M: "\n".join(" ".join(f"{v:f}" for v in row) for row in M) + "\n"  # noqa: E731
    _, Kc = _upscaled_colour(frames[0], factor)
    (root / "intrinsic" / "intrinsic_color.txt").write_text(fmt(_mat44(Kc)))
    (root / "intrinsic" / "intrinsic_depth.txt").write_text(fmt(_mat44(np.asarray(frames[0].K))))
    (root / "intrinsic" / "extrinsic_color.txt").write_text(fmt(np.eye(4)))
    (root / "intrinsic" / "extrinsic_depth.txt").write_text(fmt(np.eye(4)))
    for i, f in enumerate(frames):
        rgb, _ = _upscaled_colour(f, factor)
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 98])
        cv2.imwrite(str(root / "depth" / f"{i}.png"), _depth_mm(f))
        (root / "pose" / f"{i}.txt").write_text(fmt(np.asarray(f.T_W_C)))
    return root


def write_labels_ply(path: Path, mesh: Mesh, label_dtype: str = "u2") -> Path:
    """A ScanNet `_vh_clean_2.labels.ply`: x y z red green blue alpha + `label` (nyu40 id)."""
    nyu = NYU40_OF_OURS[np.asarray(mesh.labels)]
    v = np.empty(len(mesh.vertices), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                                      ("blue", "u1"), ("alpha", "u1"), ("label", label_dtype)])
    v["x"], v["y"], v["z"] = mesh.vertices.T
    v["red"], v["green"], v["blue"] = mesh.colors.T
    v["alpha"] = 255
    v["label"] = nyu
    f = np.empty(len(mesh.faces), [("vertex_indices", "i4", (3,))])
    f["vertex_indices"] = mesh.faces
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face", len_types={"vertex_indices": "u1"},
                                                                     val_types={"vertex_indices": "i4"})],
            text=False, byte_order="<").write(str(path))
    return path


def write_replica_semantic_mesh(mesh_path: Path, info_path: Path, mesh: Mesh, id_dtype: str = "i4") -> None:
    """habitat/mesh_semantic.ply (quads: each triangle as [a, b, c, c]; per-face `object_id`) and
    info_semantic.json (classes, objects with oriented boxes, id_to_label with -1 entries).

    Object ids: one object per (class, 1 m cell of the face centre), so ids and classes differ; id 0
    and an unused id hold -1.
    """
    face_label = np.asarray(mesh.labels)[mesh.faces[:, 0]]
    centre = mesh.vertices[mesh.faces].mean(1)
    keys = np.stack([face_label, *np.floor(centre).astype(np.int64).T], 1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    object_id = inverse.reshape(-1) + 2  # 0 and 1 are unlabelled objects
    id_to_label = [-1, -1] + [int(REPLICA_OF_OURS[k[0]]) for k in uniq]
    v = np.empty(len(mesh.vertices), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                                      ("blue", "u1")])
    v["x"], v["y"], v["z"] = mesh.vertices.T
    v["red"], v["green"], v["blue"] = mesh.colors.T
    f = np.empty(len(mesh.faces), [("vertex_indices", "i4", (4,)), ("object_id", id_dtype)])
    f["vertex_indices"] = np.concatenate([mesh.faces, mesh.faces[:, 2:3]], 1)
    f["object_id"] = object_id
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face", len_types={"vertex_indices": "u1"},
                                                                     val_types={"vertex_indices": "i4"})],
            text=False, byte_order="<").write(str(mesh_path))
    objects = [{"id": int(i + 2), "class_id": id_to_label[i + 2], "class_name": "x",
                "oriented_bbox": {"abb": {"center": [0.0, 0.0, 0.0], "sizes": [1.0, 1.0, 1.0]},
                                  "orientation": {"rotation": [0.0, 0.0, 0.0, 1.0], "translation": [0.0, 0.0, 0.0]}}}
               for i in range(len(uniq))]
    info = {"classes": [{"id": 93, "name": "wall"}, {"id": 40, "name": "floor"}], "objects": objects,
            "id_to_label": id_to_label}
    info_path.write_text(json.dumps(info))


def write_replica_nice_slam(root: Path, frames: list[FrameArrays], cam_params_in_parent: bool = True) -> Path:
    """A NICE-SLAM Replica sequence: results/frame%06d.jpg + depth%06d.png (x 6553.5), traj.txt."""
    (root / "results").mkdir(parents=True)
    h, w = frames[0].depth_m.shape
    K = np.asarray(frames[0].K)
    cam = {"camera": {"w": w, "h": h, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "scale": 6553.5}}
    (root.parent if cam_params_in_parent else root).joinpath("cam_params.json").write_text(json.dumps(cam))
    lines = []
    for i, f in enumerate(frames):
        cv2.imwrite(str(root / "results" / f"frame{i:06d}.jpg"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 98])
        d = np.clip(np.round(np.nan_to_num(f.depth_m) * 6553.5), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(root / "results" / f"depth{i:06d}.png"), d)
        lines.append(" ".join(f"{v:.10g}" for v in np.asarray(f.T_W_C).reshape(-1)))
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    return root


def write_replica_semantic_nerf(root: Path, frames: list[FrameArrays]) -> Path:
    """A Semantic-NeRF Replica sequence: rgb/, depth/ (mm), semantic_class/ (Replica class ids, uint8),
    semantic_instance/ (uint16), traj_w_c.txt."""
    for sub in ("rgb", "depth", "semantic_class", "semantic_instance"):
        (root / sub).mkdir(parents=True)
    lines = []
    for i, f in enumerate(frames):
        cv2.imwrite(str(root / "rgb" / f"rgb_{i}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"depth_{i}.png"), _depth_mm(f))
        cls = REPLICA_OF_OURS[np.asarray(f.labels)].astype(np.uint8)
        cv2.imwrite(str(root / "semantic_class" / f"semantic_class_{i}.png"), cls)
        cv2.imwrite(str(root / "semantic_instance" / f"semantic_instance_{i}.png"), cls.astype(np.uint16) * 7)
        lines.append(" ".join(f"{v:.10g}" for v in np.asarray(f.T_W_C).reshape(-1)))
    (root / "traj_w_c.txt").write_text("\n".join(lines) + "\n")
    return root


def write_tum(root: Path, frames: list[FrameArrays], colour_offset_s: float = 0.008) -> Path:
    """A TUM RGB-D folder: rgb/ and depth/ PNGs named by stamp (depth x 5000), the three lists, and
    100 Hz-like ground truth: samples 4 ms before and 6 ms after each frame at its pose, plus one
    colour image far from any depth stamp."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# ground truth trajectory",
                                                                             "# timestamp tx ty tz qx qy qz qw"]
    from jointfusion_ros.core.transforms import quaternion_from_matrix

    for f in frames:
        t = f.stamp_ns * 1e-9
        name = f"{t:.6f}.png"
        d = np.clip(np.round(np.nan_to_num(f.depth_m) * 5000.0), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(root / "depth" / name), d)
        cv2.imwrite(str(root / "rgb" / f"{t + colour_offset_s:.6f}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        depth_lines.append(f"{t:.6f} depth/{name}")
        rgb_lines.append(f"{t + colour_offset_s:.6f} rgb/{t + colour_offset_s:.6f}.png")
        T = np.asarray(f.T_W_C)
        q = quaternion_from_matrix(T[:3, :3])
        for dt in (-0.004, 0.006):
            gt_lines.append(f"{t + dt:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


def write_tf_chain_bag(path: Path, frames: list[FrameArrays], gap: bool = False) -> Path:
    """A bag with depth, colour and camera info but no pose topic: the camera pose is the chain
    map -> odom (static) -> base_link (/tf, per frame) -> camera_optical (static). With `gap`, the
    odom -> base_link link is published under another parent name, which breaks the chain."""
    from rosbags.rosbag2 import Writer

    from jointfusion_ros.data.bags import CAMERA_INFO, IMAGE, TF_MESSAGE, TYPESTORE, camera_info, image, tf_message

    T_map_odom = np.eye(4)
    T_map_odom[:3, 3] = [0.5, -0.2, 0.0]
    c, s = np.cos(0.3), np.sin(0.3)
    T_map_odom[:2, :2] = [[c, -s], [s, c]]
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    T_base_cam[:3, 3] = [0.1, 0.0, 0.3]
    with Writer(path, version=9) as writer:
        conns = {}

        def put(topic, msgtype, msg, stamp):  # noqa: ANN001, ANN202
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            writer.write(conns[topic], stamp, TYPESTORE.serialize_cdr(msg, msgtype))

        t0 = frames[0].stamp_ns
        put("/tf_static", TF_MESSAGE, tf_message([("map", "odom", T_map_odom), ("base_link", "camera_optical",
                                                                                T_base_cam)], t0), t0)
        for f in frames:
            T_odom_base = np.linalg.inv(T_map_odom) @ np.asarray(f.T_W_C) @ np.linalg.inv(T_base_cam)
            h, w = f.depth_m.shape
            put("/tf", TF_MESSAGE, tf_message([("odometry" if gap else "odom", "base_link", T_odom_base)], f.stamp_ns),
                f.stamp_ns)
            put("/camera/depth/camera_info", CAMERA_INFO, camera_info(np.asarray(f.K), w, h, f.stamp_ns,
                                                                      "camera_optical"), f.stamp_ns)
            put("/camera/depth/image_raw", IMAGE, image(_depth_mm(f), "16UC1", f.stamp_ns, "camera_optical"),
                f.stamp_ns)
            put("/camera/color/image_raw", IMAGE, image(f.rgb, "rgb8", f.stamp_ns, "camera_optical"), f.stamp_ns)
    return path

"""The accuracy benchmark (`jointfusion bench accuracy`): fusion methods on generated test scenes.

Each test scene (seeds 100+, never used for training) is rendered once with a noise preset; every
method maps the same noisy frames; the mesh is scored against the exact scene mesh (DESIGN.md
§4.4: precision, recall, F at 1/2/5 cm, thin-structure recall, 3D mIoU) and re-meshed at several
outlier thresholds for the threshold sweep. Recall, thin recall and mIoU are measured on the
ground-truth surface that the trajectory saw (`visibility.seen_mask`); the recall over the whole
room is kept beside it (`recall_room`). Methods are written `NAME[+gt|+net][@WEIGHTS]`: `tsdf`
(classic, voxel-projective), `splat` (the paper's ray-splat classic baseline), `open3d` (Open3D's
`VoxelBlockGrid` on the same frames, the benchmark-only extra), `v1`/`v2`/`v3` (shipped weights,
or WEIGHTS); `+gt` = frames carry the ground-truth
label image, `+net` = the segmentation network's labels and confidences (semantic input of the
network and label fusion); `/vote` = the map's labels by the confidence-weighted vote instead of
the published most-confident rule (`IntegratorConfig.label_update`).
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from jointfusion_ros.core.config import (BLEND_LAYERS, LABEL_UPDATES, SPLAT_WEIGHTS, IntegratorConfig, MapConfig,
                                         MapperConfig, MeshConfig)
from jointfusion_ros.core.frame import Frame
from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.data.analytic import pinhole
from jointfusion_ros.data.noise import noise_preset
from jointfusion_ros.data.families import generate_family_scene
from jointfusion_ros.data.scene_truth import scene_gt_mesh
from jointfusion_ros.evaluation.metrics import (geometry_scores, mesh_distances, plane_flatness, sample_surface,
                                                semantic_scores)
from jointfusion_ros.evaluation.open3d_peer import Open3dFusion
from jointfusion_ros.evaluation.visibility import seen_mask
from jointfusion_ros.models.factory import make_fusion
from jointfusion_ros.models.fusion_nets import count_parameters
from jointfusion_ros.pipeline import build_pipeline, build_segmenter
from jointfusion_ros.resources import load_label_map


# the classes of the generated rooms' planes (walls, ceiling, floor), for `plane_flatness`
PLANE_CLASSES = ("wall", "floor")

# tsdf: our classic fusion (voxel-projective, the default); splat: the paper's ray-splat classic
# baseline (`classic_mode: ray_splat`); open3d: Open3D's VoxelBlockGrid (a benchmark-only extra)
METHOD_NAMES = ("tsdf", "splat", "open3d", "v1", "v2", "v3")


@dataclass(frozen=True)
class Method:
    """One row of the table."""

    fusion: str
    semantics: str = "none"  # none | gt | net
    checkpoint: str | None = None
    label_update: str = "max"  # IntegratorConfig.label_update
    splat_weight: str = IntegratorConfig.splat_weight
    classic_blend: float = IntegratorConfig.classic_blend
    classic_blend_layer: str = IntegratorConfig.classic_blend_layer
    classic_blend_cap: float = IntegratorConfig.classic_blend_cap

    @staticmethod
    def parse(text: str) -> "Method":
        """`NAME[+gt|+net][/max|/vote][:unit|:frame|:density|:projective][~SHARE[=LAYER][^CAP]][@WEIGHTS]`
        (the `:` suffix is `IntegratorConfig.splat_weight`; `~`, `=` and `^` its `classic_blend`,
        `classic_blend_layer` and `classic_blend_cap`, for learned fusion; their defaults where
        absent; a shared layer ignores the cap), e.g. `tsdf+net/vote`, `v1+net:projective`,
        `v1~0.125^1`, `v1~0.125=shared`, `v1~0` (no blend) or `v1@runs/v1/fusion_v1.safetensors`."""
        name, _, ckpt = text.partition("@")
        name, tilde, share = name.partition("~")
        share, hat, cap = share.partition("^")
        share, _, layer = share.partition("=")
        blend, layer = IntegratorConfig.classic_blend, layer or IntegratorConfig.classic_blend_layer
        cap_m = IntegratorConfig.classic_blend_cap
        if tilde:
            try:
                blend, cap_m = float(share), float(cap) if hat else cap_m
                IntegratorConfig(classic_blend=blend, classic_blend_layer=layer, classic_blend_cap=cap_m)
            except ValueError:
                raise ValueError(f"bad method {text!r}: ~SHARE[=LAYER][^CAP] is a classic_blend share in [0, 100], "
                                 f"a classic_blend_layer ({' or '.join(BLEND_LAYERS)}) and a classic_blend_cap "
                                 ">= 0") from None
        name, _, splat = name.partition(":")
        name, _, rule = name.partition("/")
        fusion, _, sem = name.partition("+")
        if (fusion not in METHOD_NAMES or sem not in ("", "gt", "net") or rule not in ("", *LABEL_UPDATES)
                or splat not in ("", *SPLAT_WEIGHTS)):
            raise ValueError(f"bad method {text!r}: use NAME[+gt|+net][/max|/vote][:{'|:'.join(SPLAT_WEIGHTS)}][@WEIGHTS], "
                             f"NAME one of {', '.join(METHOD_NAMES)}")
        if fusion == "open3d" and (sem or rule or ckpt or splat):
            raise ValueError(f"bad method {text!r}: open3d (the peer) fuses geometry only: no semantics, rule, splat "
                             "weights or network weights")
        if tilde and fusion not in ("v1", "v2", "v3"):
            raise ValueError(f"bad method {text!r}: ~SHARE blends classic into learned fusion (v1, v2, v3)")
        if fusion in ("tsdf", "splat") and ckpt:
            raise ValueError(f"bad method {text!r}: classic fusion has no weights")
        if fusion == "tsdf" and splat:
            raise ValueError(f"bad method {text!r}: projective classic fusion does not splat")
        return Method(fusion, sem or "none", ckpt or None, rule or "max", splat or IntegratorConfig.splat_weight, blend,
                      layer, cap_m)

    @property
    def label(self) -> str:
        s = {"splat": "tsdf ray_splat", "open3d": "open3d VoxelBlockGrid"}.get(self.fusion, self.fusion)
        s += {"none": "", "gt": " + GT semantics", "net": " + predicted semantics"}[self.semantics]
        s += f" ({self.label_update} rule)" if self.label_update != "max" else ""
        if self.splat_weight != IntegratorConfig.splat_weight:
            s += {"unit": " (unit splat weights)", "frame": " (frame splat weights)", "density": " (density splat weights)",
                  "projective": " (per-voxel integration)"}[self.splat_weight]
        if (self.classic_blend, self.classic_blend_layer, self.classic_blend_cap) != (
                IntegratorConfig.classic_blend, IntegratorConfig.classic_blend_layer, IntegratorConfig.classic_blend_cap):
            layer = self.classic_blend_layer
            layer = "" if layer == IntegratorConfig.classic_blend_layer else f", {layer}"
            cap = f", cap {self.classic_blend_cap:g}" if self.classic_blend_cap and layer == "" else ""
            s += f" (classic blend {self.classic_blend:g}{layer}{cap})" if self.classic_blend else " (no classic blend)"
        return s + (f" ({Path(self.checkpoint).name})" if self.checkpoint else "")


@dataclass
class SceneResult:
    seed: int
    method: str
    precision: list[float]
    recall: list[float]
    fscore: list[float]
    thin_recall: float
    miou: float | None
    frame_ms: float
    sweep: dict[str, list[float]]  # min_weight -> [P, R, F] at 1 cm
    recall_room: list[float]  # recall over the whole room's surface, seen or not
    seen_share: float  # share of the room's surface the trajectory saw (percent)
    per_class_iou: list[float | None] | None = None
    plane_sigma_mm: float | None = None  # robust spread of the surface about the room's walls and floor (`plane_flatness`)


@dataclass(frozen=True)
class BenchSettings:
    """What every scene and method of one benchmark run shares."""

    n_frames: int = 60
    size: int = 256
    noise: str = "harsh"
    voxel_size_m: float = 0.01
    min_weight: float = 2.0
    sweep: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    samples: int = 100000
    device: str = "cpu"
    max_depth_m: float = 5.0
    seg_weights: str = "light"
    seg_flip: bool = True
    seg_scales: tuple[float, ...] = (1.0,)  # the segmenter's focal-length multiples
    family: str = "a"  # the scene generator (`data.families`)


@dataclass(frozen=True)
class TestScene:
    """A rendered test scene: noisy frames and the noise-free depth images."""

    scene: object
    frames: list[Frame]
    clean_depths: list[np.ndarray]


def render_frames(seed: int, n_frames: int, size: int, noise: str, family: str = "a") -> TestScene:
    """A test scene, its noisy frames (the same noise draw as `make-scene`) and clean depths."""
    scene = generate_family_scene(family, seed, n_frames=n_frames)
    K = pinhole(size, size, 90.0)
    model = noise_preset(noise)
    rng = np.random.default_rng(seed + 1_000_003)  # as make-scene
    frames, clean = [], []
    for i, T in enumerate(scene.poses):
        depth, rgb, labels = scene.render(K, T, size, size)
        clean.append(depth)
        noisy = model.apply(depth, K, rng, labels)
        frames.append(Frame(noisy, K, T, stamp_ns=i * 100_000_000, rgb=rgb, labels=labels))
    return TestScene(scene, frames, clean)


def bench_config(method: Method, settings: BenchSettings, min_weight: float) -> MapperConfig:
    """The mapper configuration of one method of the table."""
    if method.fusion == "open3d":
        raise ValueError("open3d is not one of our mappers")
    classic = "ray_splat" if method.fusion == "splat" else IntegratorConfig.classic_mode
    return MapperConfig(map=MapConfig(voxel_size_m=settings.voxel_size_m, device=settings.device),
                        integrator=IntegratorConfig(fusion="tsdf" if method.fusion == "splat" else method.fusion,
                                                    classic_mode=classic, max_depth_m=settings.max_depth_m,
                                                    label_update=method.label_update,
                                                    splat_weight=method.splat_weight,
                                                    classic_blend=method.classic_blend,
                                                    classic_blend_layer=method.classic_blend_layer,
                                                    classic_blend_cap=method.classic_blend_cap),
                        mesh=MeshConfig(min_weight=min_weight))


def _open3d(settings: BenchSettings) -> Open3dFusion:
    """The peer, with our map's truncation for the voxel size."""
    truncation = MapConfig(voxel_size_m=settings.voxel_size_m).truncation_m
    return Open3dFusion(settings.voxel_size_m, truncation, settings.max_depth_m)


def _mapper(method: Method, settings: BenchSettings, min_weight: float, label_map) -> Mapper:  # noqa: ANN001
    # frames with labels (ground truth, or segmented beforehand) are what `semantics: topic` feeds
    semantics = "none" if method.semantics == "none" else "topic"
    return build_pipeline(bench_config(method, settings, min_weight), label_map, method.checkpoint, semantics).mapper


def _strip_labels(f: Frame) -> Frame:
    return dataclasses.replace(f, labels=None, confidence=None)


class _FrameSets:
    """The frames each semantic source feeds the mapper (segmented once, shared by methods)."""

    def __init__(self, frames: list[Frame], settings: BenchSettings) -> None:
        self.frames, self.settings = frames, settings
        self._sets: dict[str, list[Frame]] = {"gt": frames}

    def get(self, semantics: str) -> list[Frame]:
        if semantics not in self._sets:
            if semantics == "none":
                self._sets[semantics] = [_strip_labels(f) for f in self.frames]
            else:
                st = self.settings
                seg = build_segmenter(st.seg_weights, st.device, st.seg_flip, st.seg_scales)
                self._sets[semantics] = [seg.label_frame(_strip_labels(f)) for f in self.frames]
        return self._sets[semantics]


def method_parameters(method: Method, device: str = "cpu") -> int:
    """Trainable parameters of the method's network (0 for classic fusion)."""
    if method.fusion == "open3d":
        return 0
    fusion = make_fusion(bench_config(method, BenchSettings(device=device), 2.0), method.checkpoint)
    net = getattr(fusion, "net", None)
    return count_parameters(net) if net is not None else 0


def time_method(method: Method, frames: list[Frame], settings: BenchSettings, warmup: int = 2) -> float:
    """Median milliseconds per frame (fusion and integration) over `frames` after `warmup`."""
    if method.fusion == "open3d":
        return statistics.median(_open3d(settings).integrate_all(frames)[warmup:])
    mapper = _mapper(method, settings, settings.min_weight, load_label_map())
    frames = _FrameSets(frames, settings).get(method.semantics)
    times = []
    for f in frames:
        t0 = time.perf_counter()
        mapper.integrate(f)
        if settings.device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times[warmup:])


def run_scene(seed: int, methods: list[Method], settings: BenchSettings, progress=None) -> list[SceneResult]:  # noqa: ANN001
    """Every method on one scene."""
    st = settings
    label_map = load_label_map()
    test = render_frames(seed, st.n_frames, st.size, st.noise, st.family)
    gt = scene_gt_mesh(test.scene, 0.02, label_map.palette())
    gt_pts, gt_face = sample_surface(gt.vertices, gt.faces, st.samples, seed=0)
    gt_lab = gt.labels[gt.faces[gt_face, 0]]
    seen = seen_mask(gt_pts, np.asarray(test.frames[0].K), [np.asarray(f.T_W_C) for f in test.frames], test.clean_depths,
                     st.max_depth_m)
    thin = (gt.confidence[gt.faces[gt_face]] >= 0.5).all(axis=1) & seen
    planar = np.isin(gt.labels[gt.faces[:, 0]], [label_map.ids[label_map.names.index(n)] for n in PLANE_CLASSES])
    frame_sets = _FrameSets(test.frames, st)

    def score(vertices: np.ndarray, faces: np.ndarray):  # noqa: ANN202
        """Scores on the seen surface, over the whole room, thin-part recall and the spread about
        the room's planes (mm)."""
        d = mesh_distances(vertices, faces, gt.vertices, gt.faces, st.samples, gt_points=gt_pts)
        thin_r = 100.0 * float(np.mean(d.d_gt[thin] < 0.01)) if thin.any() else float("nan")
        flat = plane_flatness(d.pred_points, d.pred_gt_faces, gt.vertices, gt.faces, planar).sigma_mm
        return geometry_scores(d.d_pred, d.d_gt[seen]), geometry_scores(d.d_pred, d.d_gt), thin_r, flat

    def sweep(mesh_at, geo) -> dict[str, list[float]]:  # noqa: ANN001
        """[P, R, F] at 1 cm of the mesh at each outlier threshold (`mesh_at(w)`: its vertices, faces)."""
        rows = {}
        for w in st.sweep:
            if w == st.min_weight:
                rows[f"{w:g}"] = [geo.precision[0], geo.recall[0], geo.fscore[0]]
                continue
            dw = mesh_distances(*mesh_at(w), gt.vertices, gt.faces, st.samples, gt_points=gt_pts)
            sw = geometry_scores(dw.d_pred, dw.d_gt[seen], (0.01,))
            rows[f"{w:g}"] = [sw.precision[0], sw.recall[0], sw.fscore[0]]
        return rows

    results = []
    for method in methods:
        miou, per_class = None, None
        if method.fusion == "open3d":  # the peer: geometry only, on the frames as rendered
            peer = _open3d(st)
            times = peer.integrate_all(test.frames)
            if progress is not None:
                progress.update(len(test.frames))
            geo, room, thin_r, flat = score(*peer.mesh(st.min_weight))
            sweep_rows = sweep(peer.mesh, geo)
        else:
            mapper = _mapper(method, st, st.min_weight, label_map)
            times = []
            for f in frame_sets.get(method.semantics):
                t0 = time.perf_counter()
                mapper.integrate(f)
                times.append(1000 * (time.perf_counter() - t0))
                if progress is not None:
                    progress.update(1)
            mesh = mapper.extract_mesh()
            geo, room, thin_r, flat = score(mesh.vertices, mesh.faces)
            if method.semantics != "none" or method.fusion == "tsdf":
                sem = semantic_scores(gt_pts[seen], gt_lab[seen], mesh.vertices.astype(np.float64), mesh.labels,
                                      label_map.ids)
                miou, per_class = sem.miou, list(sem.iou)

            def remeshed(w: float, mapper: Mapper = mapper) -> tuple[np.ndarray, np.ndarray]:
                mapper.set_mesh_config(dataclasses.replace(mapper.config.mesh, min_weight=w))
                m = mapper.extract_mesh()
                return m.vertices, m.faces

            sweep_rows = sweep(remeshed, geo)
        results.append(SceneResult(seed, method.label, list(geo.precision), list(geo.recall), list(geo.fscore), thin_r,
                                   miou, statistics.median(times[2:] or times), sweep_rows, list(room.recall),
                                   100.0 * float(seen.mean()), per_class, flat))
    return results


def _run_scene_job(job: tuple[int, list[Method], BenchSettings]) -> list[SceneResult]:
    torch.set_num_threads(1)
    return run_scene(*job)


def _settings_record(settings: BenchSettings) -> dict:
    # the family is in each scene file's name, so one folder holds both families' scenes
    record = json.loads(json.dumps(dataclasses.asdict(settings)))  # tuples as lists, as read back
    record.pop("family")
    return record


def check_cached_settings(scene_dir: Path, settings: BenchSettings, write: bool = False) -> None:
    """Refuse a results folder written with other settings (the cached results would be mixed
    with new ones); with `write`, record these settings there when it has none.

    Raises:
        ValueError: one line naming the settings that differ.
    """
    path = scene_dir / "settings.json"
    record = _settings_record(settings)
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise ValueError(f"{path} is not a settings file: remove the folder or use another --out") from None
        differ = sorted(k for k in set(old) | set(record) if old.get(k) != record.get(k))
        if differ:
            what = ", ".join(f"{k} {old.get(k)!r} (now {record.get(k)!r})" for k in differ)
            raise ValueError(f"{scene_dir} holds results of other settings: {what}; use another --out or remove it")
    elif write:
        if any(scene_dir.glob("scene_*.json")):
            raise ValueError(f"{scene_dir} holds results without their settings (an older run): use another --out or "
                             f"remove it")
        scene_dir.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record, indent=1))


def run_scenes(seeds: list[int], methods: list[Method], settings: BenchSettings, jobs: int = 1, progress=None,
               scene_dir: Path | None = None) -> list[SceneResult]:  # noqa: ANN001
    """`run_scene` for every seed, in `jobs` processes (one torch thread each) when jobs > 1.

    With `scene_dir`, each scene's results are written to `scene_<seed>.json` (family B:
    `scene_b<seed>.json`) as soon as it is done, and the methods a scene's file already holds are
    read instead of mapped again: an interrupted benchmark continues where it stopped, and a
    rerun with more methods maps only the new ones (the file keeps every method's results).
    The settings are kept beside them (`settings.json`); other settings refuse the folder
    (`check_cached_settings`).
    """
    if scene_dir is not None:
        check_cached_settings(scene_dir, settings, write=True)
    prefix = "scene_" if settings.family == "a" else f"scene_{settings.family}"
    cached: dict[int, list[SceneResult]] = {}
    todo: list[tuple[int, list[Method]]] = []
    for seed in seeds:
        path = None if scene_dir is None else scene_dir / f"{prefix}{seed}.json"
        cached[seed] = ([SceneResult(**r) for r in json.loads(path.read_text())]
                        if path is not None and path.is_file() else [])
        have = {r.method for r in cached[seed]}
        missing = [m for m in methods if m.label not in have]
        if missing:
            todo.append((seed, missing))

    def keep(rs: list[SceneResult]) -> None:
        if not rs:
            return
        seed = rs[0].seed
        cached[seed] = cached[seed] + rs
        if scene_dir is not None:
            scene_dir.mkdir(parents=True, exist_ok=True)
            (scene_dir / f"{prefix}{seed}.json").write_text(json.dumps([dataclasses.asdict(r) for r in cached[seed]]))

    if jobs <= 1:
        for seed, missing in todo:
            keep(run_scene(seed, missing, settings, progress))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs) as pool:
            for rs in pool.imap_unordered(_run_scene_job, [(seed, missing, settings) for seed, missing in todo],
                                          chunksize=1):
                keep(rs)
    rank = {m.label: i for i, m in enumerate(methods)}
    return [r for seed in seeds for r in sorted((r for r in cached[seed] if r.method in rank), key=lambda r: rank[r.method])]


def summarise(results: list[SceneResult], methods: list[Method], params: dict[str, int],
              fps: dict[str, dict[int, float]]) -> list[dict]:
    """Mean over scenes per method; a predicted-semantics row names its upper bound: the same fusion
    with ground-truth labels (`max` rule) when that method ran, else classic fusion with them."""
    rows = []
    labels = {m.label for m in methods}
    for m in methods:
        upper = None
        if m.semantics == "net":
            candidates = (Method(m.fusion, "gt", m.checkpoint).label, UPPER_BOUND)
            upper = next((c for c in candidates if c in labels), None)
        rs = [r for r in results if r.method == m.label]
        mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
        miou = [r.miou for r in rs if r.miou is not None]
        sweep = {w: [mean([r.sweep[w][i] for r in rs]) for i in range(3)] for w in (rs[0].sweep if rs else {})}
        rows.append({"method": m.label, "parameters": params.get(m.label, 0),
                     "precision_1cm": mean([r.precision[0] for r in rs]), "recall_1cm": mean([r.recall[0] for r in rs]),
                     "fscore_1cm": mean([r.fscore[0] for r in rs]), "fscore_2cm": mean([r.fscore[1] for r in rs]),
                     "fscore_5cm": mean([r.fscore[2] for r in rs]),
                     "recall_room_1cm": mean([r.recall_room[0] for r in rs]),
                     "seen_share": mean([r.seen_share for r in rs]),
                     "thin_recall_1cm": mean([r.thin_recall for r in rs]), "miou": mean(miou) if miou else None,
                     "plane_sigma_mm": mean([r.plane_sigma_mm for r in rs if r.plane_sigma_mm is not None]),
                     "per_class_iou": _mean_per_class([r.per_class_iou for r in rs if r.per_class_iou]),
                     "fps": {str(k): v for k, v in fps.get(m.label, {}).items()}, "sweep": sweep,
                     "scenes": [r.seed for r in rs], "semantics": m.semantics, "upper_bound": upper})
    return rows


def _mean_per_class(tables: list[list[float | None]]) -> list[float | None] | None:
    """Per class, the mean IoU over the scenes where the class is present (None where never)."""
    if not tables:
        return None
    out: list[float | None] = []
    for c in range(len(tables[0])):
        vals = [t[c] for t in tables if t[c] is not None]
        out.append(float(np.mean(vals)) if vals else None)
    return out


def markdown_table(rows: list[dict]) -> str:
    sizes = sorted({int(k) for r in rows for k in r["fps"]})
    head = ["method", "params", "P@1cm", "R@1cm", "F@1cm", "F@2cm", "thin R@1cm", "R@1cm room", "plane sigma mm",
            "3D mIoU"]
    head += [f"fps {s}²" for s in sizes]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        miou = "-" if r["miou"] is None else f"{r['miou']:.1f}"
        cells = [r["method"], f"{r['parameters'] / 1000:.0f}k"]
        cells += [f"{r[k]:.1f}" for k in ("precision_1cm", "recall_1cm", "fscore_1cm", "fscore_2cm", "thin_recall_1cm",
                                          "recall_room_1cm")]
        sigma = r.get("plane_sigma_mm", float("nan"))
        cells += ["-" if sigma != sigma else f"{sigma:.2f}", miou]
        cells += [f"{r['fps'].get(str(s), float('nan')):.2f}" for s in sizes]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_sweep(rows: list[dict], path: Path) -> None:
    """Precision, recall and F at 1 cm against the outlier threshold, one line per method."""
    from jointfusion_ros.evaluation.figures import pyplot

    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharex=True)
    for r in rows:
        ws = sorted(r["sweep"], key=float)
        x = [float(w) for w in ws]
        for i, (ax, name) in enumerate(zip(axes, ("precision", "recall", "F-score"))):
            ax.plot(x, [r["sweep"][w][i] for w in ws], marker="o", label=r["method"])
            ax.set_title(f"{name} at 1 cm")
            ax.set_xscale("log")
            ax.set_xlabel("outlier threshold (min weight)")
            ax.grid(alpha=0.3)
    axes[0].set_ylabel("percent")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


UPPER_BOUND = "tsdf + GT semantics"


def semantic_table(rows: list[dict], names: tuple[str, ...]) -> str:
    """Per-class 3D IoU of the rows with semantics (classes present in any of them), mIoU last."""
    sem = [r for r in rows if r.get("per_class_iou")]
    if not sem:
        return ""
    keep = [c for c in range(1, len(names)) if any(r["per_class_iou"][c] is not None for r in sem)]
    lines = ["| method | " + " | ".join(names[c] for c in keep) + " | mIoU |", "|" + "---|" * (len(keep) + 2)]
    for r in sem:
        cells = ["-" if r["per_class_iou"][c] is None else f"{r['per_class_iou'][c]:.1f}" for c in keep]
        lines.append(f"| {r['method']} | " + " | ".join(cells) + f" | {r['miou']:.1f} |")
    return "\n".join(lines)


def write_report(out: Path, rows: list[dict], results: list[SceneResult], settings: dict) -> str:
    """accuracy.json / .md, outlier_sweep.png, and per predicted-semantics method
    iou_<method>.png beside its upper bound (the same fusion with ground-truth labels, else classic
    fusion with them) when that row is there."""
    from jointfusion_ros.evaluation.figures import plot_iou_bars

    out.mkdir(parents=True, exist_ok=True)
    label_map = load_label_map()
    table = markdown_table(rows)
    sem = semantic_table(rows, label_map.names)
    (out / "accuracy.json").write_text(json.dumps({"settings": settings, "summary": rows,
                                                   "scenes": [dataclasses.asdict(r) for r in results]}, indent=1))
    (out / "accuracy.md").write_text(table + "\n" + ("\n3D IoU per class (seen surface):\n\n" + sem + "\n" if sem else ""))
    plot_sweep(rows, out / "outlier_sweep.png")
    by_name = {r["method"]: r for r in rows if r.get("per_class_iou")}
    for r in by_name.values():
        if r["semantics"] != "net":
            continue
        twin = by_name.get(r["upper_bound"] or "")
        slug = "_".join("".join(ch if ch.isalnum() else " " for ch in r["method"]).split())
        plot_iou_bars(label_map.names, tuple(r["per_class_iou"]), out / f"iou_{slug}.png",
                      tuple(twin["per_class_iou"]) if twin else None, label_map.palette())
    return table + ("\n\n" + sem if sem else "")

"""`jointfusion bench integrate`: per-frame cost of the map core, against Open3D on the same frames.

A generated test scene (never a training scene) is rendered at each input size with a sensor noise
preset; every mode integrates the same frames in the same process: our classic fusion
(voxel-projective with its depth support filter, the same without it, i.e. the algorithm of Open3D,
and the ray-splat observation of the paper), the learned path with its network replaced by a
parameter-free stand-in (extraction + integration; with labels and colour, or, as Open3D takes them,
depth and colour only), optionally the eager
PyTorch reference of each, and, with `--peer open3d`, Open3D's `VoxelBlockGrid` at the same voxel
size, truncation and depth range: each mode interleaved frame by frame with a grid of Open3D's own
(`interleave`), so that the drift of a shared machine's speed moves both alike. Each row gives the
median per-stage milliseconds, the frames per second, the speed against Open3D frame by frame
(`paired_speed`; also with the learned modes' network stage, the stand-in's `fuse`, left out of
their time: the real-time core issue's "network excluded") and, for the classic modes and Open3D,
F-scores of the extracted mesh against the ground truth on the seen surface (DESIGN.md §4.4).
"""

from __future__ import annotations

import dataclasses
import statistics
from dataclasses import dataclass, field

import numpy as np

from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig, MeshConfig
from jointfusion_ros.core.frame import Frame
from jointfusion_ros.core.fusion import NetworkFusion, ProjectiveSdfNet
from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.data.noise import noise_preset
from jointfusion_ros.data.scene_truth import scene_gt_mesh
from jointfusion_ros.data.scenes import generate_scene
from jointfusion_ros.evaluation.metrics import geometry_scores, mesh_distances, sample_surface
from jointfusion_ros.evaluation.open3d_peer import Open3dFusion
from jointfusion_ros.evaluation.visibility import seen_mask
from jointfusion_ros.resources import load_label_map

STAGES = ("prepare_ms", "allocate_ms", "extract_ms", "fuse_ms", "integrate_ms", "blend_ms", "total_ms")
MODES = ("projective", "projective_unfiltered", "projective_rgbd", "ray_splat", "extract+integrate",
         "extract+integrate_rgbd", "extract+per_voxel", "extract+integrate+blend")
RGBD_MODES = ("projective_rgbd", "extract+integrate_rgbd")  # depth and colour only: the inputs Open3D takes
BENCH_WINDOW = 9  # samples per ray extracted and integrated by the stand-in network: the shipped v1's 9 of 9


@dataclass(frozen=True)
class IntegrateBenchSettings:
    """What `bench integrate` runs."""

    sizes: tuple[tuple[int, int], ...] = ((320, 240),)
    n_frames: int = 50
    warmup: int = 2
    seed: int = 100
    noise: str = "tof"
    voxel_size_m: float = 0.01
    truncation_m: float = 0.1
    max_depth_m: float = 5.0
    min_weight: float = 2.0
    device: str = "cpu"
    storage: str = "host"
    modes: tuple[str, ...] = MODES
    eager: bool = False
    peer: str | None = None
    accuracy: bool = True
    samples: int = 100_000


@dataclass
class BenchRow:
    """One mode at one size."""

    size: str
    mode: str
    stage_ms: dict[str, float]
    fscore: list[float] = field(default_factory=list)  # F@1, 2, 5 cm on the seen surface (percent)
    precision: list[float] = field(default_factory=list)
    recall: list[float] = field(default_factory=list)
    speed_vs_peer: float | None = None  # `paired_speed` against the peer at the same size
    # the same with the mode's network stage (`fuse_ms`: the stand-in network) left out of its time,
    # as the real-time core issue's learned target counts it; equal to `speed_vs_peer` without one
    speed_vs_peer_no_network: float | None = None

    @property
    def fps(self) -> float:
        return 1000.0 / self.stage_ms["total_ms"] if self.stage_ms["total_ms"] > 0 else 0.0

    def to_dict(self) -> dict:
        return {"size": self.size, "mode": self.mode, "fps": self.fps, **self.stage_ms, "fscore": self.fscore,
                "precision": self.precision, "recall": self.recall, "speed_vs_peer": self.speed_vs_peer,
                "speed_vs_peer_no_network": self.speed_vs_peer_no_network}


@dataclass(frozen=True)
class _Scene:
    frames: list[Frame]
    clean: list[np.ndarray]
    gt: object


def render_scene(seed: int, n_frames: int, width: int, height: int, noise: str) -> _Scene:
    """A generated test scene at W x H (horizontal field of view 90 degrees), with noise."""
    from jointfusion_ros.data.analytic import pinhole

    scene = generate_scene(seed, n_frames=n_frames)
    K = pinhole(width, height, 90.0)
    model = noise_preset(noise)
    rng = np.random.default_rng(seed + 1_000_003)
    frames, clean = [], []
    for i, T in enumerate(scene.poses):
        depth, rgb, labels = scene.render(K, T, height, width)
        clean.append(depth)
        frames.append(Frame(model.apply(depth, K, rng, labels), K, T, stamp_ns=i * 100_000_000, rgb=rgb,
                            labels=labels))
    return _Scene(frames, clean, scene_gt_mesh(scene, 0.02, load_label_map().palette()))


def _mapper(mode: str, kernels: str, s: IntegrateBenchSettings) -> Mapper:
    classic = "ray_splat" if mode == "ray_splat" else "projective"
    support = 0 if mode == "projective_unfiltered" else IntegratorConfig.classic_min_support
    config = MapperConfig(map=MapConfig(voxel_size_m=s.voxel_size_m, truncation_m=s.truncation_m, device=s.device,
                                        storage=s.storage),
                          integrator=IntegratorConfig(classic_mode=classic, classic_min_support=support, kernels=kernels,
                                                      max_depth_m=s.max_depth_m,
                                                      splat_weight="projective" if mode == "extract+per_voxel"
                                                      else IntegratorConfig.splat_weight,
                                                      # the default classic blend in its mode only
                                                      classic_blend=IntegratorConfig.classic_blend
                                                      if mode.endswith("+blend") else 0.0),
                          mesh=MeshConfig(min_weight=s.min_weight))
    fusion = None
    if mode.startswith("extract+"):
        net = ProjectiveSdfNet(BENCH_WINDOW, s.voxel_size_m, s.truncation_m).to(s.device)
        fusion = NetworkFusion(net, BENCH_WINDOW, BENCH_WINDOW)
    return Mapper(config, load_label_map(), fusion=fusion)


class _Scorer:
    """F-scores of meshes against a scene's ground truth, on the surface its frames saw."""

    def __init__(self, scene: _Scene, s: IntegrateBenchSettings) -> None:
        gt = scene.gt
        self.gt = gt
        self.samples = s.samples
        self.gt_pts, _ = sample_surface(gt.vertices, gt.faces, s.samples, seed=0)
        self.seen = seen_mask(self.gt_pts, np.asarray(scene.frames[0].K), [np.asarray(f.T_W_C) for f in scene.frames],
                              scene.clean, s.max_depth_m)

    def score(self, vertices: np.ndarray, faces: np.ndarray) -> tuple[list[float], list[float], list[float]]:
        if len(faces) == 0:
            return [0.0] * 3, [0.0] * 3, [0.0] * 3
        d = mesh_distances(vertices, faces, self.gt.vertices, self.gt.faces, self.samples, gt_points=self.gt_pts)
        g = geometry_scores(d.d_pred, d.d_gt[self.seen])
        return list(g.fscore), list(g.precision), list(g.recall)


class _Ours:
    """One of our modes, fed frame by frame."""

    def __init__(self, mode: str, kernels: str, s: IntegrateBenchSettings) -> None:
        self.mode = mode
        self.label = mode if kernels == "warp" else f"{mode} (eager)"
        self.mapper = _mapper(mode, kernels, s)
        self.mapper.integrator.warm_up()
        self.timings: list = []

    def step(self, frame: Frame) -> None:
        if self.mode in RGBD_MODES:  # depth and colour only, the inputs Open3D's integration takes
            frame = dataclasses.replace(frame, labels=None, confidence=None)
        self.timings.append(self.mapper.integrate(frame).timings)

    def total_ms(self) -> list[float]:
        return [t.total_ms for t in self.timings]

    def no_network_ms(self) -> list[float]:
        """Each frame's milliseconds without its network stage (`fuse_ms` of the learned modes; the
        classic modes have no network: ray_splat's `fuse` is its classic observation)."""
        if not self.mode.startswith("extract+"):
            return self.total_ms()
        return [t.total_ms - t.fuse_ms for t in self.timings]

    def row(self, s: IntegrateBenchSettings, scorer: _Scorer | None, size: str) -> BenchRow:
        timed = self.timings[s.warmup:] or self.timings
        row = BenchRow(size, self.label, {k: statistics.median(getattr(t, k) for t in timed) for k in STAGES})
        if scorer is not None and not self.mode.startswith("extract+"):
            mesh = self.mapper.extract_mesh()
            row.fscore, row.precision, row.recall = scorer.score(mesh.vertices, mesh.faces)
        return row


class _Peer:
    """Open3D's `VoxelBlockGrid`, fed frame by frame."""

    def __init__(self, s: IntegrateBenchSettings) -> None:
        self.fusion = Open3dFusion(s.voxel_size_m, s.truncation_m, s.max_depth_m)
        self.times: list[float] = []

    def step(self, frame: Frame) -> None:
        self.times.append(self.fusion.integrate(frame))

    def total_ms(self) -> list[float]:
        return self.times

    def timed_ms(self, warmup: int) -> list[float]:
        """The frames' milliseconds after `warmup` (all where there are no more)."""
        return self.times[warmup:] or self.times

    def row(self, s: IntegrateBenchSettings, scorer: _Scorer | None, size: str, timed_ms: list[float]) -> BenchRow:
        """The peer's row: the median of `timed_ms` (its timed frames over every run) and this
        grid's mesh."""
        med = {k: 0.0 for k in STAGES}
        med["total_ms"] = statistics.median(timed_ms)
        row = BenchRow(size, "open3d VoxelBlockGrid", med, speed_vs_peer=1.0, speed_vs_peer_no_network=1.0)
        if scorer is not None:
            row.fscore, row.precision, row.recall = scorer.score(*self.fusion.mesh(s.min_weight))
        return row


def paired_speed(peer_ms: list[float], ours_ms: list[float], warmup: int) -> float:
    """The median over frames of the peer's time over ours on the same frame (after `warmup`):
    the speed ratio that the machine's drift between frames does not move."""
    pairs = list(zip(peer_ms, ours_ms))[warmup:] or list(zip(peer_ms, ours_ms))
    return statistics.median(p / o for p, o in pairs if o > 0)


def interleave(runners: list, frames: list[Frame]) -> None:
    """Every runner integrates frame 0, then every runner frame 1, ...; the order of the runners
    rotates by one each frame, so that none always runs first (or right after the same one)."""
    n = len(runners)
    for i, frame in enumerate(frames):
        for k in range(n):
            runners[(i + k) % n].step(frame)


def run_integrate_bench(s: IntegrateBenchSettings, progress=None) -> list[BenchRow]:  # noqa: ANN001
    """Every mode (and the peer) at every size, on the same frames. With the peer, each mode runs
    interleaved frame by frame with a fresh Open3D grid of its own (`interleave`), so the
    machine's speed, which drifts by tens of percent over minutes on a shared VM, moves both
    alike, and its speed ratio is `paired_speed`; one map and one grid are alive at a time. The
    Open3D row gives the median over all its runs and the mesh of its last."""
    rows = []
    for width, height in s.sizes:
        size = f"{width}x{height}"
        scene = render_scene(s.seed, s.n_frames, width, height, s.noise)
        scorer = _Scorer(scene, s) if s.accuracy else None
        peer_timed: list[float] = []
        peer: _Peer | None = None
        for mode in s.modes:
            for kernels in ("warp", "eager") if s.eager else ("warp",):
                ours = _Ours(mode, kernels, s)
                peer = _Peer(s) if s.peer == "open3d" else None
                interleave([ours] if peer is None else [ours, peer], scene.frames)
                rows.append(ours.row(s, scorer, size))
                if peer is not None:
                    rows[-1].speed_vs_peer = paired_speed(peer.total_ms(), ours.total_ms(), s.warmup)
                    rows[-1].speed_vs_peer_no_network = paired_speed(peer.total_ms(), ours.no_network_ms(), s.warmup)
                    peer_timed += peer.timed_ms(s.warmup)
                del ours
                if progress is not None:
                    progress(rows[-1])
        if peer is not None:
            rows.append(peer.row(s, scorer, size, peer_timed))
            if progress is not None:
                progress(rows[-1])
        del peer
    return rows


def markdown(rows: list[BenchRow], s: IntegrateBenchSettings) -> str:
    """The table of rows, with the speed ratio to the peer at the same size where there is one."""
    lines = [f"device {s.device} ({s.storage} storage), {s.voxel_size_m * 100:g} cm voxels, truncation {s.truncation_m:g} m, "
             f"{s.n_frames} frames of test scene {s.seed} ({s.noise} noise), median after {s.warmup}; "
             + ("each mode interleaved frame by frame with Open3D; speed vs Open3D: the median over frames of "
                "Open3D's time over the mode's on the same frame (and over the mode's without its network stage, "
                "fuse); " if s.peer else "")
             + f"F-scores on the seen surface, outlier threshold {s.min_weight:g}", "",
             "| input | mode | prepare | allocate | extract | fuse | integrate | blend | total ms | fps | "
             "speed vs Open3D | speed vs Open3D, network excluded | F@1cm | F@2cm | P@1cm | R@1cm |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r.stage_ms
        ratio = f"{r.speed_vs_peer:.2f}" if r.speed_vs_peer is not None else "-"
        ratio_nn = f"{r.speed_vs_peer_no_network:.2f}" if r.speed_vs_peer_no_network is not None else "-"
        f = (f"{r.fscore[0]:.1f} | {r.fscore[1]:.1f} | {r.precision[0]:.1f} | {r.recall[0]:.1f}" if r.fscore
             else "- | - | - | -")
        lines.append(f"| {r.size} | {r.mode} | {m['prepare_ms']:.1f} | {m['allocate_ms']:.1f} | {m['extract_ms']:.1f} | "
                     f"{m['fuse_ms']:.1f} | {m['integrate_ms']:.1f} | {m['blend_ms']:.1f} | {m['total_ms']:.1f} | "
                     f"{r.fps:.1f} | {ratio} | {ratio_nn} | {f} |")
    return "\n".join(lines)

"""Writing a mapping run's output files (DESIGN.md §4.2): the same for demo, replay and the node."""

from __future__ import annotations

import json
import statistics
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from jointfusion_ros.core.export import atomic_write_bytes, write_ply
from jointfusion_ros.core.frame import IntegrationResult, StageTimings
from jointfusion_ros.core.mapper import Mapper


@dataclass
class RunStats:
    """Per-run counters and per-frame results, summarised into `metrics.json`."""

    results: list[IntegrationResult] = field(default_factory=list)
    frames_dropped: int = 0
    wall_s: float = 0.0
    drops: Counter[str] = field(default_factory=Counter)  # lost frames by reason (the node's dropped_*)
    errors: Counter[str] = field(default_factory=Counter)  # messages left out by reason (errors_*)

    def summary(self, mapper: Mapper) -> dict:
        stage_names = [f for f in StageTimings.__dataclass_fields__]
        medians = {
            name: (statistics.median(getattr(r.timings, name) for r in self.results) if self.results else 0.0)
            for name in stage_names
        }
        total_s = sum(r.timings.total_ms for r in self.results) / 1000.0
        return {
            "frames_processed": len(self.results),
            "frames_dropped": self.frames_dropped,
            "dropped": dict(sorted(self.drops.items())),
            "errors": dict(sorted(self.errors.items())),
            "median_stage_ms": medians,
            "fps_integration": (len(self.results) / total_s) if total_s > 0 else 0.0,
            "fps_wall": (len(self.results) / self.wall_s) if self.wall_s > 0 else 0.0,
            "device": str(mapper.map.compute_device),
            "storage": mapper.config.map.storage,
            "storage_dtype": mapper.config.map.storage_dtype,
            "voxel_size_m": mapper.config.map.voxel_size_m,
            "blocks_allocated": mapper.map.n_blocks,
            "bytes_per_voxel": mapper.map.bytes_per_voxel,
            "map_storage_bytes": mapper.storage_bytes,
            "fusion": mapper.config.integrator.fusion,
            "network_dtype": str(getattr(mapper.fusion, "precision", "")).replace("torch.", "") or None,
        }


def check_output_dir(path: str | Path) -> Path:
    """An output folder that can be written: not '' or the file system root, not under a regular
    file, and (where it exists) a writable folder. Raises ValueError with one line."""
    import os

    text = str(path).strip()
    if not text:
        raise ValueError("the output folder is empty")
    out = Path(text).expanduser().absolute()
    if out == Path(out.anchor):
        raise ValueError(f"refusing to write the map into the root folder {out}")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"cannot write to {out}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write to {out}: {probe} is not writable")
    return out


def write_outputs(mapper: Mapper, out_dir: str | Path, stats: RunStats | None = None) -> dict[str, Path]:
    """Write mesh.ply, points.ply, labels.json, map.npz (and metrics.json with `stats`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mesh = mapper.extract_mesh()
    paths = {
        "mesh": out / "mesh.ply",
        "points": out / "points.ply",
        "labels": out / "labels.json",
        "map": out / "map.npz",
    }
    write_ply(paths["mesh"], mesh, with_faces=True, origin_m=mapper.origin_m)  # world coordinates
    write_ply(paths["points"], mesh, with_faces=False, origin_m=mapper.origin_m)
    atomic_write_bytes(paths["labels"], json.dumps(mapper.label_map.to_dict(), indent=1).encode())
    mapper.save(paths["map"])
    if stats is not None:
        summary = stats.summary(mapper)
        summary["mesh_vertices"] = mesh.n_vertices
        summary["mesh_faces"] = mesh.n_faces
        paths["metrics"] = out / "metrics.json"
        atomic_write_bytes(paths["metrics"], json.dumps(summary, indent=1).encode())
    return paths


def stage_table(summary: dict) -> str:
    """A small text table of the median stage times."""
    rows = [f"| {k.removesuffix('_ms')} | {v:.1f} |" for k, v in summary["median_stage_ms"].items()]
    return "| stage | median ms |\n|---|---|\n" + "\n".join(rows)


__all__ = ["RunStats", "stage_table", "write_outputs"]

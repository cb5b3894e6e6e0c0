"""Benchmark: the node's end-to-end frames per second on a bag against `jointfusion replay`.

    .venv/bin/python test/benchmarks/node_fps.py [--size 256] [--frames 30] [--voxel-size 0.01]
    .venv/bin/python test/benchmarks/node_fps.py --realtime --bag BAG [--frames N] [--outputs mesh points occupancy]

Default: plays a synthetic room bag into the node (queue policy `all`, reliable inputs) as fast as
the node takes it, and times from the first published message to the last frame integrated
(reported by /diagnostics); then replays the same bag offline.

`--realtime`: the node with every default (fusion auto: projective classic on a CPU, its own segmenter, queue policy `latest`,
mesh markers at 1 Hz) fed BAG at its recorded rate (`jointfusion play`, rate 1): the share of the
bag's frames it integrates, the drops, the latency and the mesh messages received.

DDS stays on localhost in a random domain. Not part of the test suite (timings are no unit tests).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ros"))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

from ros_helpers import Listener, NodeProcess, make_room_bag, random_domain, ros_env  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--voxel-size", type=float, default=0.01)
    ap.add_argument("--rate", type=float, default=20.0, help="play speed factor (bag is 5 Hz)")
    ap.add_argument("--mesh-rate", type=float, default=1.0, help="node mesh_rate_hz (0 = no meshing)")
    ap.add_argument("--realtime", action="store_true", help="node defaults, BAG played at its own rate")
    ap.add_argument("--bag", default=None, help="--realtime: the bag to play (frames = its depth images)")
    ap.add_argument("--gt", default=None, help="--realtime: score the node's saved mesh against this ground truth "
                    "(`jointfusion eval`; the scene's gt_mesh.ply)")
    ap.add_argument("--outputs", nargs="*", default=["mesh", "points", "occupancy"],
                    choices=["mesh", "points", "occupancy"],
                    help="the outputs the benchmark subscribes to (the node computes only those)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="--realtime: a node parameter other than its default (e.g. fusion=tsdf); repeatable")
    args = ap.parse_args()
    if args.realtime:
        return realtime(args)
    tmp = Path(tempfile.mkdtemp(prefix="jf_node_fps_"))
    bag = make_room_bag(tmp / "bag", n=args.frames, size=args.size, with_semantics=False)
    domain = random_domain()
    listener = Listener(domain)
    listener.subscribe_outputs(tuple(args.outputs))
    params = {"voxel_size_m": args.voxel_size, "queue_policy": "all", "input_qos": "reliable", "queue_size": 1000,
              "sync_timeout_s": 1000.0, "diagnostics_rate_hz": 10.0, "mesh_rate_hz": args.mesh_rate, "points_rate_hz": 0.0,
              "occupancy_rate_hz": 0.0}
    with NodeProcess(domain, params, tmp / "node.log") as node:
        if not listener.spin_until(lambda: bool(listener.diagnostics), 30):
            print("the node was not discovered within 30 s")
            return 1
        t0 = time.monotonic()
        play = subprocess.Popen([sys.executable, "-m", "jointfusion_ros.cli", "play", str(bag), "--rate",
                                 str(args.rate), "--wait", "10"], env=ros_env(domain), stdout=subprocess.DEVNULL)
        ok = listener.spin_until(lambda: int(listener.diagnostics.get("frames_integrated", 0))
                                 + int(listener.diagnostics.get("frames_dropped", 0)) >= args.frames, 600)
        t_node = time.monotonic() - t0
        play.wait(60)
        diag = dict(listener.diagnostics)
        node.stop()
    listener.close()
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "replay", str(bag), "--out", str(tmp / "replay"),
                        "--voxel-size", str(args.voxel_size), "--quiet"], capture_output=True, text=True)
    t_replay = time.monotonic() - t0
    metrics = json.loads((tmp / "replay" / "metrics.json").read_text()) if r.returncode == 0 else {}
    print(f"bag: {args.frames} frames {args.size}x{args.size}, classic fusion, {args.voxel_size * 100:g} cm voxels, "
          f"node mesh_rate_hz {args.mesh_rate:g}")
    print(f"node:   {'ok' if ok else 'TIMEOUT'}; {diag.get('frames_integrated')} frames in {t_node:.1f} s wall "
          f"(incl. {args.frames / 5 / args.rate:.1f} s of playback) -> {args.frames / t_node:.2f} frames/s end to end; "
          f"node-reported processing {diag.get('processing_fps')} frames/s, latency median {diag.get('latency_ms_median')} ms, "
          f"dropped {diag.get('frames_dropped')}")
    print(f"replay: {metrics.get('frames_processed')} frames in {t_replay:.1f} s wall incl. start-up -> "
          f"{metrics.get('fps_wall', 0):.2f} frames/s in the loop, {metrics.get('fps_integration', 0):.2f} frames/s "
          f"integration only")
    return 0 if ok and r.returncode == 0 else 1


def realtime(args: argparse.Namespace) -> int:
    """The node with its defaults, fed a bag in real time."""
    if not args.bag:
        print("--realtime needs --bag")
        return 2
    from jointfusion_ros.data.bags import BagTopics, bag_message_count

    n_frames = bag_message_count(args.bag, BagTopics().depth)  # the share is of the bag's frames, not --frames
    tmp = Path(tempfile.mkdtemp(prefix="jf_node_rt_"))
    domain = random_domain()
    listener = Listener(domain)
    listener.subscribe_outputs(tuple(args.outputs))
    params: dict[str, object] = {"diagnostics_rate_hz": 10.0}
    if args.gt:  # the map as the node holds it at the end, saved on SIGINT
        params.update({"output_dir": str(tmp / "map"), "save_on_shutdown": True})
    for item in args.set:
        name, _, value = item.partition("=")
        params[name] = value
    with NodeProcess(domain, params, tmp / "node.log") as node:
        if not listener.spin_until(lambda: bool(listener.diagnostics), 60):
            print("the node was not discovered within 60 s")
            return 1
        t0 = time.monotonic()
        play = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "play", str(args.bag), "--rate", "1",
                               "--wait", "10"], env=ros_env(domain), stdout=subprocess.DEVNULL)
        t_play = time.monotonic() - t0
        listener.spin_until(lambda: False, 8.0)  # the last frames finish, a last mesh goes out
        diag = dict(listener.diagnostics)
        log = node.stop()
    listener.close()
    # the node's own count at shutdown: the listener's last /diagnostics can be stale (it does not
    # spin while the player runs)
    import re

    final = re.search(r"\[mapper\] (\d+) frames integrated, (\d+) dropped \(([^)]*)\)", log)
    integrated = int(final.group(1)) if final else int(diag.get("frames_integrated", 0))
    if final:
        diag["frames_dropped"] = f"{final.group(2)} ({final.group(3)})"
    latency = re.search(r"\[mapper\] median latency ms: ([0-9.]+)", log)
    if latency:
        diag["latency_ms_median"] = latency.group(1)
    diag["frames_integrated"] = str(integrated)
    diag["processing_fps"] = f"{integrated / max(t_play, 1e-9):.2f}"  # integrated frames per second of playback
    print(f"bag {args.bag}: {n_frames} frames played in {t_play:.1f} s (rc {play.returncode}); node defaults"
          + (f" but {', '.join(args.set)}" if args.set else ""))
    print(f"node: {integrated} integrated ({100.0 * integrated / max(n_frames, 1):.0f} %), "
          f"{diag.get('frames_dropped')} dropped; processing {diag.get('processing_fps')} frames/s, latency median "
          f"{diag.get('latency_ms_median')} ms; {listener.mesh_msgs} mesh messages received")
    print(f"diagnostics (the listener's last message; counts, latency and fps from the node's shutdown lines): "
          f"{json.dumps(diag)}")
    published = re.search(r"\[mapper\] (\d+) mesh marker messages published", log)
    print(f"node: {published.group(1) if published else '-'} mesh marker messages published "
          f"in {t_play + 8.0:.0f} s (bag and wind-down)")
    stages = re.search(r"\[mapper\] median stage ms: (.*)", log)
    print(f"node stages (median ms): {stages.group(1) if stages else '-'}")
    for label, pattern in (("node stalls (ms, whole run)", r"\[mapper\] stalls ms \(whole run\): (.*)"),
                           ("node outputs (CPU s)", r"\[mapper\] output CPU s: (.*)")):
        found = re.search(pattern, log)
        print(f"{label}: {found.group(1) if found else '-'}")
    if args.gt:
        return score_saved_mesh(tmp / "map" / "mesh.ply", Path(args.gt))
    return 0


def score_saved_mesh(mesh: Path, gt: Path) -> int:
    """`jointfusion eval` of the node's saved mesh (F-scores, and mIoU when the ground truth has labels)."""
    if not mesh.is_file():
        print(f"the node saved no mesh at {mesh}")
        return 1
    out = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "eval", "--gt", str(gt), str(mesh)],
                         capture_output=True, text=True)
    print("node mesh (jointfusion eval):\n" + out.stdout.rstrip() + (("\n" + out.stderr.rstrip()) if out.returncode else ""))
    return out.returncode


if __name__ == "__main__":
    sys.exit(main())

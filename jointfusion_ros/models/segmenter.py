"""Per-frame segmentation for the mapper's adapters (node, replay): label and confidence images."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import torch
import torch.nn.functional as F

from jointfusion_ros.core.frame import Frame
from jointfusion_ros.core.geometry import resized_intrinsics
from jointfusion_ros.core.inference import InferenceCopy
from jointfusion_ros.core.threads import intra_op_threads
from jointfusion_ros.models.hha import FloorTracker, gravity_geometry, hha_encoding
from jointfusion_ros.models.seg_checkpoint import load_seg_net, seg_focal_px
from jointfusion_ros.models.segmentation import SegNet

MIN_SIDE_PX = 16
MAX_SCALES = 4
DEFAULT_SCALES = (1.0,)


def check_scales(scales: tuple[float, ...] | list[float]) -> tuple[float, ...]:
    """The segmenter's focal-length multiples as a tuple; raises ValueError unless 1 to
    `MAX_SCALES` finite values in [0.25, 4]."""
    scales = tuple(float(s) for s in scales)
    if not 1 <= len(scales) <= MAX_SCALES or not all(math.isfinite(s) and 0.25 <= s <= 4.0 for s in scales):
        raise ValueError(f"segmentation scales must be 1 to {MAX_SCALES} values in [0.25, 4], got {list(scales)}")
    return scales


class Segmenter:
    """Runs a segmentation network on a frame's colour and depth.

    A CNN sees objects at the pixel scale it was trained on, so each image is resized until its
    focal length is the training images' (`focal_px`, recorded in the weights file), segmented,
    and the class probabilities are resized back to the input's pixels. This also makes large
    camera images cheap: a 640x480 Kinect frame (fx 525) is segmented at 78x59 for weights
    trained at fx 64.

    Args:
        net: the network (eval mode), or None to load `source`.
        source: "light", "full" (shipped weights) or a `.safetensors` path.
        device: where to run it.
        focal_px: the working focal length in pixels; None = the one recorded with the weights
            (images are used as they are when neither gives one).
        flip: also segment the mirrored image and average the two probability maps (the
            training saw mirrored images; one batch of two, about twice the time on CPU).
        scales: the focal lengths to segment at, as multiples of `focal_px`; the class
            probabilities of all of them (each with its mirror when `flip`) are averaged at the
            input's pixels. (1.0,) = one scale. A larger scale sees small parts with more
            pixels, a smaller one more context; the cost grows with the sum of the squares.
            Scales that give the same working size (every scale, without a focal length) run
            the network once.
        threads: CPU threads of the network (torch intra-op threads, set for the calling thread
            during `segment` and restored after). At the working sizes (tens of pixels a side) its
            ~100 small operations are faster on one thread than waking a second for each: measured
            at 320x240 on 2 cores, 30 ms on one thread against 66-77 ms on two from a worker thread
            (the node's; OpenMP sleeps between regions there) and 22 ms on two from the main thread.
            0 = leave the setting alone.

    A network with `depth_input` "hha" also needs each frame's intrinsics and pose (`segment`'s
    `K` and `T_W_C`); the floor's height is tracked across frames (`FloorTracker`; `reset`
    forgets it, as a map reset should).
    """

    def __init__(self, net: SegNet | None = None, source: str = "light", device: str = "cpu",
                 focal_px: float | None = None, flip: bool = True, threads: int = 1,
                 scales: tuple[float, ...] = DEFAULT_SCALES) -> None:
        self.net = net if net is not None else load_seg_net(source, device)
        self.net.eval()
        self._fast = InferenceCopy(self.net)  # batch norms folded, channels last (`core.inference`)
        self.device = device
        if focal_px is None and net is None:
            focal_px = seg_focal_px(source)
        if focal_px is not None and not focal_px > 0:
            raise ValueError(f"focal_px must be positive, got {focal_px}")
        self.focal_px = focal_px
        self.flip = flip
        self.scales = check_scales(scales)
        if threads < 0:
            raise ValueError(f"threads must be >= 0, got {threads}")
        self.threads = threads
        self.floor = FloorTracker()

    @property
    def uses_pose(self) -> bool:
        """Whether the network's depth input is the gravity-aware encoding (needs K and T_W_C)."""
        return self.net.config.depth_input == "hha"

    def reset(self) -> None:
        """Forget the tracked floor (a new map)."""
        self.floor.reset()

    def working_size(self, height: int, width: int, fx_px: float | None, scale: float = 1.0) -> tuple[int, int]:
        """The (height, width) an image of this size and focal length is segmented at (at one of
        `scales`: the working focal length is `scale * focal_px`)."""
        if self.focal_px is None or fx_px is None or not fx_px > 0:
            return height, width
        s = scale * self.focal_px / fx_px
        if abs(s - 1) < 0.05:
            return height, width
        return max(MIN_SIDE_PX, round(height * s)), max(MIN_SIDE_PX, round(width * s))

    @torch.no_grad()
    def segment(self, rgb: torch.Tensor, depth_m: torch.Tensor, fx_px: float | None = None,
                K: torch.Tensor | None = None, T_W_C: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W, 3) uint8 and (H, W) metres -> (H, W) int64 labels and (H, W) float32 confidence.

        Args:
            rgb: (H, W, 3) uint8 colour.
            depth_m: (H, W) depth in metres, 0 = invalid.
            fx_px: the image's focal length (pixels); None = segment at the input size.
            K: (3, 3) intrinsics; needed by gravity-aware ("hha") networks.
            T_W_C: (4, 4) camera pose in a z-up world; needed by gravity-aware networks.
        """
        if rgb.ndim != 3 or rgb.shape[2] != 3 or depth_m.shape != rgb.shape[:2]:
            raise ValueError(f"rgb must be (H, W, 3) and depth (H, W); got {tuple(rgb.shape)}, {tuple(depth_m.shape)}")
        if self.uses_pose and (K is None or T_W_C is None):
            raise ValueError("this segmentation network encodes depth with gravity: give K and T_W_C")
        with intra_op_threads(self.threads if self.device == "cpu" else 0):
            return self._segment(rgb, depth_m, fx_px, K, T_W_C)

    def _segment(self, rgb: torch.Tensor, depth_m: torch.Tensor, fx_px: float | None, K: torch.Tensor | None,
                 T_W_C: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        h, w = rgb.shape[:2]
        x = rgb.to(self.device).permute(2, 0, 1)[None].float() / 255.0
        d = depth_m.to(self.device)[None, None].float()
        floor_z = None
        prob = None
        # scales that give the same working size (all of them where no focal length is known)
        # give the same probabilities: one pass each, weighted by how often it occurs
        counts = Counter(self.working_size(h, w, fx_px, scale) for scale in self.scales)
        for size, count in counts.items():
            p, floor_z = self._probabilities(x, d, size, K, T_W_C, floor_z)
            if size != (h, w):
                p = F.interpolate(p, size=(h, w), mode="bilinear", align_corners=False)
            if count != len(self.scales):  # a single size keeps its probabilities (bit for bit, no pass)
                p = p * (count / len(self.scales))
            prob = p if prob is None else prob + p
        assert prob is not None
        conf, label = prob.max(dim=1)
        return label[0].cpu(), conf[0].cpu()

    def _probabilities(self, x: torch.Tensor, d: torch.Tensor, size: tuple[int, int], K: torch.Tensor | None,
                       T_W_C: torch.Tensor | None, floor_z: float | None) -> tuple[torch.Tensor, float | None]:
        """(1, C, h, w) class probabilities at the working `size` (averaged with the mirror's when
        `flip`), and the floor height used (tracked on the frame's first scale, reused after)."""
        h, w = x.shape[-2:]
        if size != (h, w):
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
            d = F.interpolate(d, size=size, mode="nearest")
        if self.uses_pose:
            assert K is not None and T_W_C is not None
            Ks = resized_intrinsics(torch.as_tensor(K, dtype=torch.float64), (h, w), size).to(self.device)
            T = torch.as_tensor(T_W_C, dtype=torch.float64).to(self.device)
            depth, valid, z_W, up = gravity_geometry(d[0, 0], Ks, T)  # once, for the floor and the encoding
            if floor_z is None:
                floor_z = self.floor.observe(z_W, up, float(T[2, 3]))
            d = hha_encoding(depth, valid, z_W, up, floor_z, self.net.config.depth_scale_m)[None]
        net = self._fast.for_device(x.is_cuda)
        if self.flip:
            prob = torch.softmax(net(torch.cat([x, x.flip(-1)]), torch.cat([d, d.flip(-1)]))[0], dim=1)
            return 0.5 * (prob[:1] + prob[1:].flip(-1)), floor_z
        return torch.softmax(net(x, d)[0], dim=1), floor_z

    def label_frame(self, frame: Frame) -> Frame:
        """The frame with the network's labels and confidences (unchanged when it has no colour)."""
        if frame.rgb is None:
            return frame
        labels, conf = self.segment(frame.rgb, frame.depth_m, float(frame.K[0, 0]), frame.K, frame.T_W_C)
        return dataclasses.replace(frame, labels=labels, confidence=conf)


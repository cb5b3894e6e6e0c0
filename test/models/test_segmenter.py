"""The per-frame segmenter: working focal length, shapes, frames, and the recorded training focal."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from jointfusion_ros.core.frame import Frame
from jointfusion_ros.data.analytic import pinhole
from jointfusion_ros.models.seg_checkpoint import save_seg_net, seg_focal_px
from jointfusion_ros.models.segmentation import SegNet, SegNetConfig
from jointfusion_ros.models.segmenter import Segmenter


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return SegNet(SegNetConfig(size="light")).eval()


def test_working_size_follows_the_focal_length(net):
    seg = Segmenter(net, focal_px=64.0)
    assert seg.working_size(256, 256, 128.0) == (128, 128)
    assert seg.working_size(480, 640, 525.0) == (59, 78)
    assert seg.working_size(128, 128, 63.0) == (128, 128)  # within 5 %: as it is
    assert seg.working_size(100, 100, 1e4) == (16, 16)  # never below 16 px
    assert Segmenter(net).working_size(480, 640, 525.0) == (480, 640)  # no working focal: full size
    with pytest.raises(ValueError, match="focal_px"):
        Segmenter(net, focal_px=0.0)


def test_segmenting_at_the_working_size_is_segmenting_the_resized_image(net):
    rng = np.random.default_rng(0)
    rgb = torch.from_numpy(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8))
    depth = torch.from_numpy(rng.uniform(0.5, 3.0, (96, 128)).astype(np.float32))
    seg = Segmenter(net, focal_px=32.0, flip=False)
    label, conf = seg.segment(rgb, depth, fx_px=64.0)
    assert label.shape == (96, 128) and conf.shape == (96, 128) and label.dtype == torch.int64
    # by hand: half size, probabilities back to full size
    x = F.interpolate(rgb.permute(2, 0, 1)[None].float() / 255, size=(48, 64), mode="bilinear", antialias=True)
    d = F.interpolate(depth[None, None], size=(48, 64), mode="nearest")
    with torch.no_grad():
        prob = F.interpolate(torch.softmax(net(x, d)[0], 1), size=(96, 128), mode="bilinear")
    assert torch.equal(label, prob.max(1)[1][0]) and torch.allclose(conf, prob.max(1)[0][0])
    # without a focal length the image is segmented as it is
    assert torch.equal(Segmenter(net, flip=False).segment(rgb, depth)[0], net.predict(rgb.permute(2, 0, 1)[None].float() / 255,
                                                               depth[None, None])[0][0])
    with pytest.raises(ValueError, match="rgb must be"):
        seg.segment(rgb[:, :, :2], depth)
    # flip (the default): the mean of the image's and the mirrored image's probabilities
    label, conf = Segmenter(net, focal_px=32.0).segment(rgb, depth, fx_px=64.0)
    with torch.no_grad():
        mirrored = torch.softmax(net(x.flip(-1), d.flip(-1))[0], 1).flip(-1)
        prob = F.interpolate(0.5 * (torch.softmax(net(x, d)[0], 1) + mirrored), size=(96, 128), mode="bilinear")
    assert torch.equal(label, prob.max(1)[1][0]) and torch.allclose(conf, prob.max(1)[0][0], atol=1e-6)


def test_label_frame_uses_the_frame_intrinsics_and_the_weights_focal(net, tmp_path):
    path = tmp_path / "seg.safetensors"
    save_seg_net(path, net, {"focal_px": 32.0})
    assert seg_focal_px(path) == 32.0
    seg = Segmenter(source=str(path))
    assert seg.focal_px == 32.0
    K = pinhole(64, 64, 90.0)  # fx 32: segmented as it is
    rng = np.random.default_rng(1)
    frame = Frame(rng.uniform(1, 2, (64, 64)).astype(np.float32), K, np.eye(4), 0,
                  rgb=rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    out = seg.label_frame(frame)
    assert out.labels.shape == (64, 64) and out.confidence.shape == (64, 64)
    assert torch.equal(torch.as_tensor(out.labels), Segmenter(net).segment(torch.as_tensor(frame.rgb),
                                                                         torch.as_tensor(frame.depth_m))[0])
    save_seg_net(tmp_path / "old.safetensors", net)  # weights without a recorded focal length
    assert seg_focal_px(tmp_path / "old.safetensors") is None and Segmenter(source=str(tmp_path / "old.safetensors")).focal_px is None
    bare = Frame(frame.depth_m, K, np.eye(4), 0)
    assert seg.label_frame(bare) is bare  # no colour: unchanged


def test_the_segmenter_runs_on_its_own_thread_count_and_restores_the_callers(net):
    """`threads` is set for the calling thread during `segment` only (a worker thread's setting;
    the main thread's is untouched), and the labels are those of the caller's setting."""
    import threading

    from jointfusion_ros.core.threads import intra_op_threads

    rng = np.random.default_rng(1)
    rgb = torch.from_numpy(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    depth = torch.from_numpy(rng.uniform(0.5, 3.0, (48, 64)).astype(np.float32))
    main_threads = torch.get_num_threads()
    seen = {}

    class Spy(SegNet):
        def forward(self, x, d):  # noqa: ANN001, ANN201
            seen.setdefault("inside", []).append(torch.get_num_threads())
            return super().forward(x, d)

    spy = Spy(SegNetConfig(size="light")).eval()
    spy.load_state_dict(net.state_dict())

    def worker():
        with intra_op_threads(2):
            seen["before"] = torch.get_num_threads()
            seen["one"] = Segmenter(spy, threads=1).segment(rgb, depth)
            seen["after"] = torch.get_num_threads()
            seen["unchanged"] = Segmenter(spy, threads=0).segment(rgb, depth)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["before"] == 2 and seen["after"] == 2 and seen["inside"] == [1, 2]
    assert torch.get_num_threads() == main_threads
    assert (seen["one"][0] == seen["unchanged"][0]).float().mean() > 0.999
    with pytest.raises(ValueError, match="threads"):
        Segmenter(net, threads=-1)


def test_several_scales_average_the_probabilities_of_each_scale(net):
    """`scales`: each focal length's probabilities (resized to the input) are averaged; one
    scale of 1 is the single-scale segmenter bit for bit; bad scales are refused."""
    from jointfusion_ros.models.segmenter import check_scales

    rng = np.random.default_rng(2)
    rgb = torch.from_numpy(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8))
    depth = torch.from_numpy(rng.uniform(0.5, 3.0, (96, 128)).astype(np.float32))
    one = Segmenter(net, focal_px=32.0, flip=False).segment(rgb, depth, fx_px=64.0)
    same = Segmenter(net, focal_px=32.0, flip=False, scales=(1.0,)).segment(rgb, depth, fx_px=64.0)
    assert torch.equal(one[0], same[0]) and torch.equal(one[1], same[1])
    seg = Segmenter(net, focal_px=32.0, flip=False, scales=(1.0, 1.5))
    assert seg.working_size(96, 128, 64.0, 1.5) == (72, 96)
    label, conf = seg.segment(rgb, depth, fx_px=64.0)
    probs = []
    with torch.no_grad():
        for size in ((48, 64), (72, 96)):
            x = F.interpolate(rgb.permute(2, 0, 1)[None].float() / 255, size=size, mode="bilinear", antialias=True)
            d = F.interpolate(depth[None, None], size=size, mode="nearest")
            probs.append(F.interpolate(torch.softmax(net(x, d)[0], 1), size=(96, 128), mode="bilinear"))
    prob = 0.5 * (probs[0] + probs[1])
    assert torch.equal(label, prob.max(1)[1][0]) and torch.allclose(conf, prob.max(1)[0][0], atol=1e-6)
    assert not torch.allclose(conf, one[1])  # the second scale took part
    assert check_scales([1, 2.0]) == (1.0, 2.0)
    for bad in ((), (1.0,) * 5, (0.1,), (5.0,), (float("nan"),)):
        with pytest.raises(ValueError, match="segmentation scales"):
            Segmenter(net, scales=bad)


def test_a_gravity_aware_net_tracks_the_floor_once_per_frame_at_several_scales():
    """With two scales the floor tracker sees the frame once (the first scale's image) and both
    scales encode heights above the same floor."""
    torch.manual_seed(0)
    hha_net = SegNet(SegNetConfig(size="light", depth_input="hha")).eval()
    seg = Segmenter(hha_net, focal_px=32.0, flip=False, scales=(1.0, 1.5))
    calls = []
    observe = seg.floor.observe

    def spy(z_W, up, camera_z_m):  # noqa: ANN001, ANN202
        calls.append(z_W.shape)
        return observe(z_W, up, camera_z_m)

    seg.floor.observe = spy
    K = torch.as_tensor(pinhole(128, 96, 90.0))
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64)  # looking along +y
    T[2, 3] = 1.5
    rng = np.random.default_rng(3)
    rgb = torch.from_numpy(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8))
    depth = torch.from_numpy(rng.uniform(0.5, 3.0, (96, 128)).astype(np.float32))
    label, _ = seg.segment(rgb, depth, fx_px=float(K[0, 0]), K=K, T_W_C=T)
    assert label.shape == (96, 128) and calls == [torch.Size([48, 64])]


def test_scales_with_the_same_working_size_run_the_network_once(net):
    """Without a focal length every scale is the input size: one pass, the single-scale result
    bit for bit; scales of equal working size among others count as often as they occur."""
    rng = np.random.default_rng(4)
    rgb = torch.from_numpy(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    depth = torch.from_numpy(rng.uniform(0.5, 3.0, (48, 64)).astype(np.float32))
    calls = []

    class Counting(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inner = net
            self.config = net.config

        def forward(self, x, d):  # noqa: ANN001, ANN202
            calls.append(tuple(x.shape[-2:]))
            return self.inner(x, d)

    one = Segmenter(net, flip=False).segment(rgb, depth)
    seg = Segmenter(Counting(), flip=False, scales=(1.0, 1.5, 2.0))
    label, conf = seg.segment(rgb, depth)  # no fx_px: all three at 48 x 64
    assert calls == [(48, 64)]
    assert torch.equal(label, one[0]) and torch.equal(conf, one[1])
    calls.clear()
    seg = Segmenter(Counting(), focal_px=32.0, flip=False, scales=(1.0, 1.02, 1.5))
    label, conf = seg.segment(rgb, depth, fx_px=32.0)  # 1.02 is within 5 % of the input size
    assert calls == [(48, 64), (72, 96)]
    with torch.no_grad():
        x = rgb.permute(2, 0, 1)[None].float() / 255
        d = depth[None, None]
        p1 = torch.softmax(net(x, d)[0], 1)
        x15 = F.interpolate(x, size=(72, 96), mode="bilinear", antialias=True)
        p15 = F.interpolate(torch.softmax(net(x15, F.interpolate(d, size=(72, 96), mode="nearest"))[0], 1),
                            size=(48, 64), mode="bilinear")
    prob = (2 * p1 + p15) / 3
    assert torch.equal(label, prob.max(1)[1][0]) and torch.allclose(conf, prob.max(1)[0][0], atol=1e-6)


def test_the_folded_channels_last_copy_segments_as_the_plain_net():
    """`segment` runs the inference copy (`core.inference`); with oneDNN off (`reproducible()`),
    the plain net. The shipped weights' batch norms are far from the identity, so this checks
    the folding on them."""
    from jointfusion_ros.core.reproducible import reproducible

    seg = Segmenter(source="light")
    K = torch.as_tensor(pinhole(160, 120, 90.0))
    rng = np.random.default_rng(2)
    rgb = torch.from_numpy(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    depth = torch.from_numpy(rng.uniform(0.5, 4.0, (120, 160)).astype(np.float32))
    T = torch.eye(4, dtype=torch.float64)
    T[2, 3] = 1.2
    label, conf = seg.segment(rgb, depth, fx_px=float(K[0, 0]), K=K, T_W_C=T)
    seg.reset()
    with reproducible():
        ref_label, ref_conf = seg.segment(rgb, depth, fx_px=float(K[0, 0]), K=K, T_W_C=T)
    assert torch.allclose(conf, ref_conf, atol=1e-4)
    assert float((label == ref_label).float().mean()) > 0.999

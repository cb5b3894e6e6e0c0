"""Training frames streamed from generated scenes, frame by frame, with their exact TSDF.

The fusion network is trained online, as published: each scene's trajectory is played in order
into a map that the network itself builds. Scenes come from `generate_scene(seed)` (seeds kept
apart from the test scenes 100+), each with a noise preset drawn per scene. The target is the
exact signed distance of the scene at any point (`IndoorScene.sdf_clipped`), so no ground-truth
grid has to be stored or interpolated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jointfusion_ros.core.frame import Frame
from jointfusion_ros.data.analytic import pinhole
from jointfusion_ros.data.families import FAMILIES, generate_family_scene
from jointfusion_ros.data.noise import noise_preset
from jointfusion_ros.data.scenes import IndoorScene

TEST_SEEDS_START = 100


@dataclass(frozen=True)
class StreamItem:
    """One training frame: the noisy frame, its scene, and whether a new scene starts here."""

    frame: Frame
    scene: IndoorScene
    new_scene: bool


class SceneStream:
    """An endless stream of frames from random training scenes.

    Args:
        seeds: scene seeds to draw from (must not include test seeds >= 100 unless
            `allow_test_seeds`).
        frames_per_scene: trajectory length of each scene.
        size: image width and height in pixels.
        noise_presets: presets drawn per scene (repeat a name to weight it).
        rng_seed: seeds the draw of scenes and the noise (different per data-parallel rank).
        hfov_deg: horizontal field of view.
        semantics: whether frames carry the ground-truth label image.
        families: the scene generators (`data.families`) to draw from, each scene's family at
            random with equal chance (the seeds are shared: seed 5 of "a" and of "b" are two scenes).
    """

    def __init__(self, seeds: tuple[int, ...], frames_per_scene: int, size: int, noise_presets: tuple[str, ...],
                 rng_seed: int, hfov_deg: float = 90.0, semantics: bool = False,
                 allow_test_seeds: bool = False, families: tuple[str, ...] = ("a",)) -> None:
        if not seeds:
            raise ValueError("no training seeds")
        if not families or any(f not in FAMILIES for f in families):
            raise ValueError(f"scene families must be among {', '.join(FAMILIES)}, got {list(families)}")
        if not allow_test_seeds and any(s >= TEST_SEEDS_START for s in seeds):
            raise ValueError(f"training seeds must be below {TEST_SEEDS_START} (seeds {TEST_SEEDS_START}+ are the "
                             f"test scenes)")
        for name in noise_presets:
            noise_preset(name)  # raises on an unknown name
        self.seeds = tuple(seeds)
        self.families = tuple(families)
        self.frames_per_scene = frames_per_scene
        self.size = size
        self.noise_presets = tuple(noise_presets)
        self.K = pinhole(size, size, hfov_deg)
        self.semantics = semantics
        self.rng = np.random.default_rng(rng_seed)
        self.scene: IndoorScene | None = None
        self.noise = noise_preset(self.noise_presets[0])
        self.index = 0
        self.n_scenes = 0

    def _next_scene(self) -> None:
        seed = int(self.rng.choice(self.seeds))
        # one family draws nothing more: the same scenes as before for the same rng_seed
        family = self.families[0] if len(self.families) == 1 else str(self.rng.choice(self.families))
        self.scene = generate_family_scene(family, seed, n_frames=self.frames_per_scene)
        self.noise = noise_preset(str(self.rng.choice(self.noise_presets)))
        self.index = 0
        self.n_scenes += 1

    def next(self) -> StreamItem:
        """The next frame (a new scene after the last frame of the current one)."""
        new = self.scene is None or self.index >= len(self.scene.poses)
        if new:
            self._next_scene()
        assert self.scene is not None
        T = self.scene.poses[self.index]
        depth, rgb, labels = self.scene.render(self.K, T, self.size, self.size)
        noisy = self.noise.apply(depth, self.K, self.rng, labels)
        frame = Frame(noisy, self.K, T, stamp_ns=self.index * 100_000_000, rgb=rgb,
                      labels=labels if self.semantics else None)
        self.index += 1
        return StreamItem(frame, self.scene, new)

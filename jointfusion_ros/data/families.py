"""The two independently written scene generators ("families") behind one call.

Family "a" is `scenes.generate_scene` (the scenes every shipped net was first trained on); family
"b" is `scene_family_b.generate_scene_b`. Seeds below 100 are training scenes in both families,
100 and up are test scenes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jointfusion_ros.data.scenes import IndoorScene

FAMILIES = ("a", "b")


def generate_family_scene(family: str, seed: int, n_frames: int = 100) -> IndoorScene:
    """The scene `seed` of a family (the same arguments give the same scene).

    Raises:
        ValueError: an unknown family.
    """
    if family == "a":
        from jointfusion_ros.data.scenes import generate_scene

        return generate_scene(seed, n_frames=n_frames)
    if family == "b":
        from jointfusion_ros.data.scene_family_b import generate_scene_b

        return generate_scene_b(seed, n_frames=n_frames)
    raise ValueError(f"scene family must be one of {', '.join(FAMILIES)}, got {family!r}")

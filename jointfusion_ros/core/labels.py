"""The label space: class ids, names and colours, as data."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LabelMap:
    """Class ids, names and display colours.

    Attributes:
        ids: class ids, unique, 0 first (0 = unlabeled / ignored).
        names: one name per id.
        colors: one (r, g, b) uint8 colour per id.
    """

    ids: tuple[int, ...]
    names: tuple[str, ...]
    colors: tuple[tuple[int, int, int], ...]

    def __post_init__(self) -> None:
        if not (len(self.ids) == len(self.names) == len(self.colors)) or not self.ids:
            raise ValueError("a label map needs the same, non-zero number of ids, names and colours")
        if len(set(self.ids)) != len(self.ids):
            raise ValueError("label ids must be unique")
        if self.ids[0] != 0:
            raise ValueError("the first label must be id 0 (unlabeled)")
        if min(self.ids) < 0 or max(self.ids) > 32767:
            raise ValueError("label ids must be in [0, 32767] (stored as int16)")
        for color in self.colors:
            if len(color) != 3 or not all(0 <= int(c) <= 255 for c in color):
                raise ValueError(f"colours must be three values in [0, 255], got {color}")

    @staticmethod
    def from_dict(data: dict) -> "LabelMap":
        """Build from `{"classes": [{"id": 0, "name": "unlabeled", "color": [r, g, b]}, ...]}`."""
        try:
            classes = sorted(data["classes"], key=lambda c: int(c["id"]))
            return LabelMap(
                ids=tuple(int(c["id"]) for c in classes),
                names=tuple(str(c["name"]) for c in classes),
                colors=tuple(tuple(int(v) for v in c["color"]) for c in classes),  # type: ignore[misc]
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed label map: missing or wrong field {exc}") from None

    def to_dict(self) -> dict:
        """The `labels.json` form (DESIGN.md §4.2)."""
        return {
            "classes": [
                {"id": i, "name": n, "color": list(c)} for i, n, c in zip(self.ids, self.names, self.colors)
            ]
        }

    @property
    def num_classes(self) -> int:
        return len(self.ids)

    def palette(self) -> np.ndarray:
        """A (max_id + 1, 3) uint8 lookup table from id to colour; unknown ids are grey."""
        table = np.full((max(self.ids) + 1, 3), 128, dtype=np.uint8)
        for i, c in zip(self.ids, self.colors):
            table[i] = c
        return table


"""`SceneMesh`: the triangles a simulated LiDAR sees, with a semantic label per triangle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Triangle labels. Building surfaces (walls, roofs, their details) are what the model is judged on.
TERRAIN, WALL, ROOF, TREE, ROOF_CLUTTER, FACADE_DETAIL = 0, 1, 2, 3, 4, 5
LABEL_NAMES = {TERRAIN: "terrain", WALL: "wall", ROOF: "roof", TREE: "tree", ROOF_CLUTTER: "roof clutter", FACADE_DETAIL: "facade detail"}
BUILDING_LABELS = (WALL, ROOF, ROOF_CLUTTER, FACADE_DETAIL)


@dataclass
class SceneMesh:
    vertices: np.ndarray  # (V, 3) float64, ENU metres
    triangles: np.ndarray  # (T, 3) int32 indices into vertices
    labels: np.ndarray  # (T,) uint8, one of the constants above

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.triangles = np.asarray(self.triangles, dtype=np.int32).reshape(-1, 3)
        self.labels = np.asarray(self.labels, dtype=np.uint8).reshape(-1)
        if len(self.labels) != len(self.triangles):
            raise ValueError(f"SceneMesh: {len(self.triangles)} triangles but {len(self.labels)} labels")

    @classmethod
    def concatenate(cls, parts: list["SceneMesh"]) -> "SceneMesh":
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return cls(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]),
            np.concatenate([p.labels for p in parts]),
        )

    def select(self, labels) -> "SceneMesh":
        keep = np.isin(self.labels, labels)
        return SceneMesh(self.vertices, self.triangles[keep], self.labels[keep])

    def triangle_areas(self) -> np.ndarray:
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

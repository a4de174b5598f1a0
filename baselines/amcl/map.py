"""The map AMCL localizes against: an occupancy grid, its distance field and the likelihood-field table.

Sources: a nav_msgs/OccupancyGrid row (the bag's `/map`), a map_server YAML + image pair (trinary mode:
p = (255 - pixel) / 255, or pixel / 255 with negate; p > occupied_thresh -> occupied, p < free_thresh -> free,
else unknown; image row 0 is the top of the map), or a scenario's world rasterised by graphfuse.sim.mapping.

Distance field: d(cell) = Euclidean distance from the cell centre to the nearest occupied cell centre
(scipy.ndimage.distance_transform_edt), capped at laser_likelihood_max_dist as nav2 does. The tables are
padded with one cell of "far" (d = max_dist) all round, so a beam endpoint off the map reads the far value
after a clip instead of a branch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphfuse.config import load_yaml
from graphfuse.errors import GraphfuseError
from graphfuse.recording import Topic
from graphfuse.transforms import quat_to_rpy

OCCUPIED, FREE, UNKNOWN = 100, 0, -1


@dataclass
class OccupancyMap:
    grid: np.ndarray          # (H, W) int8: 0 free, 100 occupied, -1 unknown (ROS values >= 50 count occupied)
    resolution: float         # metres per cell
    origin: tuple             # (x, y, yaw) of cell (0, 0)'s lower-left corner in the map frame
    frame_id: str = "map"
    source: str = ""

    @property
    def shape(self):
        return self.grid.shape

    @property
    def occupied(self) -> np.ndarray:
        return self.grid >= 50

    @property
    def free(self) -> np.ndarray:
        return (self.grid >= 0) & (self.grid < 50)

    # ---------------------------------------------------------------- sources
    @classmethod
    def from_topic(cls, topic: Topic, row: int = -1) -> "OccupancyMap":
        """One row (default: the newest) of a nav_msgs/OccupancyGrid topic."""
        if len(topic) == 0:
            raise GraphfuseError(f"{topic.name}: the map topic has no messages")
        i = np.arange(len(topic))[row]
        W, H = int(topic["width"][i]), int(topic["height"][i])
        res = float(topic["resolution"][i])
        if W <= 0 or H <= 0 or not res > 0:
            raise GraphfuseError(f"{topic.name}: map message {i}: expected width, height > 0 and resolution > 0, "
                                 f"found {W} x {H} at {res}")
        grid = np.asarray(topic["data"][i, : W * H], np.int8).reshape(H, W)
        px, py = topic["origin_position"][i, :2]
        yaw = float(quat_to_rpy(topic["origin_orientation"][i])[2])
        return cls(grid.copy(), res, (float(px), float(py), yaw), str(topic.frame_id[i]) or "map", topic.name)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "OccupancyMap":
        """A map_server map: YAML (image, resolution, origin, negate, occupied_thresh, free_thresh[, mode])."""
        from PIL import Image

        p = Path(path)
        doc = load_yaml(p, "map file")
        if not isinstance(doc, dict):
            raise GraphfuseError(f"{p}: expected a mapping (image, resolution, origin, ...), found {type(doc).__name__}")
        for key in ("image", "resolution", "origin"):
            if key not in doc:
                raise GraphfuseError(f"{p}: {key}: required key is missing")
        res = doc["resolution"]
        if isinstance(res, bool) or not isinstance(res, (int, float)) or not res > 0:
            raise GraphfuseError(f"{p}: resolution: expected a number > 0, found {res!r}")
        origin = doc["origin"]
        if not (isinstance(origin, list) and len(origin) == 3 and all(isinstance(v, (int, float)) for v in origin)):
            raise GraphfuseError(f"{p}: origin: expected [x, y, yaw], found {origin!r}")
        mode = doc.get("mode", "trinary")
        if mode not in ("trinary", "scale"):
            raise GraphfuseError(f"{p}: mode: expected 'trinary' or 'scale' ('raw' is not supported), found {mode!r}")
        occ_t, free_t = float(doc.get("occupied_thresh", 0.65)), float(doc.get("free_thresh", 0.196))
        if not 0 <= free_t < occ_t <= 1:
            raise GraphfuseError(f"{p}: free_thresh/occupied_thresh: expected 0 <= free < occupied <= 1, "
                                 f"found {free_t}, {occ_t}")
        img_path = (p.parent / str(doc["image"])).resolve()
        if not img_path.exists():
            raise GraphfuseError(f"{p}: image: no such file {img_path}")
        try:
            img = np.asarray(Image.open(img_path).convert("L"), np.float64)
        except Exception as e:
            raise GraphfuseError(f"{img_path}: cannot read the map image: {e}") from None
        occ = img / 255.0 if doc.get("negate", 0) else (255.0 - img) / 255.0
        grid = np.full(img.shape, UNKNOWN, np.int8)
        if mode == "trinary":
            grid[occ > occ_t] = OCCUPIED
            grid[occ < free_t] = FREE
        else:   # scale: intermediate values as percentages
            mid = (occ >= free_t) & (occ <= occ_t)
            grid[mid] = np.round(99 * (occ[mid] - free_t) / (occ_t - free_t)).astype(np.int8)
            grid[occ > occ_t] = OCCUPIED
            grid[occ < free_t] = FREE
        return cls(np.flipud(grid).copy(), float(res), tuple(float(v) for v in origin), "map", str(p))

    @classmethod
    def from_scenario(cls, sc: dict, resolution: float = 0.05) -> "OccupancyMap":
        from graphfuse.sim.mapping import rasterise_world
        grid, (ox, oy) = rasterise_world(sc["world"], resolution)
        return cls(grid, resolution, (ox, oy, 0.0), "map", f"scenario {sc.get('name', '')}")

    def save_yaml(self, path: str | Path) -> Path:
        """Write map_server's YAML + PGM pair (trinary; unknown as 205), the inverse of from_yaml."""
        from PIL import Image

        p = Path(path)
        img = np.full(self.grid.shape, 205, np.uint8)
        img[self.free] = 254
        img[self.occupied] = 0
        pgm = p.with_suffix(".pgm")
        Image.fromarray(np.flipud(img)).save(pgm)
        ox, oy, oyaw = self.origin
        p.write_text(f"image: {pgm.name}\nmode: trinary\nresolution: {self.resolution}\n"
                     f"origin: [{ox}, {oy}, {oyaw}]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
        return p

    # ---------------------------------------------------------------- derived fields
    def distance_field(self, max_dist: float) -> np.ndarray:
        """(H, W) metres to the nearest occupied cell, capped at max_dist (max_dist everywhere if none)."""
        from scipy.ndimage import distance_transform_edt
        occ = self.occupied
        if not occ.any():
            return np.full(self.grid.shape, float(max_dist))
        return np.minimum(distance_transform_edt(~occ) * self.resolution, max_dist)

    def free_cells(self) -> np.ndarray:
        """Flat indices of free cells (where global localization and recovery draw particles)."""
        idx = np.flatnonzero(self.free.reshape(-1))
        if idx.size == 0:
            raise GraphfuseError(f"{self.source or 'map'}: the map has no free cells to draw particles from")
        return idx


@dataclass
class LikelihoodField:
    """The map in grid units for the laser model: a padded per-cell table and the world->grid transform.

    table[j + 1, i + 1] holds f(d(i, j)) where f is fixed per model (see filter.likelihood_table); the extra
    ring holds f(max_dist)."""
    table: np.ndarray         # (H + 2, W + 2) float64, row-major
    width: int                # padded width W + 2
    height: int
    resolution: float
    origin: tuple             # map origin (x, y, yaw)

    def to_grid(self, poses: np.ndarray) -> np.ndarray:
        """Poses (N, 3) in the map frame -> (gx, gy, yaw) in padded-cell units of the grid frame."""
        ox, oy, oyaw = self.origin
        c, s = math.cos(oyaw), math.sin(oyaw)
        dx, dy = poses[:, 0] - ox, poses[:, 1] - oy
        gx = (c * dx + s * dy) / self.resolution + 1.0
        gy = (-s * dx + c * dy) / self.resolution + 1.0
        return np.stack([gx, gy, poses[:, 2] - oyaw], axis=1)


def pad_far(values: np.ndarray, far: float) -> np.ndarray:
    out = np.full((values.shape[0] + 2, values.shape[1] + 2), far, np.float64)
    out[1:-1, 1:-1] = values
    return out

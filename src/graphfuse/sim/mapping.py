"""The scenario world as a map a localizer reads: an occupancy grid (nav_msgs/OccupancyGrid on `/map`).

Rasterisation (ROS conventions: row-major, row 0 at the origin, i.e. the lowest y; values 0 free, 100 occupied,
-1 unknown; the origin is the lower-left corner of cell (0, 0)):
- walls and polygon edges are sampled every resolution/4 along their length; every cell a sample falls in is
  occupied, so a wall is one or two cells thick whatever its slope;
- a polygon's interior is occupied (polygons are solid obstacles in the simulator's ray caster too);
- poles (landmarks) occupy the cells whose centre is within landmark_radius of the pole, plus the cell holding
  the pole's centre (a pole thinner than a cell is still on the map);
- free = the non-occupied cells not connected to the grid border (the inside of the walls); when nothing is
  enclosed (an open yard), every non-occupied cell is free. Everything else is unknown.

The grid spans the world's bounding box plus `margin` on every side; cell centres lie on multiples of the
resolution.
"""
from __future__ import annotations

import numpy as np

from graphfuse.recording import Topic

MAP_TOPIC = "/map"
OCCUPIED, FREE, UNKNOWN = 100, 0, -1


def _world_points(world: dict) -> np.ndarray:
    pts = [np.asarray(w, float).reshape(2, 2) for w in world.get("walls", [])]
    pts += [np.asarray(p, float).reshape(-1, 2) for p in world.get("polygons", [])]
    pts += [np.asarray(world.get("landmarks", []), float).reshape(-1, 2)]
    pts = [p for p in pts if p.size]
    return np.vstack(pts) if pts else np.zeros((0, 2))


def rasterise_world(world: dict, resolution: float = 0.05, margin: float = 1.0):
    """(grid (H, W) int8, origin (x, y)) of the scenario's [world] table at `resolution` metres per cell."""
    from matplotlib.path import Path as MplPath
    from scipy import ndimage

    if resolution <= 0:
        raise ValueError(f"map resolution: expected > 0, found {resolution}")
    pts = _world_points(world)
    if len(pts) == 0:
        raise ValueError("the scenario world has no walls, polygons or landmarks: nothing to map")
    # Cell centres on multiples of the resolution, so a wall on such a line is rasterised centred on it
    # (cell edges there would put it half a cell to one side and bias every range by res / 2).
    lo = (np.floor((pts.min(axis=0) - margin) / resolution) - 0.5) * resolution
    hi = pts.max(axis=0) + margin
    W, H = (np.ceil((hi - lo) / resolution).astype(int) + 1).tolist()
    occ = np.zeros((H, W), bool)

    def mark(xy: np.ndarray) -> None:
        ij = np.floor((xy - lo) / resolution).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        occ[ij[ok, 1], ij[ok, 0]] = True

    segs = [np.asarray(w, float) for w in world.get("walls", [])]
    for poly in world.get("polygons", []):
        p = np.asarray(poly, float)
        segs += [np.concatenate([p[i], p[(i + 1) % len(p)]]) for i in range(len(p))]
    for s in segs:
        n = int(np.ceil(np.hypot(s[2] - s[0], s[3] - s[1]) / (resolution / 4))) + 1
        u = np.linspace(0.0, 1.0, n)[:, None]
        mark(s[:2] + u * (s[2:] - s[:2]))
    # Area fills, each only over the cells of its own bounding box (cell centres tested).
    def box(xy_lo, xy_hi):
        i0, j0 = np.clip(np.floor((np.asarray(xy_lo) - lo) / resolution).astype(int) - 1, 0, [W, H])
        i1, j1 = np.clip(np.ceil((np.asarray(xy_hi) - lo) / resolution).astype(int) + 1, 0, [W, H])
        cx = lo[0] + (np.arange(i0, i1) + 0.5) * resolution
        cy = lo[1] + (np.arange(j0, j1) + 0.5) * resolution
        return (slice(j0, j1), slice(i0, i1)), np.stack(np.meshgrid(cx, cy), axis=-1)

    for poly in world.get("polygons", []):
        p = np.asarray(poly, float)
        sl, centres = box(p.min(axis=0), p.max(axis=0))
        occ[sl] |= MplPath(p).contains_points(centres.reshape(-1, 2)).reshape(centres.shape[:2])
    r = float(world.get("landmark_radius", 0.05))
    for c in np.asarray(world.get("landmarks", []), float).reshape(-1, 2):
        sl, centres = box(c - r, c + r)
        occ[sl] |= np.hypot(centres[..., 0] - c[0], centres[..., 1] - c[1]) <= r
        mark(c[None, :])
    labels, n = ndimage.label(~occ)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    inside = np.isin(labels, border[border > 0], invert=True) & (labels > 0)
    free = inside if inside.any() else ~occ
    grid = np.full((H, W), UNKNOWN, np.int8)
    grid[free] = FREE
    grid[occ] = OCCUPIED
    return grid, (float(lo[0]), float(lo[1]))


def grid_topic(grid: np.ndarray, resolution: float, origin_xy, stamp_ns: int, frame_id: str = "map",
               name: str = MAP_TOPIC, origin_yaw: float = 0.0) -> Topic:
    """One nav_msgs/OccupancyGrid message as a Topic (columns as in graphfuse.io.messages.OccupancyGridRows)."""
    H, W = grid.shape
    q = np.array([0.0, 0.0, np.sin(origin_yaw / 2), np.cos(origin_yaw / 2)])
    st = np.array([int(stamp_ns)], np.int64)
    return Topic(name, "nav_msgs/msg/OccupancyGrid", st, st.copy(), np.array([frame_id]), {
        "map_load_time": st.copy(),
        "resolution": np.array([float(np.float32(resolution))]),      # float32 on the wire
        "width": np.array([W], np.int64), "height": np.array([H], np.int64),
        "origin_position": np.array([[float(origin_xy[0]), float(origin_xy[1]), 0.0]]),
        "origin_orientation": q[None, :],
        "data": np.ascontiguousarray(grid, np.int8).reshape(1, H * W),
    })


def occupancy_grid_topic(sc: dict, resolution: float = 0.05, margin: float = 1.0) -> Topic:
    """`/map` for a validated scenario: the rasterised world, stamped at the bag start (a latched map)."""
    grid, origin = rasterise_world(sc["world"], resolution, margin)
    return grid_topic(grid, resolution, origin, int(round(sc["start_time"] * 1e9)))

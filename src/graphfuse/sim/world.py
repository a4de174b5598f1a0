"""The 2D world: wall segments (polygons are split into their edges) and pole landmarks, with ray casting."""
from __future__ import annotations

import numpy as np


class World:
    def __init__(self, walls: list, polygons: list, landmarks: list, landmark_radius: float):
        segs = [list(map(float, w)) for w in walls]
        for poly in polygons:
            pts = [list(map(float, p)) for p in poly]
            segs += [pts[i] + pts[(i + 1) % len(pts)] for i in range(len(pts))]
        seg = np.array(segs, float).reshape(-1, 4)
        self.p = seg[:, :2]
        self.e = seg[:, 2:] - seg[:, :2]
        self.landmarks = np.array(landmarks, float).reshape(-1, 2)
        self.radius = float(landmark_radius)
        self.polygons = [np.asarray(poly, float).reshape(-1, 2) for poly in polygons]

    @property
    def segments(self) -> np.ndarray:
        return np.hstack([self.p, self.p + self.e])

    def nearest(self, points) -> tuple[np.ndarray, np.ndarray]:
        """For points (N, 2): the distance to the nearest obstacle surface (wall, polygon edge or pole; inf
        in an empty world) and the nearest point on it (N, 2)."""
        q = np.asarray(points, float).reshape(-1, 2)
        best = np.full(len(q), np.inf)
        where = np.full((len(q), 2), np.nan)
        for (px, py), (ex, ey) in zip(self.p.tolist(), self.e.tolist()):
            ee = ex * ex + ey * ey
            u = np.clip(((q[:, 0] - px) * ex + (q[:, 1] - py) * ey) / ee, 0.0, 1.0) if ee > 0 else np.zeros(len(q))
            c = np.stack([px + u * ex, py + u * ey], axis=1)
            d = np.hypot(q[:, 0] - c[:, 0], q[:, 1] - c[:, 1])
            closer = d < best
            best[closer], where[closer] = d[closer], c[closer]
        for cx, cy in self.landmarks.tolist():
            m = np.hypot(q[:, 0] - cx, q[:, 1] - cy)
            d = m - self.radius
            closer = d < best
            safe = np.where(m > 0, m, 1.0)
            c = np.stack([cx + (q[:, 0] - cx) / safe * self.radius, cy + (q[:, 1] - cy) / safe * self.radius], 1)
            best[closer], where[closer] = d[closer], c[closer]
        return best, where

    def inside_solid(self, points) -> np.ndarray:
        """Per point (N, 2): inside a polygon (a solid obstacle) or a pole."""
        from matplotlib.path import Path as MplPath

        q = np.asarray(points, float).reshape(-1, 2)
        out = np.zeros(len(q), bool)
        for poly in self.polygons:
            out |= MplPath(poly).contains_points(q)
        for cx, cy in self.landmarks.tolist():
            out |= np.hypot(q[:, 0] - cx, q[:, 1] - cy) <= self.radius
        return out

    def raycast(self, origin, angles: np.ndarray) -> np.ndarray:
        """Distance from `origin` (x, y) along world-frame `angles` (B,) to the first wall or pole; inf if none."""
        return self.raycast_many(np.asarray(origin, float)[None, :], np.asarray(angles, float)[None, :])[0]

    def raycast_many(self, origins: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """Ray cast for S origins (S, 2) and beam angles (S, B) at once: distances (S, B)."""
        S, Bm = angles.shape
        dx, dy = np.cos(angles), np.sin(angles)                              # (S, B)
        best = np.full((S, Bm), np.inf)
        ox, oy = origins[:, 0:1], origins[:, 1:2]
        # One wall at a time keeps the temporaries (S, B)-sized and in cache.
        # o + t d = p + u e  ->  t = (q x e) / (d x e), u = (q x d) / (d x e), q = p - o
        for (px, py), (ex, ey) in zip(self.p.tolist(), self.e.tolist()):
            qx, qy = px - ox, py - oy                                        # (S, 1)
            dxe = dx * ey - dy * ex
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dxe
                t = (qx * ey - qy * ex) * inv
                u = (qx * dy - qy * dx) * inv
            hit = (t > 1e-9) & (u >= 0.0) & (u <= 1.0) & (np.abs(dxe) > 1e-12)
            np.minimum(best, np.where(hit, t, np.inf), out=best)
        for cx, cy in self.landmarks.tolist():
            # |o + t d - c|^2 = r^2 with unit d: t = b - sqrt(b^2 - (|m|^2 - r^2)), b = m . d, m = c - o
            mx, my = cx - ox, cy - oy
            bb = mx * dx + my * dy
            disc = bb ** 2 - (mx ** 2 + my ** 2 - self.radius ** 2)
            with np.errstate(invalid="ignore"):
                t = bb - np.sqrt(disc)
            np.minimum(best, np.where((disc >= 0) & (t > 1e-9), t, np.inf), out=best)
        return best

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

    @property
    def segments(self) -> np.ndarray:
        return np.hstack([self.p, self.p + self.e])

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

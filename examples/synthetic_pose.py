"""Seeded synthetic depth + IR images of an upper body in front of a workbench, with heatmap labels.

Nothing can be downloaded here, so the pose example makes its own data. Each sample is a
deterministic function of (seed, index): a camera looks at a person (8 joints of the
thesis' figure 1.2: head, neck, shoulders, elbows, hands) at 1.2-3.2 m, arms posed at
random, with a wall, a workbench and boxes behind. Depth gets distance-dependent noise
and dropouts; IR is reflectance / distance², clipped as in §7.2; both are scaled to [0, 1].
Labels follow appendix A.3.4: one Gaussian per joint, sigma = 2.5 * scale_j * (4 - z) * X / 100.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

JOINTS = ["head", "neck", "r_shoulder", "l_shoulder", "r_elbow", "l_elbow", "r_hand", "l_hand"]
# (joint, joint, radius in metres, clothed): head-neck, neck-shoulders, upper arms, forearms
LIMBS = [(0, 1, 0.06, False), (1, 2, 0.09, True), (1, 3, 0.09, True), (2, 4, 0.05, True), (3, 5, 0.05, True),
         (4, 6, 0.04, False), (5, 7, 0.04, False)]
JOINT_SCALE = np.array([1.2, 0.8, 1.0, 1.0, 0.9, 0.9, 1.0, 1.0])  # blob size per joint (A.3.4 "scaling")
MAX_DEPTH = 4.5  # metres mapped to 1.0
IR_CLIP = 0.9  # IR intensity clip before normalization (the thesis clips at 7,000 raw units)


@dataclass
class Sample:
    image: np.ndarray  # (2, S, S) float32: depth, IR in [0, 1]
    heatmaps: np.ndarray  # (8, S/4, S/4) float32
    joints: np.ndarray  # (8, 2) float32, (x, y) in input pixels
    depth: np.ndarray  # (8,) metres


def _project(points: np.ndarray, size: int) -> np.ndarray:
    focal = 1.1 * size
    return np.stack([focal * points[:, 0] / points[:, 2] + size / 2, focal * points[:, 1] / points[:, 2] + size / 2], 1)


def _skeleton(rng: np.random.Generator) -> np.ndarray:
    """8 joints in camera coordinates (metres, y down)."""
    z = rng.uniform(1.2, 3.2)
    neck = np.array([rng.uniform(-0.25, 0.25) * z / 2, rng.uniform(-0.25, -0.05), z])
    tilt = rng.uniform(-0.15, 0.15)
    head = neck + [0.2 * np.sin(tilt), -0.2 * np.cos(tilt), rng.uniform(-0.03, 0.03)]
    joints = [head, neck]
    shoulders = [neck + [-0.18, 0.05, 0.0], neck + [0.18, 0.05, 0.0]]
    joints += shoulders
    elbows, hands = [], []
    for side, shoulder in zip((-1, 1), shoulders):
        a = rng.uniform(-0.3, 2.6)  # angle from hanging down, outward positive
        d = rng.uniform(-0.6, 0.6)  # reaching forward (towards the camera) or back
        upper = np.array([side * np.sin(a) * np.cos(d), np.cos(a) * np.cos(d), -np.sin(d)]) * 0.3
        elbow = shoulder + upper
        b = a + rng.uniform(-1.6, 1.6)
        e = d + rng.uniform(-0.8, 0.8)
        fore = np.array([side * np.sin(b) * np.cos(e), np.cos(b) * np.cos(e), -np.sin(e)]) * 0.28
        elbows.append(elbow)
        hands.append(elbow + fore)
    return np.array(joints + elbows + hands)


class _Canvas:
    """Z-buffered rasterizer of capsules, discs and boxes on a pixel grid."""

    def __init__(self, size: int):
        self.size = size
        self.y, self.x = np.mgrid[0:size, 0:size].astype(np.float32) + 0.5
        self.depth = np.full((size, size), np.inf, np.float32)
        self.reflect = np.zeros((size, size), np.float32)

    def _put(self, mask, depth, reflect):
        closer = mask & (depth < self.depth)
        self.depth[closer] = depth[closer]
        self.reflect[closer] = reflect

    def capsule(self, p0, p1, z0, z1, radius_px, reflect, metres_per_px):
        d = p1 - p0
        length2 = max(float(d @ d), 1e-6)
        t = np.clip(((self.x - p0[0]) * d[0] + (self.y - p0[1]) * d[1]) / length2, 0, 1)
        dx, dy = self.x - (p0[0] + t * d[0]), self.y - (p0[1] + t * d[1])
        dist2 = dx * dx + dy * dy
        mask = dist2 < radius_px**2
        bulge = np.sqrt(np.maximum(radius_px**2 - dist2, 0)) * metres_per_px
        self._put(mask, z0 + t * (z1 - z0) - bulge, reflect)

    def box(self, x0, y0, x1, y1, depth, reflect):
        mask = (self.x >= x0) & (self.x < x1) & (self.y >= y0) & (self.y < y1)
        self._put(mask, np.broadcast_to(np.float32(depth), mask.shape), reflect)


def render(index: int, seed: int = 0, size: int = 128) -> Sample:
    rng = np.random.default_rng([seed, index])
    joints3d = _skeleton(rng)
    joints2d = _project(joints3d, size)
    canvas = _Canvas(size)
    s = size
    canvas.box(0, 0, s, s, rng.uniform(3.6, 4.3), rng.uniform(0.2, 0.4))  # wall
    bench_top = rng.uniform(0.55, 0.8) * s
    canvas.box(0, bench_top, s, s, joints3d[1, 2] + rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.6))  # workbench
    for _ in range(rng.integers(2, 6)):  # clutter on the bench and the wall
        w, h = rng.uniform(0.05, 0.25) * s, rng.uniform(0.05, 0.2) * s
        x0 = rng.uniform(-0.1, 1.0) * s
        y0 = rng.uniform(0.0, 1.0) * s
        canvas.box(x0, y0, x0 + w, y0 + h, rng.uniform(2.0, 4.0), rng.uniform(0.2, 0.9))
    z = joints3d[:, 2]
    px_per_m = 1.1 * s / z.mean()
    m_per_px = 1.0 / px_per_m
    skin, cloth = rng.uniform(0.6, 0.9), rng.uniform(0.3, 0.8)
    neck2d = joints2d[1]
    hips = neck2d + [0, 0.75 * px_per_m]
    canvas.capsule(neck2d + [0, 0.12 * px_per_m], hips, z[1] + 0.05, z[1] + 0.08, 0.17 * px_per_m, cloth, m_per_px)
    for a, b, radius, clothed in LIMBS:
        canvas.capsule(joints2d[a], joints2d[b], z[a], z[b], radius * px_per_m, cloth if clothed else skin, m_per_px)
    canvas.capsule(joints2d[0], joints2d[0], z[0], z[0], 0.1 * px_per_m, skin, m_per_px)  # head
    for hand in (6, 7):
        canvas.capsule(joints2d[hand], joints2d[hand], z[hand], z[hand], 0.05 * px_per_m, skin, m_per_px)

    depth = canvas.depth + rng.normal(0, 1, canvas.depth.shape).astype(np.float32) * 0.003 * canvas.depth**2
    ir = canvas.reflect / np.maximum(canvas.depth, 0.5) ** 2 * 3.0
    ir = ir * (1 + rng.normal(0, 0.05, ir.shape).astype(np.float32))
    dropout = rng.random(depth.shape) < 0.01
    depth[dropout] = 0.0
    ir[dropout] = 0.0
    depth = np.clip(depth / MAX_DEPTH, 0, 1)
    ir = np.clip(ir, 0, IR_CLIP) / IR_CLIP
    return Sample(np.stack([depth, ir]).astype(np.float32), heatmaps(joints2d, z, size), joints2d.astype(np.float32),
                  z.astype(np.float32))


def heatmaps(joints2d: np.ndarray, z: np.ndarray, size: int) -> np.ndarray:
    """A.3.4 at the network's output resolution (a quarter of the input)."""
    out = size // 4
    y, x = np.mgrid[0:out, 0:out].astype(np.float32) + 0.5
    maps = np.zeros((len(joints2d), out, out), np.float32)
    for j, ((u, v), depth) in enumerate(zip(joints2d / 4, z)):
        sigma = max(2.5 * JOINT_SCALE[j] * (4 - depth) * out / 100, 0.5)
        maps[j] = np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))
    return maps


class PoseDataset(torch.utils.data.Dataset):
    """Sample i of seed s is always the same image; different seeds give disjoint sets."""

    def __init__(self, count: int, seed: int = 0, size: int = 128):
        self.count, self.seed, self.size = count, seed, size

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int):
        sample = render(index, self.seed, self.size)
        return torch.from_numpy(sample.image), torch.from_numpy(sample.heatmaps), torch.from_numpy(sample.joints)


def batch(count: int, seed: int, size: int = 128) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    samples = [render(i, seed, size) for i in range(count)]
    return (torch.from_numpy(np.stack([s.image for s in samples])), torch.from_numpy(np.stack([s.heatmaps for s in samples])),
            torch.from_numpy(np.stack([s.joints for s in samples])))

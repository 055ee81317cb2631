"""A built-in sample animation: a bending, breathing tube (for the demo and the tests)."""

from __future__ import annotations

import numpy as np

from codec.animation import Animation, Faces


def sample_animation(
    frames: int = 48, rings: int = 40, segments: int = 24, fps: float = 24.0
) -> Animation:
    """A closed-cap tube of `rings x segments` vertices (+2 cap centres) that bends and pulses.

    positions: `(frames, rings * segments + 2, 3)` float32; triangle faces.
    """
    if frames < 1 or rings < 2 or segments < 3:
        raise ValueError("need frames >= 1, rings >= 2, segments >= 3")
    r = np.arange(rings)
    s = np.arange(segments)
    h = r / (rings - 1)  # 0..1 along the tube
    ang = 2 * np.pi * s / segments
    t = np.arange(frames)[:, None, None] / max(fps, 1.0)
    bend = 0.9 * np.sin(2 * np.pi * 0.5 * t) * h[None, :, None] ** 2
    radius = 0.2 * (1.0 + 0.15 * np.sin(2 * np.pi * (1.5 * t - 2.0 * h[None, :, None])))
    shape = (frames, rings, segments)
    sway = np.sin(bend) * h[None, :, None]
    x = np.broadcast_to(radius * np.cos(ang)[None, None, :] + sway, shape)
    y = np.broadcast_to(radius * np.sin(ang)[None, None, :] + 0.0 * bend, shape)
    z = np.broadcast_to(np.cos(bend) * h[None, :, None] * 2.0, shape)
    ring_pos = np.stack([x, y, z], axis=-1).reshape(frames, rings * segments, 3)
    bottom = ring_pos[:, :segments].mean(axis=1, keepdims=True)
    top = ring_pos[:, -segments:].mean(axis=1, keepdims=True)
    positions = np.concatenate([ring_pos, bottom, top], axis=1).astype(np.float32)

    tris = []
    for i in range(rings - 1):
        for j in range(segments):
            a = i * segments + j
            b = i * segments + (j + 1) % segments
            c = a + segments
            d = b + segments
            tris += [(a, b, d), (a, d, c)]
    nb, nt = rings * segments, rings * segments + 1
    for j in range(segments):
        tris.append((nb, (j + 1) % segments, j))
        top0 = (rings - 1) * segments
        tris.append((nt, top0 + j, top0 + (j + 1) % segments))
    return Animation(positions, Faces.from_triangles(np.array(tris)), fps=fps, name="sample-tube")

"""Procedural objects people photograph on tabletops, as plain data (JSON-able dicts).

Glass: bottles (shoulders and necks), cups, wine glasses with stems, jars, vases, bowls, flasks, all
surfaces of revolution of a random profile, hollow with a real wall (two interfaces: the profile runs up
the outside, over the lip and down the inside), some holding water; and solid boxes and prisms. Sizes 4-30
cm. Materials: smooth or slightly rough dielectrics (IOR 1.45-1.6), some tinted. Opaque distractors:
diffuse, plastic or metal boxes, cylinders and spheres.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

GLASS_KINDS = ("bottle", "cup", "wine_glass", "jar", "vase", "bowl", "flask", "box", "prism")
GLASS_WEIGHTS = (0.22, 0.13, 0.1, 0.12, 0.1, 0.07, 0.08, 0.1, 0.08)
OPAQUE_KINDS = ("box", "cylinder", "sphere")
# Hollow kinds that can hold water, and those that can lie on their side.
FILLABLE = ("bottle", "cup", "jar", "vase", "flask")
CAN_LIE = ("bottle", "jar", "flask", "box", "prism", "vase")


def lathe(profile: np.ndarray, segments: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of revolution about z of a profile (N, 2) of (r, z) that starts and ends on the axis.

    Returns vertices (V, 3) float32 and faces (F, 3) uint32 wound so that normals point outward.
    """
    if profile[0, 0] != 0.0 or profile[-1, 0] != 0.0:
        raise ValueError(f"a lathe profile must start and end on the axis (r = 0), got {profile.tolist()}")
    ang = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    inner = profile[1:-1]
    verts = [np.array([[0.0, 0.0, profile[0, 1]]])]
    for r, z in inner:
        verts.append(np.concatenate([r * ring, np.full((segments, 1), z)], axis=1))
    verts.append(np.array([[0.0, 0.0, profile[-1, 1]]]))
    V = np.concatenate(verts).astype(np.float32)
    n_rings, top = len(inner), len(V) - 1
    j, j1 = np.arange(segments), (np.arange(segments) + 1) % segments
    faces = [np.stack([np.zeros(segments, int), 1 + j1, 1 + j], 1)]  # bottom fan
    for k in range(n_rings - 1):
        a, b = 1 + k * segments, 1 + (k + 1) * segments
        faces += [np.stack([a + j, a + j1, b + j1], 1), np.stack([a + j, b + j1, b + j], 1)]
    last = 1 + (n_rings - 1) * segments
    faces.append(np.stack([last + j, last + j1, np.full(segments, top)], 1))  # top fan
    F = np.concatenate(faces).astype(np.int64)
    # Orientation check by signed volume: dielectrics need outward normals to know inside from outside.
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    if np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() < 0:
        F = F[:, ::-1]
    return V, F.astype(np.uint32)


def _smooth_curve(points: list[tuple[float, float]], n: int = 6) -> list[tuple[float, float]]:
    """Points (r, z) with each corner between two segments rounded by n samples of a quadratic Bezier."""
    out = [points[0]]
    for a, b, c in zip(points, points[1:], points[2:], strict=False):
        p0 = (np.asarray(a) + np.asarray(b)) / 2
        p2 = (np.asarray(b) + np.asarray(c)) / 2
        for t in np.linspace(0, 1, n):
            q = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * np.asarray(b) + t**2 * p2
            out.append((float(q[0]), float(q[1])))
    out.append(points[-1])
    return out


def outer_profile(kind: str, radius: float, height: float, rng: np.random.Generator):
    """The outside wall (r, z) from the bottom edge to the lip, and the height where the cavity starts."""
    r, h = radius, height
    u = rng.uniform
    if kind == "bottle":
        neck, body = r * u(0.25, 0.45), u(0.45, 0.7)
        pts = [(r * u(0.9, 1.0), 0), (r, 0.05 * h), (r, body * h), (r * u(0.6, 0.85), (body + 0.12) * h)]
        pts += [(neck, u(0.78, 0.86) * h), (neck, 0.95 * h), (neck * 1.15, h)]
        return _smooth_curve(pts), None
    if kind == "cup":
        rb = r * u(0.65, 1.0)
        return [(rb, 0.0), (r, h)], None
    if kind == "wine_glass":
        foot, stem, bowl0 = r * u(0.7, 1.0), r * u(0.07, 0.12), u(0.35, 0.55)
        pts = [
            (foot, 0.0),
            (foot, 0.006),
            (stem, 0.02),
            (stem, bowl0 * h),
            (r * u(0.8, 1.0), (bowl0 + 0.25) * h),
        ]
        pts += [(r, (bowl0 + 0.45) * h), (r * u(0.75, 0.95), h)]
        return _smooth_curve(pts), bowl0 * h + 0.004
    if kind == "jar":
        lip = r * u(0.75, 0.92)
        pts = [(r * 0.92, 0), (r, 0.06 * h), (r, 0.82 * h), (lip, 0.9 * h), (lip, h)]
        return _smooth_curve(pts), None
    if kind == "vase":
        zs = np.linspace(0, 1, 9)
        phase, freq = u(0, 2 * math.pi), u(0.7, 1.6)
        rs = r * (0.65 + 0.35 * np.sin(phase + freq * math.pi * zs))
        rs[-2:] = np.minimum(rs[-2:], r * u(0.3, 0.6))
        return _smooth_curve([(float(a), float(b * h)) for a, b in zip(rs, zs, strict=True)], 4), None
    if kind == "bowl":
        return _smooth_curve([(r * u(0.35, 0.55), 0), (r * u(0.8, 0.95), 0.45 * h), (r, h)]), None
    if kind == "flask":
        neck = r * u(0.18, 0.3)
        pts = [(r, 0.0), (r, 0.08 * h), (neck, u(0.6, 0.72) * h), (neck, 0.96 * h), (neck * 1.2, h)]
        return _smooth_curve(pts, 4), None
    raise ValueError(f"no lathe profile for object kind {kind!r}")


def hollow_profile(outer, wall: float, cavity_z: float | None) -> np.ndarray:
    """A closed (r, z) profile with a real wall: up the outside, over the lip, down the inside to the
    cavity's floor (at `cavity_z`, or the wall's thickness above the bottom)."""
    floor = wall if cavity_z is None else cavity_z
    inner = [(max(rr - wall, 0.25 * wall), z) for rr, z in outer[::-1] if z > floor]
    return np.array([(0.0, 0.0), *outer, *inner, (max(inner[-1][0], 0.25 * wall), floor), (0.0, floor)])


def water_profile(profile: np.ndarray, wall: float, level: float) -> np.ndarray:
    """The water inside a hollow profile up to height `level`: the cavity's inner wall, shrunk by a tenth
    of the wall so its surface never coincides with the glass."""
    n = len(profile)
    lip = int(np.argmax(profile[:, 1]))
    inner = profile[lip + 1 : n - 1][::-1]  # from the cavity floor up to the lip
    pts = [(max(r - 0.1 * wall, 1e-4), z + 0.1 * wall) for r, z in inner if z + 0.1 * wall < level]
    if len(pts) < 2:
        return np.zeros((0, 2))
    return np.array([(0.0, pts[0][1]), *pts, (pts[-1][0], level), (0.0, level)])


_SIZES = {  # kind: (radius range, height range) in metres
    "bottle": ((0.025, 0.05), (0.15, 0.3)),
    "cup": ((0.03, 0.05), (0.07, 0.13)),
    "wine_glass": ((0.03, 0.05), (0.12, 0.22)),
    "jar": ((0.03, 0.06), (0.06, 0.16)),
    "vase": ((0.03, 0.07), (0.12, 0.3)),
    "bowl": ((0.05, 0.11), (0.04, 0.1)),
    "flask": ((0.03, 0.06), (0.1, 0.2)),
    "box": ((0.02, 0.06), (0.04, 0.15)),
    "prism": ((0.02, 0.05), (0.05, 0.15)),
}
_TINTS = ((0.75, 0.95, 0.8), (0.85, 0.7, 0.5), (0.75, 0.85, 1.0), (0.95, 0.95, 0.8))


def sample_glass(kind: str, rng: np.random.Generator) -> dict[str, Any]:
    """One glass object's shape and material (not yet placed)."""
    (r0, r1), (h0, h1) = _SIZES[kind]
    radius, height = float(rng.uniform(r0, r1)), float(rng.uniform(h0, h1))
    o: dict[str, Any] = {"kind": kind, "radius": radius, "height": height, "glass": True}
    o["ior"] = float(rng.uniform(1.45, 1.6))
    o["roughness"] = float(rng.uniform(0.01, 0.08)) if rng.random() < 0.3 else 0.0
    o["tint"] = list(_TINTS[int(rng.integers(len(_TINTS)))]) if rng.random() < 0.25 else None
    o["profile"], o["water"], o["segments"] = None, None, 48
    if kind == "prism":
        o["segments"] = int(rng.integers(3, 7))
        o["profile"] = [[0, 0], [radius, 0], [radius, height], [0, height]]
    elif kind != "box":
        wall = float(rng.uniform(0.0015, 0.004))
        outer, cavity_z = outer_profile(kind, radius, height, rng)
        profile = hollow_profile(outer, wall, cavity_z)
        o["profile"] = profile.tolist()
        if kind in FILLABLE and rng.random() < 0.3:
            water = water_profile(profile, wall, float(rng.uniform(0.2, 0.8)) * height)
            o["water"] = water.tolist() if len(water) else None
    o["lying"] = bool(kind in CAN_LIE and rng.random() < 0.2)
    return o


def sample_opaque(rng: np.random.Generator) -> dict[str, Any]:
    """One opaque distractor: a diffuse, plastic or metal box, cylinder or sphere."""
    kind = str(rng.choice(OPAQUE_KINDS))
    radius, height = float(rng.uniform(0.02, 0.06)), float(rng.uniform(0.03, 0.15))
    look = str(rng.choice(("diffuse", "plastic", "metal"), p=(0.4, 0.4, 0.2)))
    o: dict[str, Any] = {"kind": kind, "radius": radius, "height": height, "glass": False, "look": look}
    o["color"] = rng.uniform(0.03, 0.95, 3).tolist()
    o["roughness"] = float(rng.uniform(0.05, 0.4))
    o["profile"] = [[0, 0], [radius, 0], [radius, height], [0, height]] if kind == "cylinder" else None
    o["segments"], o["water"], o["lying"] = 48, None, bool(kind == "cylinder" and rng.random() < 0.2)
    return o


def footprint(o: dict[str, Any]) -> float:
    """Radius of the object's footprint on the table (lying objects are as long as they are tall)."""
    r = o["radius"] * (1.45 if o["kind"] == "box" else 1.0)
    return max(r, o["height"] / 2) if o["lying"] else r

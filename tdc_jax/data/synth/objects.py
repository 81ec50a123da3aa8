"""Procedural objects people photograph on tabletops, as plain data (JSON-able dicts).

Glass: bottles (shoulders and necks), cups, wine glasses with stems, jars, vases, bowls, flasks, all
surfaces of revolution of a random profile, hollow with a real wall (two interfaces: the profile runs up
the outside, over the lip and down the inside), some holding water; and solid boxes and prisms. Sizes 4-30
cm. Materials: smooth or slightly rough dielectrics (IOR 1.45-1.6), some tinted; bottles and jars may wear
a printed label (a band around the body, part of the object's mask as in TransCG, whose objects carry
marker stickers, but opaque to the sensor) and an opaque cap (not in the mask).

Opaque objects, the negatives the mask head must learn (in real frames black, glossy and metal things lose
depth too): boxes, cylinders, spheres, books, phone-like slabs, mugs, cans and opaque bottles; diffuse,
plastic or metal, a third of them black or dark and glossy. `sensor_dropout` marks the surfaces a depth
camera's pattern does not come back from (metal, and black glossy plastic).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

GLASS_KINDS = ("bottle", "cup", "wine_glass", "jar", "vase", "bowl", "flask", "box", "prism")
GLASS_WEIGHTS = (0.22, 0.13, 0.1, 0.12, 0.1, 0.07, 0.08, 0.1, 0.08)
OPAQUE_KINDS = ("box", "cylinder", "sphere", "book", "phone", "mug", "can", "bottle")
OPAQUE_WEIGHTS = (0.16, 0.12, 0.08, 0.14, 0.1, 0.14, 0.12, 0.14)
# Hollow kinds that can hold water, and those that can lie on their side.
FILLABLE = ("bottle", "cup", "jar", "vase", "flask")
CAN_LIE = ("bottle", "jar", "flask", "box", "prism", "vase")


def lathe(profile: np.ndarray, segments: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of revolution about z of a profile (N, 2) of (r, z) that starts and ends on the axis.

    Returns vertices (V, 3) float32 and faces (F, 3) uint32 wound so that normals point outward.
    """
    if profile[0, 0] != 0.0 or profile[-1, 0] != 0.0:
        raise ValueError(f"a lathe profile must start and end on the axis (r = 0), got {profile.tolist()}")
    # A repeated point (where two rounded corners meet) makes a ring of zero-area faces, whose vertex
    # normals come out NaN and make rough glass return NaN samples: keep one of each run.
    keep = np.concatenate([[True], np.linalg.norm(np.diff(profile, axis=0), axis=1) > 1e-9])
    profile = profile[keep]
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


_OPAQUE_SIZES = {  # kind: (radius or half width, height or thickness) ranges in metres
    "box": ((0.02, 0.08), (0.03, 0.2)),
    "cylinder": ((0.02, 0.06), (0.03, 0.15)),
    "sphere": ((0.02, 0.06), (0.0, 0.0)),
    "book": ((0.06, 0.12), (0.01, 0.05)),
    "phone": ((0.033, 0.04), (0.007, 0.01)),
    "mug": ((0.035, 0.05), (0.08, 0.11)),
    "can": ((0.03, 0.034), (0.1, 0.125)),
    "bottle": ((0.025, 0.045), (0.15, 0.28)),
}
_LYING = {"cylinder": 0.2, "can": 0.15, "bottle": 0.25}


def sample_opaque(rng: np.random.Generator) -> dict[str, Any]:
    """One opaque object: a box, cylinder, sphere, book, phone, mug, can or bottle; diffuse, plastic or
    metal; a third black or dark and glossy (what a depth camera loses and a mask head mistakes for glass)."""
    kind = str(rng.choice(OPAQUE_KINDS, p=OPAQUE_WEIGHTS))
    (r0, r1), (h0, h1) = _OPAQUE_SIZES[kind]
    radius, height = float(rng.uniform(r0, r1)), float(rng.uniform(h0, h1))
    look = str(rng.choice(("diffuse", "plastic", "metal"), p=(0.4, 0.4, 0.2)))
    if kind in ("phone", "can"):
        look = "plastic" if kind == "phone" else "metal"
    dark = kind == "phone" or rng.random() < 0.33
    o: dict[str, Any] = {"kind": kind, "radius": radius, "height": height, "glass": False, "look": look}
    o["color"] = rng.uniform(0.005, 0.05) * rng.uniform(0.8, 1.0, 3) if dark else rng.uniform(0.03, 0.95, 3)
    o["color"] = o["color"].tolist()
    o["roughness"] = float(rng.uniform(0.02, 0.12) if dark else rng.uniform(0.05, 0.4))
    o["sensor_dropout"] = bool(look == "metal" or (dark and look == "plastic"))
    o["segments"], o["water"], o["profile"] = 48, None, None
    if kind in ("cylinder", "can"):
        o["profile"] = [[0, 0], [radius, 0], [radius, height], [0, height]]
    elif kind in ("mug", "bottle"):
        wall = float(rng.uniform(0.003, 0.006))
        outer, cavity_z = (
            ([(radius, 0.0), (radius, height)], None)
            if kind == "mug"
            else outer_profile(kind, radius, height, rng)
        )
        o["profile"] = hollow_profile(outer, wall, cavity_z).tolist()
    o["lying"] = bool(rng.random() < _LYING.get(kind, 0.0))
    return o


def sample_attachments(glass: dict[str, Any], index: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    """A glass bottle's or jar's printed label (a band around its body; `part_of` its index, so in its
    mask) and opaque cap (not in the mask), as objects placed with it."""
    out: list[dict[str, Any]] = []
    if glass["kind"] not in ("bottle", "jar") or glass["lying"]:
        return out
    r, h = glass["radius"], glass["height"]
    if rng.random() < 0.35:  # an open tube (Mitsuba's cylinder) just outside the straight body
        z0 = float(rng.uniform(0.1, 0.2)) * h
        label = _attached("label", r * 1.01, float(rng.uniform(0.12, 0.22)) * h, rng, index, None)
        out.append(label | {"z0": z0})
    if rng.random() < 0.4:
        lip = max(p[0] for p in glass["profile"] if p[1] >= h - 1e-6)
        rc, hc = lip * 1.15, float(rng.uniform(0.012, 0.03))
        out.append(_attached("cap", rc, hc, rng, None, [[0, h], [rc, h], [rc, h + hc], [0, h + hc]]))
    return out


def _attached(kind: str, radius: float, height: float, rng, part_of: int | None, profile) -> dict[str, Any]:
    look = str(rng.choice(("diffuse", "plastic", "metal"), p=(0.5, 0.35, 0.15)))
    return {
        "kind": kind,
        "radius": radius,
        "height": height,
        "glass": False,
        "look": look,
        "color": rng.uniform(0.02, 0.95, 3).tolist(),
        "roughness": float(rng.uniform(0.05, 0.4)),
        "sensor_dropout": look == "metal",
        "segments": 48,
        "water": None,
        "profile": profile,
        "lying": False,
        "part_of": part_of,
    }


def footprint(o: dict[str, Any]) -> float:
    """Radius of the object's footprint on the table (lying objects are as long as they are tall)."""
    r = o["radius"] * {"box": 1.45, "book": 1.6, "phone": 2.3}.get(o["kind"], 1.0)
    return max(r, o["height"] / 2) if o["lying"] else r

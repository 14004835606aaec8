"""World-space procedural textures.

Every texture is a function of the 3-D hit point (in the object's own frame), never of the pixel,
so a surface looks the same from every frame: photometric self-supervision relies on that.
Detail finer than a pixel's footprint is faded out (an analytic level of detail), which keeps
distant surfaces from shimmering between frames.
"""

from __future__ import annotations

import numpy as np

from hybriddepth.data.synthetic import scene as S

_PRIMES = (np.uint32(73856093), np.uint32(19349663), np.uint32(83492791))
_MIX = np.uint32(0x45D9F3B)
_SHIFT = np.uint32(16)


# The lattice hash: a 32-bit hash of an integer point (x, y, z) and a seed, the xor of one term
# per axis (``_lattice``) mixed by ``_avalanche``. Coordinates and seed are taken modulo 2^32 and
# every product wraps there: uint32 arithmetic's wrap-around is the hash's reduction.
def _lattice(i: np.ndarray, axis: int) -> np.ndarray:
    """The hash's term of integer coordinates ``i`` (int64) on ``axis``, modulo 2^32."""
    return i.astype(np.uint32) * _PRIMES[axis]


def _avalanche(h: np.ndarray, seed: int) -> np.ndarray:
    """The xor of a lattice point's three terms -> pseudo-random float in [0, 1)."""
    h = h ^ np.uint32(seed & 0xFFFFFFFF)
    for _ in range(2):
        h ^= h >> _SHIFT
        h *= _MIX
    h ^= h >> _SHIFT
    return (h & np.uint32(0xFFFFFF)).astype(np.float64) / float(1 << 24)


def value_noise(points: np.ndarray, frequency: float, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1) at ``frequency`` cycles per metre; points (N, 3) -> (N,)."""
    q = points * frequency
    base = np.floor(q)
    f = q - base
    w = f * f * (3.0 - 2.0 * f)
    i = base.astype(np.int64)
    # each axis's hash terms and weights at the cell's two corners, computed once for all eight
    terms = [(_lattice(i[:, a], a), _lattice(i[:, a] + 1, a)) for a in range(3)]
    weights = [(1.0 - w[:, a], w[:, a]) for a in range(3)]
    out = np.zeros(len(points))
    for dx in (0, 1):
        for dy in (0, 1):
            wxy = weights[0][dx] * weights[1][dy]
            hxy = terms[0][dx] ^ terms[1][dy]
            for dz in (0, 1):
                out += wxy * weights[2][dz] * _avalanche(hxy ^ terms[2][dz], seed)
    return out


def fbm(
    points: np.ndarray, footprint: np.ndarray, seed: int, octaves: tuple[tuple[float, float], ...]
) -> np.ndarray:
    """Sum of zero-mean noise octaves ``(frequency, amplitude)``, each faded out above Nyquist.

    ``footprint`` (N,) is the size of the pixel on the surface in metres.
    """
    out = np.zeros(len(points))
    for k, (frequency, amplitude) in enumerate(octaves):
        keep = np.clip(2.0 - 4.0 * footprint * frequency, 0.0, 1.0)
        active = keep > 0
        if active.any():
            noise = value_noise(points[active], frequency, seed + 7919 * k) - 0.5
            out[active] += amplitude * keep[active] * noise
    return out


def _band(x: np.ndarray, lo: float, hi: float, blur: np.ndarray) -> np.ndarray:
    """Anti-aliased indicator of lo <= x <= hi, edges smoothed over ``blur`` (N,) metres."""
    b = np.maximum(blur, 1e-4)
    return np.clip((x - lo) / b + 0.5, 0, 1) * np.clip((hi - x) / b + 0.5, 0, 1)


def _grid_cells(a: np.ndarray, period: float, lo: float, hi: float, blur: np.ndarray) -> np.ndarray:
    """Anti-aliased indicator of ``lo <= a mod period <= hi`` (a repeating band)."""
    return _band(np.mod(a, period), lo, hi, blur)


_FINE = ((0.7, 0.35), (3.0, 0.25), (11.0, 0.22), (37.0, 0.2))
# Asphalt and plaster carry strong mid-frequency detail (decimetre blotches, aggregate): at
# training resolutions (a road pixel covers 2-10 cm) the photometric loss needs texture there.
_ASPHALT = ((0.4, 0.5), (1.5, 0.6), (4.0, 0.6), (12.0, 0.5), (40.0, 0.4))
_PLASTER = ((0.5, 0.4), (2.0, 0.5), (6.0, 0.5), (20.0, 0.4))


def road(points: np.ndarray, footprint: np.ndarray, scene: S.Scene) -> np.ndarray:
    """Asphalt with lane markings (solid edge lines, dashed dividers) and grass beyond the kerbs."""
    x, z = points[:, 0], points[:, 2]
    seed = scene.noise_seed
    grain = fbm(points, footprint, seed, _ASPHALT)
    patches = _band(value_noise(points, 0.15, seed + 5), 0.72, 2.0, footprint * 0.15)  # repairs
    color = np.array([0.30, 0.30, 0.31]) * ((1.0 + grain) * (1.0 - 0.35 * patches))[:, None]
    paint = np.zeros(len(points))
    half = S.MARKING_WIDTH / 2
    for xm, dashed in zip(scene.markings, scene.dashed, strict=True):
        line = _band(x, xm - half, xm + half, footprint)
        if dashed:
            line = line * _grid_cells(z, S.DASH_PERIOD, 0.0, S.DASH_LENGTH, footprint)
        paint = np.maximum(paint, line)
    paint *= 0.85 + 0.15 * value_noise(points, 5.0, seed + 3)  # worn paint
    color = color * (1 - paint[:, None]) + np.array([0.92, 0.92, 0.88]) * paint[:, None]
    grassy = S.off_road(scene, x)
    if grassy.any():
        grass = 1.0 + 1.5 * fbm(points[grassy], footprint[grassy], seed + 11, _FINE)
        color[grassy] = np.array([0.28, 0.42, 0.18]) * grass[:, None]
    return color


def sidewalk(
    points: np.ndarray, normals: np.ndarray, footprint: np.ndarray, seed: int
) -> np.ndarray:
    """Paving slabs with grout lines on top, plain concrete kerb faces."""
    grain = fbm(points, footprint, seed + 17, _FINE)
    color = np.array([0.62, 0.60, 0.56]) * (1.0 + grain)[:, None]
    top = normals[:, 1] < -0.5
    grout = np.maximum(
        1 - _grid_cells(points[:, 0], 0.6, 0.02, 0.58, footprint),
        1 - _grid_cells(points[:, 2], 0.6, 0.02, 0.58, footprint),
    )
    color[top] *= (1.0 - 0.45 * grout[top])[:, None]
    return color


def building(
    points: np.ndarray,
    normals: np.ndarray,
    footprint: np.ndarray,
    albedo: np.ndarray,
    ground: float,
    seed: int,
) -> np.ndarray:
    """Facade colour with a grid of windows on every vertical face; plain roofs."""
    grain = fbm(points, footprint, seed + 29, _PLASTER)
    color = albedo * (1.0 + grain)[:, None]
    vertical = np.abs(normals[:, 1]) < 0.5
    along = np.where(np.abs(normals[:, 0]) > 0.5, points[:, 2], points[:, 0])
    height = ground - points[:, 1]
    window = _grid_cells(along, 3.2, 0.8, 2.4, footprint) * _grid_cells(
        height, 3.0, 0.9, 2.3, footprint
    )
    window *= vertical * (height > 1.0)
    glass = (
        np.array([0.16, 0.21, 0.29])
        * (1.0 + 0.6 * fbm(points, footprint, seed + 31, _FINE[:2]))[:, None]
    )
    return color * (1 - window[:, None]) + glass * window[:, None]


# Paint wears in blotches from centimetres to half a metre: at the demo's resolutions a car
# covers 10-100 pixels across, and without detail at that scale photometric losses cannot place it.
_PAINT = ((1.5, 0.35), (5.0, 0.35), (14.0, 0.3), (40.0, 0.2))
_WHEEL_RADIUS = 0.33  # m


def car(
    points: np.ndarray,
    normals: np.ndarray,
    footprint: np.ndarray,
    albedo: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    seed: int,
) -> np.ndarray:
    """A car on a box: worn paint, glass, door seams and wheels on the sides, lights and a number
    plate at the ends, plain roof; ``lo``/``hi`` (N, 3) are the box corners in the car's frame.

    Every face carries detail at the scales a car covers in the image (wheels, windows, lights),
    dark paint included (the wear adds light as well as multiplies it).
    """
    wear = fbm(points, footprint, seed + 37, _PAINT)
    color = albedo * (1.0 + wear)[:, None] + 0.12 * wear[:, None]
    size = np.maximum(hi - lo, 1e-6)
    rel = (points - lo) / size  # 0..1 across the box on each axis
    height = rel[:, 1]  # 0 at the roof, 1 at the sill
    side = np.abs(normals[:, 0]) > 0.5  # faces along the car (normal across it)
    end = np.abs(normals[:, 2]) > 0.5  # front and back
    blur = footprint  # metres; divided by the box size where a band is in box units
    glass = _glass(points, footprint, seed)

    # Sides: two windows in the cabin, door seams below them, wheels at both axles.
    along = points[:, 2] - lo[:, 2]
    length = size[:, 2]
    window = _band(height, 0.08, 0.42, blur / size[:, 1]) * (
        _band(along, 0.24 * length, 0.48 * length, blur)
        + _band(along, 0.52 * length, 0.76 * length, blur)
    )
    seam = np.zeros(len(points))
    for fraction in (0.24, 0.5, 0.76):
        seam = np.maximum(
            seam, _band(along, fraction * length - 0.01, fraction * length + 0.01, blur)
        )
    seam *= _band(height, 0.42, 0.85, blur / size[:, 1])
    drop = hi[:, 1] - points[:, 1]  # metres above the sill
    tyre, rim = np.zeros(len(points)), np.zeros(len(points))
    for axle in (0.18, 0.82):
        r = np.hypot(along - axle * length, drop - _WHEEL_RADIUS * 0.8)  # hub 0.8 R up
        tyre = np.maximum(tyre, _band(r, -1.0, _WHEEL_RADIUS, blur))
        rim = np.maximum(rim, _band(r, -1.0, 0.55 * _WHEEL_RADIUS, blur))
    glass_side = (window * side)[:, None]
    color = color * (1 - glass_side) + glass * glass_side
    color *= (1 - 0.8 * seam * side)[:, None]
    wheel = (tyre * side)[:, None]
    wheel_color = (
        np.array([0.05, 0.05, 0.06]) * (1 - rim[:, None])
        + np.array([0.62, 0.63, 0.66]) * rim[:, None]
    )
    color = color * (1 - wheel) + wheel_color * wheel

    # Ends: a wide screen above, two lights and a plate below; the +Z end is the front.
    across = rel[:, 0]
    screen = _band(height, 0.08, 0.42, blur / size[:, 1]) * _band(
        across, 0.08, 0.92, blur / size[:, 0]
    )
    lights = _band(height, 0.5, 0.62, blur / size[:, 1]) * (
        _band(across, 0.05, 0.25, blur / size[:, 0]) + _band(across, 0.75, 0.95, blur / size[:, 0])
    )
    plate = _band(height, 0.66, 0.76, blur / size[:, 1]) * _band(
        across, 0.36, 0.64, blur / size[:, 0]
    )
    front = normals[:, 2] > 0
    lamp = np.where(front[:, None], np.array([0.95, 0.93, 0.80]), np.array([0.80, 0.08, 0.06]))
    for mask, value in ((screen, glass), (lights, lamp), (plate, 0.92)):
        weight = (mask * end)[:, None]
        color = color * (1 - weight) + value * weight
    return np.clip(color, 0.0, 1.0)


def _glass(points: np.ndarray, footprint: np.ndarray, seed: int) -> np.ndarray:
    """Dark glass with soft reflections, (N, 3)."""
    return (
        np.array([0.10, 0.12, 0.16])
        * (1.0 + 1.2 * fbm(points, footprint, seed + 39, _FINE[:2]))[:, None]
    )


def pole(points: np.ndarray, footprint: np.ndarray, albedo: np.ndarray, seed: int) -> np.ndarray:
    """Painted metal with faint rust."""
    return albedo * (1.0 + 0.5 * fbm(points, footprint, seed + 41, _FINE[1:]))[:, None]


def person(
    points: np.ndarray,
    footprint: np.ndarray,
    albedo: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    seed: int,
) -> np.ndarray:
    """A person on a box: head, a shirt of ``albedo``, darker trousers, woven-cloth noise;
    ``lo``/``hi`` (N, 3) are the box corners in the person's frame."""
    height = (points[:, 1] - lo[:, 1]) / np.maximum(hi[:, 1] - lo[:, 1], 1e-6)  # 0 at the top
    blur = footprint / np.maximum(hi[:, 1] - lo[:, 1], 1e-6)
    head = _band(height, -1.0, 0.13, blur)[:, None]
    legs = _band(height, 0.55, 2.0, blur)[:, None]
    cloth = albedo * (1.0 - 0.55 * legs)
    color = head * np.array([0.78, 0.58, 0.46]) + (1.0 - head) * cloth
    return color * (1.0 + 0.3 * fbm(points, footprint, seed + 53, _FINE[1:]))[:, None]


def sky(directions: np.ndarray, seed: int) -> np.ndarray:
    """Sky at infinity: a function of the unit view direction only (consistent under translation)."""
    up = np.clip(-directions[:, 1], -1.0, 1.0)
    t = np.clip(up * 3.0, 0.0, 1.0)[:, None]
    color = np.array([0.78, 0.84, 0.90]) * (1 - t) + np.array([0.36, 0.56, 0.86]) * t
    cover = cloud_cover(directions, seed)[:, None]
    return color * (1 - cover) + np.array([0.93, 0.93, 0.95]) * cover


def cloud_cover(directions: np.ndarray, seed: int) -> np.ndarray:
    """How much cloud the sky holds along unit view directions (N, 3) -> (N,) in [0, 0.7]."""
    clouds = value_noise(directions * 3.0, 1.0, seed + 43) + 0.5 * value_noise(
        directions * 9.0, 1.0, seed + 47
    )
    return np.clip((clouds - 0.8) * 2.0, 0.0, 0.7)

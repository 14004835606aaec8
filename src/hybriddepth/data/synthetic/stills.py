"""Stills of the procedural world for pretraining image towers: frames with their label maps and
a caption of what each shows, with no depth, pose or distance in any of them.

A caption says what a frame holds and where across it: the street's lanes, the buildings, cars
and poles seen on the left, ahead and on the right with their counts and colours, the grass, the
side the sunlight comes from and the sky's clouds, e.g. "three lanes; left: two buildings (beige
grey), a red car, a pole; ahead: a black car; right: a brick building, grass; sun left behind;
clear sky" (within CLIP's 77 tokens). It never says how far or how big anything is
(``DISTANCE_AND_SIZE_WORDS``).

Frames are rendered at twice the still's size and averaged 2x2 (the demo's world is rendered at
640x192 and read at 320x96); the label maps are the full-size render's, one pixel of four. Each
scene is drawn from its own random stream ``(seed, scene index)``, as the world's drives are, so
stills of seeds other than a world's never show its drives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybriddepth.data.synthetic import calib, render, textures
from hybriddepth.data.synthetic import scene as S
from hybriddepth.data.synthetic.world import run_drives

# An object covering fewer pixels than this share of the frame is not mentioned.
VISIBLE_SHARE = 2e-3
# The frame's thirds: an object whose visible pixels centre in the left one is "on the left".
SIDES = ("left", "ahead", "right")
CLOUDY = 0.12  # mean cloud cover of the visible sky above which the sky is "cloudy"
FRAME_SPACING = 5  # frames between two stills of a scene (about 5 m of driving)
MOVING_OBJECTS = 1  # cars driving in other lanes per scene, as in the world's small preset
# What a caption may never contain: every word of distance or size.
DISTANCE_AND_SIZE_WORDS = frozenset(
    "near nearby nearer nearest close closer closest far farther farthest further distant "
    "distance away metre metres meter meters km kilometre kilometres foot feet inch inches "
    "big bigger biggest small smaller smallest large larger largest little tiny huge giant "
    "tall taller short shorter long longer wide wider narrow narrower high higher low lower "
    "deep depth shallow size sized width height length scale".split()
)
_NUMBERS = ("no", "a", "two", "three", "four", "five", "six", "seven", "eight", "nine")
_NAMED = {S.BUILDING: "building", S.CAR: "car", S.POLE: "pole", S.PEDESTRIAN: "person"}


@dataclass(frozen=True)
class Seen:
    """An object a frame shows: its box (index into the scene's boxes), class, side, colour."""

    box: int
    kind: str  # "building", "car", "pole" or "person"
    side: str  # "left", "ahead" or "right"
    colour: str | None  # the nearest of the class's named colours (buildings and cars)


@dataclass(frozen=True)
class Description:
    """What one frame shows, from its render: everything its caption says."""

    lanes: int
    objects: tuple[Seen, ...]
    grass: tuple[str, ...]  # the sides where grass (the terrain class) is seen
    sun: tuple[str, ...]  # where the sunlight comes from: "left" / "right", "behind" / "ahead"
    sky: str | None  # "clear", "cloudy", or None where no sky is seen


def side_of(column: float, width: int) -> str:
    """The third of a ``width``-pixel frame that ``column`` (pixels) lies in."""
    return SIDES[min(2, int(3 * column / width))]


def nearest_colour(albedo: np.ndarray, palette: dict[str, tuple[float, float, float]]) -> str:
    """The name of the palette colour nearest ``albedo`` (RGB, Euclidean)."""
    names = list(palette)
    distances = np.linalg.norm(np.asarray(list(palette.values())) - albedo, axis=1)
    return names[int(np.argmin(distances))]


def describe(
    scene: S.Scene, pose: np.ndarray, K: np.ndarray, hits: np.ndarray, labels: np.ndarray
) -> Description:
    """What a frame rendered from ``pose`` (camera -> road) with intrinsics ``K`` shows, from its
    per-pixel box ``hits`` and class ``labels`` (``render.render_view(..., hits=True)``)."""
    height, width = hits.shape
    least = VISIBLE_SHARE * height * width
    boxes, counts = np.unique(hits[hits >= 0], return_counts=True)
    columns = np.arange(width)[None, :].repeat(height, 0)
    objects = []
    palettes = {S.BUILDING: S.BUILDING_COLOURS, S.CAR: S.CAR_COLOURS}
    for box, count in zip(boxes.tolist(), counts.tolist(), strict=True):
        material = int(scene.boxes.material[box])
        if count < least or material not in _NAMED:
            continue
        palette = palettes.get(material)
        colour = nearest_colour(scene.boxes.albedo[box], palette) if palette else None
        side = side_of(columns[hits == box].mean() + 0.5, width)
        objects.append(Seen(box, _NAMED[material], side, colour))
    grass = tuple(
        side
        for i, side in enumerate(SIDES)
        if (labels[:, i * width // 3 : (i + 1) * width // 3] == S.TERRAIN).sum() >= least
    )
    sky = labels == S.SKY
    cloud = None
    if sky.sum() >= least:
        rays = render._camera_rays(pose, K, height, width)[sky]
        cover = textures.cloud_cover(
            rays / np.linalg.norm(rays, axis=1, keepdims=True), scene.noise_seed
        )
        cloud = "cloudy" if cover.mean() > CLOUDY else "clear"
    return Description(scene.n_lanes, tuple(objects), grass, sun_sides(scene.sun, pose), cloud)


def sun_sides(sun: np.ndarray, pose: np.ndarray) -> tuple[str, ...]:
    """Where light travelling along ``sun`` (road frame) comes from, seen from a camera at
    ``pose``: "left" or "right" and "behind" or "ahead", where it comes from that way at all."""
    x, _, z = pose[:3, :3].T @ sun  # the light's direction in the camera's frame
    sides = ("left",) if x > 0.15 else ("right",) if x < -0.15 else ()
    return sides + (("behind",) if z > 0.2 else ("ahead",) if z < -0.05 else ())


def _count(n: int) -> str:
    return _NUMBERS[n] if n < len(_NUMBERS) else "many"


def _plural(word: str, n: int) -> str:
    return word if n == 1 else ("people" if word == "person" else word + "s")


def caption(description: Description) -> str:
    """The caption of a frame's ``Description`` (see the module)."""
    d = description
    parts = [f"{_count(d.lanes)} lanes"]
    for side in SIDES:
        items = []
        for kind in ("building", "car", "person", "pole"):
            seen = [o for o in d.objects if o.side == side and o.kind == kind]
            colours = sorted({o.colour for o in seen if o.colour})
            if len(seen) == 1:
                items.append(" ".join(["a", *colours, kind]))
            elif seen:
                listed = f" ({' '.join(colours)})" if colours else ""
                items.append(f"{_count(len(seen))} {_plural(kind, len(seen))}{listed}")
        if side in d.grass:
            items.append("grass")
        if items:
            parts.append(f"{side}: {', '.join(items)}")
    parts.append("sun " + (" ".join(d.sun) if d.sun else "above"))
    if d.sky:
        parts.append(f"{d.sky} sky")
    return "; ".join(parts)


def caption_words(text: str) -> list[str]:
    """The words of a caption, lower case, punctuation dropped."""
    return [w for w in "".join(c if c.isalpha() else " " for c in text.lower()).split()]


@dataclass
class Stills:
    """Rendered stills: ``images`` (N, H, W, 3) uint8, ``labels`` (N, H, W) uint8 class ids
    (``scene.CLASS_NAMES``), their ``captions`` and ``descriptions``, and the ``scenes`` (N,)
    each comes from."""

    images: np.ndarray
    labels: np.ndarray
    captions: list[str]
    descriptions: list[Description]
    scenes: np.ndarray

    def __len__(self) -> int:
        return len(self.images)

    def subset(self, keep: np.ndarray) -> Stills:
        """The stills where ``keep`` (a boolean mask or indices) says."""
        index = np.arange(len(self))[keep]
        return Stills(
            self.images[index],
            self.labels[index],
            [self.captions[i] for i in index],
            [self.descriptions[i] for i in index],
            self.scenes[index],
        )


def render_scene(seed: int, index: int, frames: int, width: int, height: int) -> dict:
    """``frames`` stills of scene ``index`` of ``seed``'s stream, ``FRAME_SPACING`` frames apart."""
    rng = np.random.default_rng([seed, index])
    rig = calib.make_rig(rng, 2 * width, 2 * height)
    scene = S.make_scene(rng, frames * FRAME_SPACING, MOVING_OBJECTS)
    images, labels, descriptions = [], [], []
    for frame in range(0, frames * FRAME_SPACING, FRAME_SPACING):
        pose = S.camera_to_road(scene, frame)
        image, _, classes, hits = render.render_view(
            scene, frame, pose, rig.K, 2 * height, 2 * width, hits=True
        )
        small = image.reshape(height, 2, width, 2, 3).mean(axis=(1, 3))
        images.append(np.round(small * 255).astype(np.uint8))
        labels.append(classes[::2, ::2])
        descriptions.append(describe(scene, pose, rig.K, hits, classes))
    return {"images": images, "labels": labels, "descriptions": descriptions}


def render_stills(
    seed: int,
    scenes: int,
    frames: int,
    width: int = 320,
    height: int = 96,
    workers: int = 1,
    progress: bool = False,
) -> Stills:
    """``frames`` stills of each of ``scenes`` scenes of ``seed`` at ``width`` x ``height``, in
    ``workers`` processes (the stills do not depend on how many)."""
    jobs = [(seed, i, frames, width, height) for i in range(scenes)]
    rendered = run_drives(render_scene, jobs, workers, "rendering stills", progress, "scene")
    descriptions = [d for r in rendered for d in r["descriptions"]]
    return Stills(
        np.stack([im for r in rendered for im in r["images"]]),
        np.stack([lab for r in rendered for lab in r["labels"]]),
        [caption(d) for d in descriptions],
        descriptions,
        np.repeat(np.arange(scenes), frames),
    )

"""The stills the towers pretrain on, and their captions: what a caption says is checked against
the scene's own objects, re-derived here from a render of the frame."""

import re

import numpy as np
import pytest

from hybriddepth.data.synthetic import calib, render
from hybriddepth.data.synthetic import scene as S
from hybriddepth.data.synthetic.stills import (
    DISTANCE_AND_SIZE_WORDS,
    FRAME_SPACING,
    MOVING_OBJECTS,
    VISIBLE_SHARE,
    caption_words,
    render_stills,
)

WIDTH, HEIGHT = 160, 48  # stills; rendered at twice the size
SEED, SCENES, FRAMES = 11, 4, 3

# The test's own list: words that would tell a tower how far or how big something is.
FORBIDDEN = {
    "near", "nearby", "close", "closer", "far", "farther", "further", "distant", "distance",
    "away", "metre", "metres", "meter", "meters", "m", "km", "big", "small", "large", "little",
    "tiny", "huge", "tall", "short", "long", "wide", "narrow", "high", "low", "deep", "depth",
    "size", "width", "height", "length", "foreground", "background",
}  # fmt: skip
NUMBER = {"a": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8}
NUMBER |= {"nine": 9, "many": 10}  # "many": 10 or more
PLURAL = {"buildings": "building", "cars": "car", "poles": "pole", "people": "person"}


@pytest.fixture(scope="module")
def stills():
    return render_stills(SEED, SCENES, FRAMES, WIDTH, HEIGHT)


def scene_views(index: int):
    """Scene ``index`` of the stream and, per still, its pose, intrinsics and full-size render,
    drawn as the stills module documents it."""
    rng = np.random.default_rng([SEED, index])
    rig = calib.make_rig(rng, 2 * WIDTH, 2 * HEIGHT)
    scene = S.make_scene(rng, FRAMES * FRAME_SPACING, MOVING_OBJECTS)
    for frame in range(0, FRAMES * FRAME_SPACING, FRAME_SPACING):
        pose = S.camera_to_road(scene, frame)
        image, _, labels, hits = render.render_view(
            scene, frame, pose, rig.K, 2 * HEIGHT, 2 * WIDTH, hits=True
        )
        yield scene, pose, image, labels, hits


def expected_objects(scene, hits) -> dict[tuple[str, str], tuple[int, set[str]]]:
    """(side, kind) -> (count, colours) of the objects a render shows, from its hit map."""
    names = {S.BUILDING: "building", S.CAR: "car", S.POLE: "pole"}
    palettes = {S.BUILDING: S.BUILDING_COLOURS, S.CAR: S.CAR_COLOURS}
    width = hits.shape[1]
    found: dict[tuple[str, str], tuple[int, set[str]]] = {}
    for box in np.unique(hits[hits >= 0]):
        material = int(scene.boxes.material[box])
        cols = np.nonzero(hits == box)[1]
        if material not in names or len(cols) < VISIBLE_SHARE * hits.size:
            continue
        centre = cols.mean() + 0.5
        side = "left" if centre < width / 3 else "right" if centre >= 2 * width / 3 else "ahead"
        colours = set()
        if material in palettes:
            palette = palettes[material]
            albedo = scene.boxes.albedo[box]
            colours = {min(palette, key=lambda n: sum((albedo - palette[n]) ** 2))}
        count, seen = found.get((side, names[material]), (0, set()))
        found[side, names[material]] = (count + 1, seen | colours)
    return {key: (min(count, 10), colours) for key, (count, colours) in found.items()}


def parsed(caption: str) -> tuple[int, dict, set, str]:
    """A caption read back: lanes, (side, kind) -> (count, colours), grass sides, sun part."""
    parts = caption.split("; ")
    lanes = NUMBER[parts[0].removesuffix(" lanes")]
    objects, grass, sun = {}, set(), None
    for part in parts[1:]:
        side, colon, items = part.partition(": ")
        if not colon:
            sun = part if part.startswith("sun ") else sun
            continue
        for item in items.split(", "):
            if item == "grass":
                grass.add(side)
                continue
            words = re.sub(r"[()]", "", item).split()
            count, kind = NUMBER[words[0]], words[-1]
            colours = set(words[1:-1])
            if count > 1:
                kind = PLURAL[words[1]]
                colours = set(words[2:])
            objects[side, kind] = (count, colours)
    return lanes, objects, grass, sun


def test_each_caption_says_what_its_scene_shows_and_nothing_else(stills):
    index = 0
    for scene_index in range(SCENES):
        for scene, pose, _, labels, hits in scene_views(scene_index):
            lanes, objects, grass, sun = parsed(stills.captions[index])
            assert lanes == scene.n_lanes
            assert objects == expected_objects(scene, hits)
            width = hits.shape[1]
            thirds = {"left": slice(0, width // 3), "ahead": slice(width // 3, 2 * width // 3)}
            thirds["right"] = slice(2 * width // 3, width)
            terrain = {
                side
                for side, cols in thirds.items()
                if (labels[:, cols] == S.TERRAIN).sum() >= VISIBLE_SHARE * labels.size
            }
            assert grass == terrain
            x, _, z = pose[:3, :3].T @ scene.sun  # where the light travels, camera axes
            if x > 0.15:
                assert "left" in sun.split()
            if x < -0.15:
                assert "right" in sun.split()
            if abs(x) <= 0.15:
                assert not {"left", "right"} & set(sun.split())
            assert ("behind" in sun.split()) == (z > 0.2)
            index += 1
    assert index == len(stills)


def test_the_stills_are_the_renders_averaged_and_the_labels_every_second_pixel(stills):
    _, _, image, labels, _ = next(scene_views(0))
    small = image.reshape(HEIGHT, 2, WIDTH, 2, 3).mean(axis=(1, 3))
    assert np.abs(stills.images[0] / 255.0 - small).max() <= 0.5 / 255 + 1e-9
    np.testing.assert_array_equal(stills.labels[0], labels[::2, ::2])
    assert stills.images.shape == (SCENES * FRAMES, HEIGHT, WIDTH, 3)


def test_no_caption_holds_a_word_of_distance_or_size_and_each_fits_clip(stills):
    from hybriddepth.models.towers.clip import _tokenizer

    assert FORBIDDEN - {"m", "foreground", "background"} <= DISTANCE_AND_SIZE_WORDS
    for text in stills.captions:
        words = set(caption_words(text))
        assert not words & (FORBIDDEN | DISTANCE_AND_SIZE_WORDS), text
        assert not re.search(r"\d", text), text  # no measures
        assert len(_tokenizer(77).encode(text)) + 2 <= 77, text  # with start and end tokens
    assert len(set(stills.captions)) > len(stills) // 2  # they tell stills apart


def test_stills_do_not_depend_on_the_number_of_rendering_processes():
    one = render_stills(SEED, 2, 1, WIDTH, HEIGHT, workers=1)
    two = render_stills(SEED, 2, 1, WIDTH, HEIGHT, workers=2)
    np.testing.assert_array_equal(one.images, two.images)
    assert one.captions == two.captions


def test_stills_of_another_stream_are_other_scenes(stills):
    other = render_stills(SEED + 1, 1, FRAMES, WIDTH, HEIGHT)
    assert not any((other.images[0] == image).all() for image in stills.images)

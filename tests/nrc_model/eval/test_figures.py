"""nrc_model/eval/figures.py: a code's crops show its own region, whole, at any image size."""

import numpy as np

from nrc_model.eval.figures import MASKED, CodeCrops

YELLOW, WHITE, RED, GREEN = (230, 200, 20), (250, 250, 250), (200, 30, 30), (30, 180, 60)


def colours(tile: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in p) for p in tile.reshape(-1, 3)}


def test_a_background_code_that_surrounds_an_object_shows_the_background_not_the_object():
    # Issue 34: the crop was a 32 px window at the region's centroid, which for a region round
    # an object is the object (lego: a code of 99% white background showed yellow bricks).
    rgb = np.full((64, 64, 3), WHITE, np.uint8)
    codes = np.zeros((64, 64), np.int64)
    rgb[22:42, 22:42], codes[22:42, 22:42] = YELLOW, 1
    picker = CodeCrops(per_code=1, tile=48)
    picker.add(rgb, codes, scene=0)
    background, brick = picker.crops(0)[0], picker.crops(1)[0]
    assert YELLOW not in colours(background) and WHITE in colours(background)
    assert MASKED in colours(background)  # where the object is: not the code's pixels
    assert colours(brick) == {YELLOW}  # the object fills its tile


def test_a_large_images_region_is_cropped_whole_and_scaled_to_the_tile():
    # At 1600 px a 32 px window was a speck of the region; the crop is the region's box.
    rgb = np.full((1200, 1600, 3), WHITE, np.uint8)
    codes = np.zeros((1200, 1600), np.int64)
    rgb[300:900, 400:1200], codes[300:900, 400:1200] = RED, 1  # 800 x 600, its corners green
    for y, x in [(300, 400), (300, 1150), (850, 400), (850, 1150)]:
        rgb[y:y + 50, x:x + 50] = GREEN
    picker = CodeCrops(per_code=1, tile=48)
    picker.add(rgb, codes, scene=0)
    tile = picker.crops(1)[0]
    assert tile.shape == (48, 48, 3)
    greens = np.all(tile == GREEN, axis=-1)
    assert greens[:12, :12].any() and greens[-12:, -12:].any()  # the whole region, corners and all
    rows = np.flatnonzero(~np.all(tile == MASKED, axis=-1).all(axis=1))
    assert len(rows) == 36  # 800 x 600 scaled to 48 wide: 36 rows of it, grey above and below


def test_crops_of_other_scenes_come_first_and_the_largest_within_a_scene():
    picker = CodeCrops(per_code=2, tile=8)
    for scene, size in [(0, 30), (0, 40), (1, 10)]:
        rgb = np.full((48, 48, 3), WHITE, np.uint8)
        codes = np.zeros((48, 48), np.int64)
        codes[:size, :size] = 1
        rgb[:size, :size] = (scene * 100, size, 0)
        picker.add(rgb, codes, scene)
    assert [tuple(int(v) for v in crop[0, 0]) for crop in picker.crops(1)] == [(0, 40, 0), (100, 10, 0)]
    assert picker.scenes(1) == 2

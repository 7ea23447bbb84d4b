"""Tests for maicbf_env.render (headless Agg rendering and GIF/MP4 writers)."""

import numpy as np
import pytest

from maicbf_env.render import SwarmRenderer, ffmpeg_available, write_gif, write_mp4

NO_WALLS = np.zeros((0, 4))


def _red_mask(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 180) & (g < 90) & (b < 90)


def _agent_blue_mask(img):
    # RGB(102,153,204) with some anti-aliasing tolerance
    return np.all(np.abs(img.astype(int) - [102, 153, 204]) < 25, axis=-1)


def _goal_green_mask(img):
    return np.all(np.abs(img.astype(int) - [102, 204, 153]) < 25, axis=-1)


@pytest.fixture
def small_renderer():
    r = SwarmRenderer((0.0, 0.0, 10.0, 10.0), NO_WALLS, 0.5, size_px=100)
    yield r
    r.close()


def test_frame_shape_and_dtype():
    r = SwarmRenderer((0, 0, 20, 20), NO_WALLS, 0.1, size_px=640)
    pos = np.random.default_rng(0).uniform(0, 20, (8, 2))
    img = r.frame(pos, pos[::-1], step=3, text="hello")
    assert img.shape == (640, 640, 3)
    assert img.dtype == np.uint8
    assert img.shape == r.shape
    r.close()


def test_non_square_area_keeps_aspect():
    r = SwarmRenderer((0, 0, 20, 10), NO_WALLS, 0.1, size_px=200)
    img = r.frame(np.zeros((0, 2)), np.zeros((0, 2)))
    assert img.shape == (100, 200, 3)
    r.close()


def test_walls_are_drawn_where_they_are():
    # 10 m world at 100 px -> 10 px per metre; wall box spans pixels 20..80 on both axes.
    r = SwarmRenderer((0, 0, 10, 10), np.array([[2.0, 2.0, 8.0, 8.0]]), 0.1, size_px=100)
    img = r.frame(np.zeros((0, 2)), np.zeros((0, 2))).astype(int)
    dark = img.max(axis=-1) < 100
    assert dark[22:78, 22:78].all(), "wall interior should be dark"
    outside = np.ones_like(dark)
    outside[18:82, 18:82] = False
    outside[:2, :] = outside[-2:, :] = outside[:, :2] = outside[:, -2:] = False  # axes frame
    assert not dark[outside].any(), "no dark pixels away from the wall"
    r.close()


def test_collided_agent_is_red(small_renderer):
    pos = np.array([[5.0, 5.0], [2.0, 2.0]])
    goals = np.array([[8.0, 8.0], [1.0, 8.0]])
    img = small_renderer.frame(pos, goals)
    assert not _red_mask(img).any()
    assert _agent_blue_mask(img).sum() > 50
    img = small_renderer.frame(pos, goals, collided=np.array([True, False]))
    red = _red_mask(img)
    assert red.sum() > 50
    rows, cols = np.nonzero(red)
    # centred on the collided agent at (5, 5) -> pixel (row 50, col 50)
    assert abs(rows.mean() - 50) < 3 and abs(cols.mean() - 50) < 3
    assert _agent_blue_mask(img).sum() > 20  # the other agent stays blue


def test_goals_visible(small_renderer):
    img = small_renderer.frame(np.array([[2.0, 2.0]]), np.array([[7.0, 7.0]]))
    green = _goal_green_mask(img)
    assert green.any()
    rows, cols = np.nonzero(green)
    assert abs(rows.mean() - 30) < 3 and abs(cols.mean() - 70) < 3


def test_reached_and_positions_3d(small_renderer):
    pos = np.array([[5.0, 5.0, 1.0], [2.0, 2.0, 0.5]])
    goals = np.array([[5.0, 5.0, 1.0], [8.0, 8.0, 1.0]])
    img = small_renderer.frame(pos, goals, reached=np.array([True, False]), step=7)
    assert img.shape == (100, 100, 3)
    # Same frame from the (N, 2) columns must be identical: only x, y are used.
    img2 = small_renderer.frame(pos[:, :2], goals[:, :2], reached=np.array([True, False]), step=7)
    np.testing.assert_array_equal(img, img2)


def test_agent_count_may_change_and_empty(small_renderer):
    rng = np.random.default_rng(1)
    for n in (0, 3, 70, 1):  # crosses the 64-agent goal-line threshold both ways
        pos = rng.uniform(0, 10, (n, 2))
        img = small_renderer.frame(pos, rng.uniform(0, 10, (n, 2)))
        assert img.shape == (100, 100, 3)


def test_frame_is_a_copy(small_renderer):
    a = small_renderer.frame(np.array([[5.0, 5.0]]), np.array([[1.0, 1.0]]))
    a_before = a.copy()
    small_renderer.frame(np.array([[1.0, 1.0]]), np.array([[5.0, 5.0]]))
    np.testing.assert_array_equal(a, a_before)


def test_large_world_many_agents():
    rng = np.random.default_rng(2)
    n = 10_000
    r = SwarmRenderer((0, 0, 125, 125), NO_WALLS, 0.05, size_px=640)
    pos = rng.uniform(0, 125, (n, 3))
    img = r.frame(pos, rng.uniform(0, 125, (n, 3)), collided=rng.random(n) < 0.01, reached=rng.random(n) < 0.1)
    assert img.shape == (640, 640, 3) and img.dtype == np.uint8
    # Tiny agents are still drawn (minimum marker size), not lost to sub-pixel discs.
    assert _agent_blue_mask(img).sum() > 1000
    r.close()


def test_write_gif_roundtrip(tmp_path, small_renderer):
    iio = pytest.importorskip("imageio.v3")
    frames = [small_renderer.frame(np.array([[1.0 + i, 5.0]]), np.array([[9.0, 5.0]]), step=i) for i in range(5)]
    out = write_gif(frames, tmp_path / "sub" / "anim.gif", fps=5)
    assert out.exists() and out.stat().st_size > 0
    back = iio.imread(out, index=None)
    assert back.shape[0] == 5
    assert back.shape[1:3] == (100, 100)
    # ndarray input works too
    out2 = write_gif(np.stack(frames), tmp_path / "anim2.gif")
    assert iio.imread(out2, index=None).shape[0] == 5


def test_write_gif_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError):
        write_gif([], tmp_path / "empty.gif")
    with pytest.raises(ValueError):
        write_gif([np.zeros((10, 10, 3), np.uint8), np.zeros((12, 10, 3), np.uint8)], tmp_path / "bad.gif")
    assert not (tmp_path / "empty.gif").exists()


def test_write_mp4_optional(tmp_path, small_renderer):
    frames = [small_renderer.frame(np.array([[1.0 + i, 5.0]]), np.array([[9.0, 5.0]])) for i in range(4)]
    out = write_mp4(frames, tmp_path / "anim.mp4", fps=5)
    if not ffmpeg_available():
        assert out is None
        assert not (tmp_path / "anim.mp4").exists()
    else:
        assert out is not None and out.exists() and out.stat().st_size > 0

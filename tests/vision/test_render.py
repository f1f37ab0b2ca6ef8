"""Generic PyBullet helpers: images, textures, compound bodies, camera geometry."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.vision import render as r


@pytest.fixture
def cid():
    c = r.connect()
    yield c
    r.disconnect(c)


CAM = r.Camera(width=96, height=64, fov_deg=60)


def centroid(seg, body):
    """(u, v) of the pixel centres showing ``body`` (pixel (i, j) spans v in [i, i+1))."""
    hit = np.argwhere(seg == body)
    assert len(hit), "body not visible"
    return hit[:, ::-1].mean(axis=0) + 0.5


def test_render_is_uint8_and_repeatable(cid):
    r.add_floor(cid, 3.0)
    r.add_box(cid, (0.2, 0.2, 0.2), (1.5, 0, 0.2), rgba=(0.9, 0.1, 0.1, 1))
    a = r.render(cid, CAM, eye=(0, 0, 0.3), target=(1, 0, 0.3))
    b = r.render(cid, CAM, eye=(0, 0, 0.3), target=(1, 0, 0.3))
    assert a.dtype == np.uint8 and a.shape == (64, 96, 3)
    np.testing.assert_array_equal(a, b)
    centre = a[32, 48].astype(int)
    assert centre[0] > 2 * centre[1] and centre[0] > 2 * centre[2]  # the red box is straight ahead


def test_project_matches_rendered_pixels(cid):
    rng = np.random.default_rng(1)
    eye, yaw = np.array([0.3, -0.2, 0.25]), 0.7
    for _ in range(5):
        p = eye + rng.uniform(1.0, 2.0) * np.array([np.cos(yaw), np.sin(yaw), 0])
        p += rng.uniform(-0.3, 0.3) * np.array([-np.sin(yaw), np.cos(yaw), 0])
        p[2] += rng.uniform(-0.2, 0.2)
        body = r.add_box(cid, (0.03, 0.03, 0.03), p)
        target = eye + np.array([np.cos(yaw), np.sin(yaw), 0])
        _, seg = r.render(cid, CAM, eye, target, segmentation=True)
        u, v, depth = r.project(p, eye, yaw, CAM)
        assert depth > 0
        np.testing.assert_allclose(centroid(seg, body), (u, v), atol=1.5)  # TinyRenderer: < 1 px bias
        r.set_pose(cid, body, (50, 50, 0))  # out of view for the next point


def test_compound_parts_move_with_the_body(cid):
    body = r.add_compound(cid, [r.Part("cylinder", (0.2, 0.05)),
                                r.Part("box", (0.05, 0.05, 0.05), (0.0, 0.3, 0.0), (0, 0, 1, 1))])
    r.set_pose(cid, body, (2.0, 0.0, 0.3), yaw=np.pi / 2)  # the box link now sits at (1.7, 0, 0.3)
    u, v, _ = r.project(np.array([1.7, 0.0, 0.3]), np.array([0.0, 0.0, 0.3]), 0.0, CAM)
    rgb, seg = r.render(cid, CAM, (0, 0, 0.3), (1, 0, 0.3), segmentation=True)
    np.testing.assert_allclose(centroid(seg, body), (u, v), atol=1.5)
    assert rgb[int(v), int(u), 2] > 2 * rgb[int(v), int(u), 0]
    with pytest.raises(ValueError, match="first part"):
        r.add_compound(cid, [r.Part("box", (0.1, 0.1, 0.1), (1.0, 0.0, 0.0))])


def test_texture_shows_on_a_box(cid, tmp_path):
    tex = np.zeros((16, 16, 3), np.uint8)
    tex[...] = (0, 200, 0)
    r.add_box(cid, (0.3, 0.3, 0.3), (1.2, 0, 0.3), texture=r.load_texture(cid, tex, tmp_path))
    rgb = r.render(cid, CAM, (0, 0, 0.3), (1, 0, 0.3), ambient=1.0, diffuse=0.0, specular=0.0)
    np.testing.assert_array_equal(rgb[32, 48], (0, 200, 0))


def test_checker_and_ring(cid):
    board = r.checker(8, 2)
    assert board.shape == (8, 8, 3) and (board[0, 0] != board[0, 4]).any()
    np.testing.assert_array_equal(board[0, 0], board[4, 4])
    r.add_floor(cid, 3.0, rgba=(1, 1, 1, 1))
    ring = r.add_ring(cid, (0.0, 0.0), 0.8)
    top = r.Camera(width=64, height=64, fov_deg=60)
    _, seg = r.render(cid, top, eye=(0, 0, 2.0), target=(0, 0, 0), up=(0, 1, 0), segmentation=True)
    hit = np.argwhere(seg == ring)
    assert len(hit) > 50
    radius_px = np.hypot(hit[:, 0] - 31.5, hit[:, 1] - 31.5)
    expected = 0.8 * top.focal / 2.0
    assert abs(np.median(radius_px) - expected) < 2


def test_quad_faces_u_cross_v_and_shows_its_texture_upright(cid, tmp_path):
    tex = np.zeros((16, 16, 3), np.uint8)
    tex[:8] = (250, 0, 0)   # top half red
    tex[8:] = (0, 0, 250)   # bottom half blue
    tid = r.load_texture(cid, tex, tmp_path)
    # a 2 m x 2 m quad at x = 2 facing -x (towards the camera at the origin)
    front = r.add_quad(cid, (2.0, 1.0, -0.75), (0, -2, 0), (0, 0, 2), texture=tid)
    flat = dict(ambient=1.0, diffuse=0.0, specular=0.0)
    rgb, seg = r.render(cid, CAM, (0, 0, 0.25), (1, 0, 0.25), segmentation=True, **flat)
    assert (seg == front).mean() > 0.3
    np.testing.assert_array_equal(rgb[20, 48], (250, 0, 0))  # upper image half: texture row 0
    np.testing.assert_array_equal(rgb[44, 48], (0, 0, 250))
    _, seg = r.render(cid, CAM, (4, 0, 0.25), (3, 0, 0.25), segmentation=True)  # from behind
    assert not (seg == front).any()
    both = r.add_quad(cid, (2.5, 1.0, -0.75), (0, -2, 0), (0, 0, 2), rgba=(0, 1, 0, 1), two_sided=True)
    _, seg = r.render(cid, CAM, (4, 0, 0.25), (3, 0, 0.25), segmentation=True)
    assert (seg == both).mean() > 0.3

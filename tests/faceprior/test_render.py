"""anatomorph.tasks.faceprior.render: silhouettes, surface points and occlusion on analytic shapes."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.faceprior import render as rnd
from tests.conftest import make_icosphere


def _pixel_centres(raster):
    rows, cols = np.nonzero(raster.face >= 0)
    return np.stack([cols + 0.5, rows + 0.5], axis=1)


@pytest.mark.parametrize("yaw", [0.0, 37.0, 180.0])
def test_sphere_silhouette_area_and_surface_points(yaw):
    r = 0.1
    V, F = make_icosphere(4, radius=r, center=(0.01, -0.02, 0.03))
    view = rnd.fit_view(V, rnd.camera(yaw_deg=yaw, pitch_deg=10.0), size=200)
    image, ras = rnd.render(V, F, view)
    area = (ras.face >= 0).sum() * view.pixel ** 2
    # the icosphere's outline is a polygon just inside the circle (-0.4 %), the pixels
    # add about +-1 pixel along the outline
    assert area == pytest.approx(np.pi * r ** 2, rel=0.012)
    assert (image[ras.face < 0] == rnd.BACKGROUND).all() and (image[ras.face >= 0] > 0).all()
    xy = _pixel_centres(ras)
    P, fid, _ = rnd.unproject(xy, ras, V, F)
    assert (fid >= 0).all()
    d = np.linalg.norm(P - (0.01, -0.02, 0.03), axis=1)
    assert np.abs(d - r).max() < 2e-3 * r  # the faces lie within 0.2 % of the sphere
    # the point is on the near side (up to the facets' sag at the outline) and projects
    # back onto its own pixel
    toward = (P - (0.01, -0.02, 0.03)) @ view.R[2]
    assert (toward > -0.01 * r).all() and np.median(toward) > 0.5 * r
    assert np.allclose(rnd.view_to_image(P @ view.R[:2].T, view), xy, atol=1e-9)


def test_unproject_subpixel_points_and_background():
    V, F = make_icosphere(3, radius=1.0)
    view = rnd.fit_view(V, rnd.camera(), size=64)
    _, ras = rnd.render(V, F, view)
    xy = np.array([[32.3, 31.7], [20.1, 40.9], [0.2, 0.2], [-5.0, 10.0], [np.nan, 3.0]])
    P, fid, bary = rnd.unproject(xy, ras, V, F)
    assert (fid[:2] >= 0).all() and (fid[2:] == -1).all() and np.isnan(P[2:]).all()
    assert np.allclose(bary[:2].sum(axis=1), 1.0) and (bary[:2] >= 0).all()
    assert np.allclose(rnd.view_to_image(P[:2] @ view.R[:2].T, view), xy[:2], atol=1e-9)
    assert np.allclose(np.linalg.norm(P[:2], axis=1), 1.0, atol=0.01)


def test_frontal_camera_puts_the_subjects_right_on_the_image_left_and_occludes():
    big = make_icosphere(3, radius=0.1)
    ear = make_icosphere(2, radius=0.02, center=(0.0, 0.0, 0.12))  # subject's right (+Z)
    nose = make_icosphere(2, radius=0.02, center=(0.11, 0.0, 0.0))  # in front (+X)
    V = np.vstack([big[0], ear[0], nose[0]])
    F = np.vstack([big[1], ear[1] + len(big[0]), nose[1] + len(big[0]) + len(ear[0])])
    n_big, n_ear = len(big[1]), len(ear[1])
    view = rnd.fit_view(V, rnd.camera(), size=128)
    _, ras = rnd.render(V, F, view)
    ear_px = np.argwhere((ras.face >= n_big) & (ras.face < n_big + n_ear))
    nose_px = np.argwhere(ras.face >= n_big + n_ear)
    assert len(ear_px) and ear_px[:, 1].max() < 64  # image left
    nose_col = rnd.view_to_image(np.array([view.R[:2] @ (0.11, 0.0, 0.0)]), view)[0, 0]
    # the nose ball is where it belongs and hides the big ball's front there
    assert len(nose_px) and abs(nose_px[:, 1].mean() + 0.5 - nose_col) < 1.0
    back = rnd.fit_view(V, rnd.camera(yaw_deg=180.0), size=128)
    _, ras_b = rnd.render(V, F, back)
    assert not (ras_b.face >= n_big + n_ear).any()  # the nose is hidden from behind
    assert np.argwhere((ras_b.face >= n_big) & (ras_b.face < n_big + n_ear))[:, 1].min() > 64


def test_render_is_deterministic_and_chunking_does_not_change_it():
    V, F = make_icosphere(4, radius=0.1)
    rng = np.random.default_rng(3)
    V = V + rng.normal(scale=0.003, size=V.shape)
    view = rnd.fit_view(V, rnd.camera(yaw_deg=20.0, roll_deg=5.0), size=96)
    a_img, a = rnd.render(V, F, view, supersample=2)
    b_img, b = rnd.render(V, F, view, supersample=2)
    assert a_img.tobytes() == b_img.tobytes()
    assert a.face.tobytes() == b.face.tobytes() and a.bary.tobytes() == b.bary.tobytes()
    c = rnd.rasterise(V, F, view, max_pairs=500)  # many chunks, one triangle at least each
    assert c.face.tobytes() == a.face.tobytes() and c.bary.tobytes() == a.bary.tobytes()


def test_roll_turns_the_image():
    V, F = make_icosphere(2, radius=0.05, center=(0.0, 0.1, 0.0))  # a ball above the origin
    V = np.vstack([V, [[0.0, -0.1, 0.0]]])
    R = rnd.camera(roll_deg=90.0)  # camera turned counter-clockwise: up appears to the right
    view = rnd.View(R=R, center=np.zeros(2), half=0.2, size=64)
    _, ras = rnd.render(V, F, view)
    cols = np.argwhere(ras.face >= 0)[:, 1]
    rows = np.argwhere(ras.face >= 0)[:, 0]
    assert cols.min() > 32 and abs(rows.mean() - 32) < 1.5


def test_bad_input_raises_mesh_error():
    V, F = make_icosphere(1)
    view = rnd.fit_view(V, rnd.camera(), size=16)
    with pytest.raises(MeshError):
        rnd.render(V, F + len(V), view)
    with pytest.raises(MeshError):
        rnd.render(np.full_like(V, np.nan), F, view)
    with pytest.raises(MeshError):
        rnd.fit_view(np.zeros((3, 3)), rnd.camera())


def _quad(x0, x1, y0, y1, z):
    """Two triangles of the rectangle [x0, x1] x [y0, y1] at height z, facing +Z."""
    V = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float64)
    return V, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


def test_unproject_through_a_slit_lands_on_its_edge():
    # two front plates 1 mm apart (a mouth slit) and a back plate 10 cm behind
    parts = [_quad(-0.05, -0.0005, -0.05, 0.05, 0.0), _quad(0.0005, 0.05, -0.05, 0.05, 0.0),
             _quad(-0.05, 0.05, -0.05, 0.05, -0.1)]
    V = np.vstack([p[0] for p in parts])
    F = np.vstack([p[1] + 4 * i for i, p in enumerate(parts)])
    # a camera looking down -Z: rows right = +X, up = +Y, toward viewer = +Z
    view = rnd.View(R=np.eye(3), center=np.zeros(2), half=0.05, size=200)  # 0.5 mm pixels
    _, ras = rnd.render(V, F, view)
    slit = np.array([[100.0, 60.0]])  # the image centre column is the slit
    P, fid, _ = rnd.unproject(slit, ras, V, F)
    assert fid[0] in (0, 1, 2, 3) and abs(P[0, 2]) < 1e-12 and abs(abs(P[0, 0]) - 0.0005) < 1e-9
    P0, fid0, _ = rnd.unproject(slit, ras, V, F, window_px=0)  # no window: the back plate
    assert fid0[0] in (4, 5) and P0[0, 2] == pytest.approx(-0.1)
    # without the back plate the slit is background: the edge again; far off: nothing
    _, ras2 = rnd.render(V[:8], F[:4], view)
    P2, fid2, _ = rnd.unproject(np.array([[100.0, 60.0], [100.0, -30.0]]), ras2, V[:8], F[:4])
    assert fid2[0] >= 0 and abs(P2[0, 2]) < 1e-12 and fid2[1] == -1 and np.isnan(P2[1]).all()

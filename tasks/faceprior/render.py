"""Deterministic CPU renderer: orthographic grey Lambert images of a mesh with a per-pixel
(face id, barycentric) buffer, so 2-D points found in an image go back onto the mesh.

Pure: arrays in, arrays out (numpy only). No GPU and no display: VTK off-screen rendering
is not reliable on headless machines, and the face prior needs the same bytes for the
same input (its results are cached).

Frames
------
The mesh is given in the canonical frame (metres, +X forward through the nose tip, +Y up,
+Z toward the subject's right ear). A :class:`View` is an orthographic camera: the rows
of ``R`` are the camera's right, up and toward-the-viewer axes in canonical coordinates;
``center`` is the window centre in (right, up) metres and ``half`` its half width. The
frontal camera (:func:`camera`, ``yaw_deg=0``) stands on +X looking back along -X, so the
subject's right (+Z) is on the image's left, as in a photograph.

Image coordinates are continuous pixels: ``x`` to the right, ``y`` down, pixel ``(row,
col)`` covering ``[col, col + 1] x [row, row + 1]`` (its centre at ``+0.5``), which is the
convention of the MediaPipe models' outputs.

Rasterisation
-------------
Every triangle's bounding box of pixel centres is expanded into (triangle, pixel) pairs
(numpy ``repeat``), the barycentrics are tested at the pixel centre, and the nearest
surface (largest toward-the-viewer coordinate) wins per pixel; ties go to the smaller
face id, so the result never depends on sort stability. Pairs are processed in chunks of
at most ``max_pairs`` so a mesh of big triangles cannot exhaust memory.

Shading
-------
Smooth (barycentric-interpolated area-weighted vertex normals), two-sided Lambert from a
light slightly above and left of the camera plus an ambient term: scans are not always
consistently wound, and a flipped patch must not render black.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh

__all__ = [
    "View",
    "Raster",
    "camera",
    "fit_view",
    "rasterise",
    "vertex_normals",
    "axis_rotation",
    "shade",
    "render",
    "image_to_view",
    "view_to_image",
    "unproject",
]

#: light direction in camera coordinates (right, up, toward viewer), normalised in shade()
LIGHT = (-0.25, 0.35, 1.0)
AMBIENT = 0.12
BACKGROUND = 0


@dataclasses.dataclass(frozen=True)
class View:
    """An orthographic square view.

    Attributes
    ----------
    R : (3, 3) float64
        Rows: camera right, up, toward-the-viewer axes in canonical coordinates.
    center : (2,) float64
        Window centre in camera (right, up) coordinates, metres.
    half : float
        Half width (= half height) of the window, metres.
    size : int
        Image width = height, pixels.
    """

    R: np.ndarray
    center: np.ndarray
    half: float
    size: int

    @property
    def pixel(self) -> float:
        """Pixel size, metres."""
        return 2.0 * self.half / self.size


@dataclasses.dataclass(frozen=True)
class Raster:
    """Per-pixel buffers of one view.

    Attributes
    ----------
    face : (size, size) int64
        Visible face id, -1 for background.
    bary : (size, size, 3) float64
        Barycentric coordinates of the pixel centre in that face (0 for background).
    depth : (size, size) float64
        Toward-the-viewer coordinate of the surface (-inf for background).
    view : View
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    view: View


def axis_rotation(axis: str, deg: float) -> np.ndarray:
    """(3, 3) rotation by ``deg`` degrees about the ``"x"``, ``"y"`` or ``"z"`` axis
    (right-handed)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "y":
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    if axis == "x":
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera(*, yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Camera rotation ``R`` (rows right, up, toward viewer) around the canonical head.

    ``yaw_deg = 0`` is the frontal view (the camera on +X). Positive yaw swings the camera
    about +Y toward the subject's left (-Z), so more of the left cheek shows;
    ``yaw_deg = 180`` looks at the back of the head. Positive pitch raises the
    camera; roll turns the image counter-clockwise (the scene appears turned clockwise).
    """
    front = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    # camera axes (columns) = Ry(yaw) Rz(pitch) applied to the frontal camera's axes;
    # Ry(+) turns +X toward -Z, Rz(+) turns +X toward +Y
    C = axis_rotation("y", yaw_deg) @ axis_rotation("z", pitch_deg) @ front.T
    R = C.T
    return axis_rotation("z", -roll_deg) @ R


def fit_view(V: np.ndarray, R: np.ndarray, *, size: int = 256, margin: float = 0.05) -> View:
    """The square window around the projection of ``V`` (plus ``margin`` of its width).

    Parameters
    ----------
    V : (n, 3) float64
        Canonical-frame points (usually the mesh vertices).
    R : (3, 3) float64
        Camera rotation (:func:`camera`).
    """
    V = np.asarray(V, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0 or not np.isfinite(V).all():
        raise MeshError("render: vertices must be a non-empty finite (n, 3) array")
    uv = V @ np.asarray(R, dtype=np.float64)[:2].T
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    half = 0.5 * float((hi - lo).max()) * (1.0 + 2.0 * margin)
    if not half > 0.0:
        raise MeshError("render: the mesh has no extent in this view")
    return View(R=np.asarray(R, dtype=np.float64), center=0.5 * (lo + hi), half=half, size=int(size))


def view_to_image(uv: np.ndarray, view: View) -> np.ndarray:
    """(k, 2) camera (right, up) metres -> (k, 2) continuous image (x right, y down)."""
    uv = np.asarray(uv, dtype=np.float64)
    x = (uv[..., 0] - (view.center[0] - view.half)) / view.pixel
    y = ((view.center[1] + view.half) - uv[..., 1]) / view.pixel
    return np.stack([x, y], axis=-1)


def image_to_view(xy: np.ndarray, view: View) -> np.ndarray:
    """(k, 2) continuous image coordinates -> (k, 2) camera (right, up) metres."""
    xy = np.asarray(xy, dtype=np.float64)
    u = view.center[0] - view.half + xy[..., 0] * view.pixel
    v = view.center[1] + view.half - xy[..., 1] * view.pixel
    return np.stack([u, v], axis=-1)


def rasterise(V: np.ndarray, F: np.ndarray, view: View, *, max_pairs: int = 4_000_000) -> Raster:
    """Z-buffer the mesh into ``view``: visible face and barycentrics per pixel centre.

    Parameters
    ----------
    V : (n, 3) float64
        Canonical-frame vertices.
    F : (m, 3) int64
    view : View
    max_pairs : int
        Most (triangle, pixel) candidate pairs held at once.

    Returns
    -------
    Raster
    """
    V, F = validate_mesh(V, F, name="render")
    n = int(view.size)
    P = V @ view.R.T
    xy = view_to_image(P[:, :2], view)
    X = xy[F, 0]  # (m, 3)
    Y = xy[F, 1]
    W = P[F, 2]
    # pixel-centre index ranges of every bounding box: centre c = j + 0.5 in [min, max]
    # (element-wise min/max of the three columns: much faster than reducing along axis 1)
    xlo = np.minimum(np.minimum(X[:, 0], X[:, 1]), X[:, 2])
    xhi = np.maximum(np.maximum(X[:, 0], X[:, 1]), X[:, 2])
    ylo = np.minimum(np.minimum(Y[:, 0], Y[:, 1]), Y[:, 2])
    yhi = np.maximum(np.maximum(Y[:, 0], Y[:, 1]), Y[:, 2])
    j0 = np.clip(np.ceil(xlo - 0.5), 0, n).astype(np.int64)
    j1 = np.clip(np.floor(xhi - 0.5), -1, n - 1).astype(np.int64)
    i0 = np.clip(np.ceil(ylo - 0.5), 0, n).astype(np.int64)
    i1 = np.clip(np.floor(yhi - 0.5), -1, n - 1).astype(np.int64)
    nw = np.maximum(j1 - j0 + 1, 0)
    nh = np.maximum(i1 - i0 + 1, 0)
    # edge-function denominators (twice the signed area in pixels)
    den = (X[:, 1] - X[:, 0]) * (Y[:, 2] - Y[:, 0]) - (X[:, 2] - X[:, 0]) * (Y[:, 1] - Y[:, 0])
    live = (np.abs(den) > 1e-14) & (nw > 0) & (nh > 0)
    tri = np.flatnonzero(live)
    count = (nw * nh)[tri]

    depth = np.full(n * n, -np.inf)
    face = np.full(n * n, -1, dtype=np.int64)
    bary = np.zeros((n * n, 3))
    # chunks of whole triangles, each holding at most max_pairs pairs (a single larger
    # triangle gets its own chunk)
    csum = np.cumsum(count)
    start = 0
    while start < len(tri):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + max_pairs, side="right"))
        stop = max(stop, start + 1)
        t = tri[start:stop]
        c = count[start:stop]
        rep = np.repeat(np.arange(len(t)), c)
        off = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        tt = t[rep]
        col = j0[tt] + off % nw[tt]
        row = i0[tt] + off // nw[tt]
        px = col + 0.5
        py = row + 0.5
        x0, y0 = X[tt, 0], Y[tt, 0]
        d = den[tt]
        b1 = ((px - x0) * (Y[tt, 2] - y0) - (X[tt, 2] - x0) * (py - y0)) / d
        b2 = ((X[tt, 1] - x0) * (py - y0) - (px - x0) * (Y[tt, 1] - y0)) / d
        b0 = 1.0 - b1 - b2
        eps = -1e-9
        inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
        tt, row, col = tt[inside], row[inside], col[inside]
        B = np.stack([b0[inside], b1[inside], b2[inside]], axis=1)
        w = (B * W[tt]).sum(axis=1)
        pix = row * n + col
        # nearest per pixel: sort by pixel, then depth descending, then face id
        order = np.lexsort((tt, -w, pix))
        pix, w, tt, B = pix[order], w[order], tt[order], B[order]
        first = np.ones(len(pix), dtype=bool)
        first[1:] = pix[1:] != pix[:-1]
        pix, w, tt, B = pix[first], w[first], tt[first], B[first]
        better = (w > depth[pix]) | ((w == depth[pix]) & (tt < face[pix]))
        pix, w, tt, B = pix[better], w[better], tt[better], B[better]
        depth[pix] = w
        face[pix] = tt
        bary[pix] = B
        start = stop
    return Raster(face=face.reshape(n, n), bary=bary.reshape(n, n, 3),
                  depth=depth.reshape(n, n), view=view)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals (zero where a vertex has no area)."""
    V, F = validate_mesh(V, F, name="render")
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # length = 2 area
    N = np.stack([np.bincount(F.ravel(), weights=np.repeat(fn[:, k], 3), minlength=len(V))
                  for k in range(3)], axis=1)
    ln = np.linalg.norm(N, axis=1, keepdims=True)
    return np.divide(N, ln, out=np.zeros_like(N), where=ln > 0)


def shade(raster: Raster, F: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(size, size) uint8 grey image of a raster: two-sided smooth Lambert + ambient."""
    F = np.asarray(F, dtype=np.int64)
    hit = raster.face >= 0
    img = np.full(raster.face.shape, float(BACKGROUND))
    f = raster.face[hit]
    N = (raster.bary[hit][:, :, None] * normals[F[f]]).sum(axis=1) @ raster.view.R.T
    ln = np.linalg.norm(N, axis=1)
    L = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    lam = np.abs(N @ L) / np.where(ln > 0, ln, 1.0)
    img[hit] = 255.0 * (AMBIENT + (1.0 - AMBIENT) * lam)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render(V: np.ndarray, F: np.ndarray, view: View, *, normals: np.ndarray | None = None,
           supersample: int = 1, buffers: bool = True) -> tuple[np.ndarray, Raster | None]:
    """Grey image and buffers of the mesh in ``view``.

    Parameters
    ----------
    V : (n, 3) float64
        Canonical-frame vertices.
    F : (m, 3) int64
    view : View
    normals : (n, 3) float64, optional
        Vertex normals (:func:`vertex_normals`; pass them when rendering many views).
    supersample : int
        Shade at ``supersample`` times the size and average ``s x s`` blocks (anti-aliased
        edges for the networks); the raster is rasterised at ``view.size`` itself, so the
        buffers and the image share pixels.
    buffers : bool
        Return the raster (False: None, and with supersampling the full-size
        rasterisation is skipped).

    Returns
    -------
    image : (size, size) uint8
    raster : Raster or None
        At ``view.size``.
    """
    V, F = validate_mesh(V, F, name="render")
    if normals is None:
        normals = vertex_normals(V, F)
    s = int(supersample)
    if s <= 1:
        raster = rasterise(V, F, view)
        return shade(raster, F, normals), (raster if buffers else None)
    raster = rasterise(V, F, view) if buffers else None
    big = dataclasses.replace(view, size=view.size * s)
    hi = shade(rasterise(V, F, big), F, normals).astype(np.float64)
    n = view.size
    img = hi.reshape(n, s, n, s).mean(axis=(1, 3))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), raster


def _plane_bary(V, F, face, uv, R):
    """Unclipped barycentrics of camera points ``uv`` in the projected faces ``face``,
    and the faces' camera coordinates (h, 3, 3)."""
    tri = V[F[face]] @ R.T
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    den = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    den = np.where(den == 0.0, 1e-300, den)
    b1 = ((uv[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (uv[:, 1] - a[:, 1])) / den
    b2 = ((b[:, 0] - a[:, 0]) * (uv[:, 1] - a[:, 1]) - (uv[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / den
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1), tri


def unproject(xy: np.ndarray, raster: Raster, V: np.ndarray, F: np.ndarray, *,
              window_px: int = 2, gap: float = 0.03):
    """Carry continuous image points back onto the mesh through a raster.

    The pixel under each point gives the visible face; the viewing ray through the exact
    point meets that face's plane (orthographic rays are parallel to the view axis), and
    the barycentrics of that meeting point (clipped into the triangle) give the surface
    point.

    Slits: a point on a slit (between the lips, an eye opening without an eyeball) sees
    through to a surface far behind, and a point just off the outline sees background.
    When the pixel is background, or its surface lies more than ``gap`` behind the plane
    of the front-most surface within ``window_px`` pixels extended to the point, that
    front-most pixel (the nearest to the point among equals) is used instead: the
    landmark belongs on the skin at the edge of the slit, not inside the skull. The
    plane test (not the raw depth) keeps points on a steep outline, where the depth
    falls fast but without a jump. Points with no surface in the window get face -1 and
    NaN.

    Parameters
    ----------
    xy : (k, 2) float64
        Continuous image coordinates in ``raster.view``.
    raster : Raster
    V : (n, 3) float64
        The canonical-frame vertices the raster was made from.
    F : (m, 3) int64
    window_px : int
        Half width of the search window, pixels (0: the pixel under the point only).
    gap : float
        Depth jump that counts as a slit, canonical units (metres).

    Returns
    -------
    points : (k, 3) float64
        Canonical-frame surface points (NaN where none).
    face : (k,) int64
    bary : (k, 3) float64
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    view = raster.view
    n = view.size
    k = np.arange(len(xy))
    fin = np.isfinite(xy).all(axis=1)
    safe = np.where(fin[:, None], xy, -1e9)
    col = np.floor(np.clip(safe[:, 0], -1e6, 1e6)).astype(np.int64)
    row = np.floor(np.clip(safe[:, 1], -1e6, 1e6)).astype(np.int64)
    r = max(int(window_px), 0)
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    wr = row[:, None] + di.ravel()[None, :]  # (k, w) window pixels
    wc = col[:, None] + dj.ravel()[None, :]
    centre = (2 * r + 1) * r + r
    inside = fin[:, None] & (wr >= 0) & (wr < n) & (wc >= 0) & (wc < n)
    wr_c, wc_c = np.clip(wr, 0, n - 1), np.clip(wc, 0, n - 1)
    dep = np.where(inside, raster.depth[wr_c, wc_c], -np.inf)
    front = dep.max(axis=1)
    own_face = np.where(inside[:, centre], raster.face[wr_c[:, centre], wc_c[:, centre]], -1)
    # front-most window pixel, the nearest to the point among (numerically) equal depths
    d2 = (wr + 0.5 - safe[:, 1:2]) ** 2 + (wc + 0.5 - safe[:, 0:1]) ** 2
    cand = np.isfinite(dep) & (dep >= front[:, None] - 1e-9 * max(1.0, view.half))
    pick = np.argmin(np.where(cand, d2, np.inf), axis=1)
    pick_face = np.where(np.isfinite(front), raster.face[wr_c[k, pick], wc_c[k, pick]], -1)
    uv_all = image_to_view(safe, view)
    face = own_face.copy()
    test = (own_face >= 0) & (pick_face >= 0) & (pick_face != own_face)
    if test.any():
        Bo, To = _plane_bary(V, F, own_face[test], uv_all[test], view.R)
        Bp, Tp = _plane_bary(V, F, pick_face[test], uv_all[test], view.R)
        w_own = (np.clip(Bo, 0.0, None) / np.clip(Bo, 0.0, None).sum(axis=1, keepdims=True)
                 * To[:, :, 2]).sum(axis=1)
        w_front = (Bp * Tp[:, :, 2]).sum(axis=1)
        slit = np.zeros(len(xy), dtype=bool)
        slit[test] = w_own < w_front - gap
        face[slit] = pick_face[slit]
    off = (own_face < 0) & (pick_face >= 0)
    face[off] = pick_face[off]
    hit = face >= 0
    points = np.full((len(xy), 3), np.nan)
    bary = np.zeros((len(xy), 3))
    if hit.any():
        B, _ = _plane_bary(V, F, face[hit], uv_all[hit], view.R)
        B = np.clip(B, 0.0, None)
        B /= B.sum(axis=1, keepdims=True)
        bary[hit] = B
        points[hit] = (B[:, :, None] * V[F[face[hit]]]).sum(axis=1)
    return points, face, bary

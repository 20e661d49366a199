"""Projection, near-plane clipping and a painter's-algorithm rasteriser for synthetic cameras.

The generic half of the renderer: a ``Mesh`` of ground polygons, box faces, lamp quads and
camera-facing discs (built once per frame by ``MeshBuilder``) and ``paint``, which projects it
through one camera with one matmul per array, culls, clips at the near plane and fills with
OpenCV. render.py decides what the world looks like.

Frames: *global* (x east, y north, z up, metres), *vehicle* (the ego's; ``ego_pose`` maps it
to global) and Waymo's *camera* frame (x along the optical axis, y left, z up), which projects
to pixels as ``u = c_u - f_u * y / x``, ``v = c_v - f_v * z / x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipelines.synthetic.cameras import CameraSpec

NEAR_M = 0.5  # near plane: geometry with camera-frame x below this is clipped away
# Sub-pixel precision of polygon and circle vertices handed to OpenCV (fixed point, 4 bits).
SHIFT = 4
_SCALE = float(1 << SHIFT)
_LIMIT_PX = 2.0e7  # |pixel| clamp; 2e7 * 16 stays inside int32

Color = tuple[int, int, int]  # BGR


@dataclass(frozen=True)
class CameraView:
    """One camera placed in the world at one frame."""

    spec: CameraSpec
    rotation: np.ndarray  # (3, 3) global -> camera frame
    translation: np.ndarray  # (3,) global -> camera frame, metres
    position: np.ndarray  # (3,) camera centre, global frame, metres
    planes: np.ndarray  # (5, 3) unit inward normals (near, 4 sides), camera frame
    offsets: np.ndarray  # (5,) plane offsets: inside where normal . p + offset >= 0


def camera_view(spec: CameraSpec, ego_pose: np.ndarray) -> CameraView:
    """Place ``spec`` on the ego car whose ``ego_pose`` (4, 4) maps vehicle to global frame."""
    cam_to_global = np.asarray(ego_pose, dtype=np.float64) @ spec.extrinsic
    rotation = cam_to_global[:3, :3].T
    position = cam_to_global[:3, 3].copy()
    translation = -rotation @ position
    w, h = float(spec.width), float(spec.height)
    # Side planes through the optical centre and the image edges: u >= 0 <=> c_u x - f_u y >= 0.
    sides = np.array(
        [
            [spec.c_u, -spec.f_u, 0.0],
            [w - spec.c_u, spec.f_u, 0.0],
            [spec.c_v, 0.0, -spec.f_v],
            [h - spec.c_v, 0.0, spec.f_v],
        ]
    )
    sides /= np.linalg.norm(sides, axis=1, keepdims=True)
    planes = np.vstack([[1.0, 0.0, 0.0], sides])
    offsets = np.array([-NEAR_M, 0.0, 0.0, 0.0, 0.0])
    return CameraView(spec, rotation, translation, position, planes, offsets)


def to_camera(view: CameraView, points_global: np.ndarray) -> np.ndarray:
    """Global-frame points (..., 3) into the camera frame (..., 3), metres; one matmul."""
    return points_global @ view.rotation.T + view.translation


def pinhole(spec: CameraSpec, points_camera: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) with x > 0; no validity check."""
    inv_x = 1.0 / points_camera[:, 0]
    u = spec.c_u - spec.f_u * points_camera[:, 1] * inv_x
    v = spec.c_v - spec.f_v * points_camera[:, 2] * inv_x
    return np.stack([u, v], axis=1)


def spheres_visible(view: CameraView, centers_camera: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Whether each sphere (camera-frame centre (M, 3), radius (M,) metres) may touch the image.

    Conservative: a sphere is dropped only when it lies wholly outside one frustum plane, so
    nothing behind the near plane or beside the view costs any drawing.
    """
    dist = centers_camera @ view.planes.T + view.offsets  # (M, 5)
    return np.all(dist >= -radii[:, None], axis=1)


def clip_near(poly_camera: np.ndarray, near: float = NEAR_M) -> np.ndarray:
    """Clip a planar polygon (K, 3), camera frame, to the half-space x >= ``near``.

    Sutherland-Hodgman against one plane, vectorised: each vertex is kept when inside, and
    each edge that crosses the plane contributes its crossing point. Returns (K', 3), possibly
    empty. Valid for concave polygons too (fillPoly copes with the degenerate seams).
    """
    d = poly_camera[:, 0] - near
    inside = d >= 0.0
    if inside.all():
        return poly_camera
    if not inside.any():
        return poly_camera[:0]
    n = len(d)
    nxt = np.empty(n, dtype=np.intp)
    nxt[:-1] = np.arange(1, n)
    nxt[-1] = 0
    cross = np.flatnonzero(inside != inside[nxt])  # edges i -> i + 1 that cross the plane
    j = nxt[cross]
    t = d[cross] / (d[cross] - d[j])
    crossing = poly_camera[cross] + t[:, None] * (poly_camera[j] - poly_camera[cross])
    crossing[:, 0] = near  # exact, so the projection never divides by less than the near plane
    # Kept vertex i sorts at 2i, the crossing on the edge leaving it at 2i + 1.
    keep = np.flatnonzero(inside)
    order = np.argsort(np.concatenate([2 * keep, 2 * cross + 1]), kind="stable")
    return np.concatenate([poly_camera[keep], crossing])[order]


def fixed_point(uv: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) as OpenCV's fixed-point int32 vertices (``SHIFT`` fractional bits).

    Clamped far outside any image so that vertices on the near plane cannot overflow int32.
    """
    return np.rint(np.clip(uv, -_LIMIT_PX, _LIMIT_PX) * _SCALE).astype(np.int32)


def fill_polygon(
    img: np.ndarray, spec: CameraSpec, poly_camera: np.ndarray, color: Color, convex: bool = True
) -> None:
    """Fill a camera-frame planar polygon (K, 3), clipped at the near plane, into ``img``."""
    poly = clip_near(poly_camera)
    if len(poly) < 3:
        return
    uv = fixed_point(pinhole(spec, poly))
    if convex:
        cv2.fillConvexPoly(img, uv, color, cv2.LINE_8, SHIFT)
    else:
        cv2.fillPoly(img, [uv], color, cv2.LINE_8, SHIFT)


def fill_quads(img: np.ndarray, spec: CameraSpec, quads_camera: np.ndarray, color: Color) -> None:
    """Fill many camera-frame quads (Q, 4, 3) of one colour (lane dashes) in one OpenCV call."""
    if len(quads_camera) == 0:
        return
    min_x = quads_camera[:, :, 0].min(axis=1)
    max_x = quads_camera[:, :, 0].max(axis=1)
    whole = quads_camera[min_x >= NEAR_M]
    polys = []
    if len(whole):
        uv = pinhole(spec, whole.reshape(-1, 3)).reshape(-1, 4, 2)
        polys.extend(fixed_point(uv))
    for quad in quads_camera[(min_x < NEAR_M) & (max_x >= NEAR_M)]:
        clipped = clip_near(quad)
        if len(clipped) >= 3:
            polys.append(fixed_point(pinhole(spec, clipped)))
    if polys:
        cv2.fillPoly(img, polys, color, cv2.LINE_8, SHIFT)


# Box corners (unit cube) and faces as corner indices; face k has outward normal BOX_NORMALS[k].
_CORNERS = 0.5 * np.array(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1],
     [-1, 1, 1]], dtype=np.float64)  # fmt: skip
_FACES = np.array(
    [[0, 1, 5, 4], [2, 3, 7, 6], [3, 0, 4, 7], [1, 2, 6, 5], [4, 5, 6, 7], [3, 2, 1, 0]]
)
BOX_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
BOX_FACE_NAMES = ("front", "back", "left", "right", "top", "bottom")


@dataclass
class Mesh:
    """One frame's drawables, camera-independent, in the global frame.

    ``ground`` polygons and ``dashes`` lie on the ground and are painted first, in order; then
    objects far to near. An object is a range of box-face quads, then discs (glows, round
    lamps), then lamp quads, painted in that order.
    """

    ground: list[tuple[np.ndarray, Color, bool]]  # (K, 3) polygon, colour, convex
    dashes: np.ndarray  # (D, 4, 3) lane-dash quads
    dash_color: Color
    quads: np.ndarray  # (Q, 4, 3) box faces, then lamp quads
    quad_normals: np.ndarray  # (Q, 3) outward; drawn only when facing the camera
    quad_colors: list[Color]
    discs: np.ndarray  # (C, 3) disc centres
    disc_normals: np.ndarray  # (C, 3) unit facing direction
    disc_cos_min: np.ndarray  # (C,) drawn where cos(angle to the camera) exceeds this
    disc_radius_m: np.ndarray  # (C,)
    disc_min_frac: np.ndarray  # (C,) floor on the radius, as a fraction of the image width
    disc_colors: list[Color]
    centers: np.ndarray  # (M, 3) object centres (culling and painter's order)
    radii: np.ndarray  # (M,) bounding-sphere radii, metres
    ranges: list[tuple[int, int, int, int, int, int]]  # per object: quads, discs, lamp quads


class MeshBuilder:
    """Collects objects (boxes, lamp quads, discs); ``build`` vectorises their geometry.

    The add methods take plain sequences and only store them: one frame adds a few hundred
    primitives, so per-call numpy work would dominate.
    """

    def __init__(self) -> None:
        self._boxes: list[tuple] = []  # (centre, dims, yaw, base colour (3,) or (6, 3))
        self._lamps: list[tuple] = []  # (centre, lateral, half_w, half_h, normal, colour)
        self._discs: list[tuple] = []  # (centre, normal, cos_min, radius_m, min_frac, colour)
        self._objects: list[tuple] = []  # (centre, radius, b0, b1, d0, d1, l0, l1)
        self._open = (0, 0, 0)

    def begin(self) -> None:
        """Start an object: what is added until ``end`` is culled and sorted as one."""
        self._open = (len(self._boxes), len(self._discs), len(self._lamps))

    def end(self, center, radius_m: float) -> None:
        """Close the object with its bounding sphere (global centre (3,), radius in metres)."""
        b0, d0, l0 = self._open
        self._objects.append(
            (center, radius_m, b0, len(self._boxes), d0, len(self._discs), l0, len(self._lamps))
        )

    def box(self, center, dims, yaw_rad: float, face_base) -> None:
        """A box: centre (3,), (length, width, height) m, global yaw, base BGR (6, 3) or (3,).

        Face order is ``BOX_FACE_NAMES``; ``build`` shades the base colours.
        """
        self._boxes.append((center, dims, yaw_rad, face_base))

    def lamp(self, center, lateral, half_w: float, half_h: float, normal, color: Color) -> None:
        """A vertical quad: centre (3,), horizontal unit axis (3,), half sizes (m), outward
        normal (3,), emissive colour."""
        self._lamps.append((center, lateral, half_w, half_h, normal, color))

    def disc(self, center, normal, cos_min: float, radius_m: float, min_frac: float, color):
        """A camera-facing disc, drawn where the camera lies within acos(cos_min) of normal."""
        self._discs.append((center, normal, cos_min, radius_m, min_frac, color))

    def build(self, ground, dashes, dash_color: Color, shade, face_shade: np.ndarray) -> Mesh:
        """The mesh; ``shade`` maps base colours (..., 3) to uint8 surface colours, after
        multiplying by ``face_shade`` (6,), the brightness of each box face."""
        n_box = len(self._boxes)
        quads, normals, colors = np.zeros((0, 4, 3)), np.zeros((0, 3)), []
        if n_box:
            cols = list(zip(*self._boxes, strict=True))
            centers = np.array(cols[0], float)
            dims = np.array(cols[1], float)
            yaw = np.array(cols[2], float)
            c, s = np.cos(yaw), np.sin(yaw)
            rot = np.zeros((n_box, 3, 3))
            rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
            rot[:, 2, 2] = 1.0
            corners = np.einsum("bij,bkj->bki", rot, _CORNERS[None] * dims[:, None, :])
            quads = (corners + centers[:, None, :])[:, _FACES].reshape(-1, 4, 3)  # (6B, 4, 3)
            normals = np.einsum("bij,kj->bki", rot, BOX_NORMALS).reshape(-1, 3)
            base = np.empty((n_box, 6, 3))
            for i, face_base in enumerate(cols[3]):
                base[i] = face_base  # broadcasts a single colour over the six faces
            base *= face_shade[None, :, None]
            colors = [tuple(c) for c in shade(base).reshape(-1, 3).tolist()]
        lamp_quads, lamp_normals, lamp_colors = np.zeros((0, 4, 3)), np.zeros((0, 3)), []
        if self._lamps:
            cols = list(zip(*self._lamps, strict=True))
            ctr = np.array(cols[0], float)[:, None, :]
            lat = np.array(cols[1], float)[:, None, :] * np.array(cols[2], float)[:, None, None]
            up = np.zeros_like(lat)
            up[:, 0, 2] = cols[3]
            lamp_quads = np.concatenate([ctr - lat - up, ctr + lat - up, ctr + lat + up,
                                         ctr - lat + up], axis=1)  # fmt: skip
            lamp_normals = np.array(cols[4], float)
            lamp_colors = list(cols[5])
        d = list(zip(*self._discs, strict=True)) if self._discs else [()] * 6
        n_q = 6 * n_box
        return Mesh(
            ground=ground,
            dashes=dashes,
            dash_color=dash_color,
            quads=np.concatenate([quads, lamp_quads]),
            quad_normals=np.concatenate([normals, lamp_normals]),
            quad_colors=colors + lamp_colors,
            discs=np.array(d[0], float).reshape(-1, 3),
            disc_normals=np.array(d[1], float).reshape(-1, 3),
            disc_cos_min=np.array(d[2], float),
            disc_radius_m=np.array(d[3], float),
            disc_min_frac=np.array(d[4], float),
            disc_colors=list(d[5]),
            centers=np.array([o[0] for o in self._objects], float).reshape(-1, 3),
            radii=np.array([o[1] for o in self._objects], float),
            ranges=[
                (6 * b0, 6 * b1, d0, d1, n_q + l0, n_q + l1)
                for _, _, b0, b1, d0, d1, l0, l1 in self._objects
            ],  # fmt: skip
        )


def paint(img: np.ndarray, mesh: Mesh, view: CameraView) -> None:
    """Paint ``mesh`` through ``view`` onto ``img`` (H, W, 3) in place, far to near."""
    spec = view.spec
    for poly, color, convex in mesh.ground:
        fill_polygon(img, spec, to_camera(view, poly), color, convex)
    fill_quads(img, spec, to_camera(view, mesh.dashes), mesh.dash_color)
    if len(mesh.centers) == 0:
        return
    # Quads: one projection for all, back-face culling, a fast path for those wholly in front.
    qc = to_camera(view, mesh.quads)  # (Q, 4, 3)
    qx = qc[:, :, 0]
    facing = np.einsum("ij,ij->i", view.position - mesh.quads.mean(axis=1), mesh.quad_normals)
    draw_q = ((facing > 0.0) & (qx.max(axis=1) >= NEAR_M)).tolist()
    whole_q = (qx.min(axis=1) >= NEAR_M).tolist()
    safe = qc.copy()
    safe[:, :, 0] = np.maximum(qx, NEAR_M)  # for the fast path only; the others are clipped
    uv_q = fixed_point(pinhole(spec, safe.reshape(-1, 3))).reshape(-1, 4, 2)
    d_ok, d_center, d_radius = _discs(mesh, view)
    shown = np.flatnonzero(spheres_visible(view, to_camera(view, mesh.centers), mesh.radii))
    dist = np.linalg.norm(mesh.centers[shown] - view.position, axis=1)
    colors_q, colors_d = mesh.quad_colors, mesh.disc_colors

    def quads(lo: int, hi: int) -> None:
        for q in range(lo, hi):
            if draw_q[q]:
                if whole_q[q]:
                    cv2.fillConvexPoly(img, uv_q[q], colors_q[q], cv2.LINE_8, SHIFT)
                else:
                    fill_polygon(img, spec, qc[q], colors_q[q])

    for obj in shown[np.argsort(-dist, kind="stable")].tolist():
        b0, b1, d0, d1, l0, l1 = mesh.ranges[obj]
        quads(b0, b1)
        for d in range(d0, d1):
            if d_ok[d]:
                cv2.circle(img, d_center[d], d_radius[d], colors_d[d], -1, cv2.LINE_8, SHIFT)
        quads(l0, l1)


def _discs(mesh: Mesh, view: CameraView) -> tuple[list, list, list]:
    """Per disc: whether to draw, fixed-point centre and radius (``SHIFT`` fractional bits).

    The radius is floored at a fraction of the image width: the deliberate exaggeration that
    keeps lamps visible to a CNN at range.
    """
    if len(mesh.discs) == 0:
        return [], [], []
    spec = view.spec
    to_cam = view.position - mesh.discs
    cos = np.einsum("ij,ij->i", to_cam, mesh.disc_normals) / np.linalg.norm(to_cam, axis=1)
    dc = to_camera(view, mesh.discs)
    x = np.maximum(dc[:, 0], NEAR_M)
    uv = pinhole(spec, np.column_stack([x, dc[:, 1:]]))
    r = np.maximum(spec.f_u * mesh.disc_radius_m / x, mesh.disc_min_frac * spec.width)
    on_image = (
        (uv[:, 0] + r >= 0) & (uv[:, 0] - r <= spec.width)
        & (uv[:, 1] + r >= 0) & (uv[:, 1] - r <= spec.height)
    )  # fmt: skip
    ok = (cos > mesh.disc_cos_min) & (dc[:, 0] >= NEAR_M) & on_image
    centers = [tuple(p) for p in fixed_point(uv).tolist()]
    radii = np.rint(r * _SCALE).astype(np.int64).tolist()
    return ok.tolist(), centers, radii

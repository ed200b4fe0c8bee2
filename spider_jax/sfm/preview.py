"""A picture and a 3D file of a calibration: ``preview.png`` (the reconstruction seen from above and from the
side) and ``scene.glb`` (the sparse points and the camera frusta as glTF binary, for any glTF viewer and
gradio's ``gr.Model3D``).

Pure functions on arrays (:class:`SceneArrays`: camera centres, ``cam_from_world`` rotations, intrinsics,
image sizes, points and their colours); :func:`reconstruction_arrays` takes them from a pycolmap
Reconstruction without changing it. Drawing is numpy and OpenCV: orthographic projections onto the plane
perpendicular to the cameras' mean up direction (and onto a vertical plane along the scene's main horizontal
direction), scaled to the 1st-99th percentiles of the points and cameras, so a few far outliers do not
shrink the scene. Cameras are coloured by their order (turbo colour map, first blue, last red) or, with
several cameras (intrinsics groups), by camera. Many points are subsampled for the picture
(:data:`MAX_DRAWN_POINTS`) and for the glb (:data:`MAX_GLB_POINTS`). The glb needs ``trimesh`` (the ``sfm``
extra), imported by :func:`scene_glb` and :func:`glb_counts` only.

In the glb every camera is a node of its own, ``camera_<image name>`` (a ``Path3D`` of 8 line segments: the
centre to the image corners, and the image rectangle), and the points are the node ``points`` (a point cloud
with colours); one transform on every node puts the scene's up direction on glTF's +Y and its centre at the
origin. :func:`glb_counts` reads the counts back.
"""

from __future__ import annotations

import io
from typing import NamedTuple

import numpy as np

PANEL_W, PANEL_H, CAPTION_H = 640, 560, 56
IMAGE_W, IMAGE_H = 2 * PANEL_W, PANEL_H + CAPTION_H  # preview.png: two panels side by side over a caption
BACKGROUND = (32, 32, 32)  # BGR
MAX_DRAWN_POINTS = 50_000
MAX_GLB_POINTS = 200_000
CAMERA_PREFIX = "camera_"
_MARGIN, _TITLE = 16, 26  # pixels: around a panel's drawing, and its title band
_PALETTE = np.array(  # RGB, one per camera group (cycled)
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
     [227, 119, 194], [188, 189, 34], [23, 190, 207], [127, 127, 127]], np.uint8)  # fmt: skip


class SceneArrays(NamedTuple):
    """A reconstruction as arrays: ``N`` registered images and ``M`` points (world coordinates)."""

    names: list  # [N] image names
    centers: np.ndarray  # [N, 3] camera centres
    rotations: np.ndarray  # [N, 3, 3] cam_from_world rotations
    intrinsics: np.ndarray  # [N, 3, 3] K
    sizes: np.ndarray  # [N, 2] image width, height (pixels)
    camera_ids: np.ndarray  # [N] the camera (intrinsics group) of each image
    points: np.ndarray  # [M, 3]
    colors: np.ndarray  # [M, 3] uint8 RGB


def subsample(n: int, limit: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``limit`` of ``n`` items: all of them when ``n <= limit``, else a random
    subset (``seed``)."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=limit, replace=False))


def reconstruction_arrays(rec, max_points: int = MAX_GLB_POINTS, seed: int = 0) -> SceneArrays:
    """The registered images (in name order) and at most ``max_points`` points of a pycolmap Reconstruction
    (read only)."""
    images = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
    n = len(images)
    centers, rotations = np.zeros((n, 3)), np.zeros((n, 3, 3))
    intrinsics, sizes, camera_ids = np.zeros((n, 3, 3)), np.zeros((n, 2)), np.zeros(n, np.int64)
    for k, im in enumerate(images):
        T = np.asarray(im.cam_from_world().matrix(), np.float64)
        rotations[k], centers[k] = T[:3, :3], -T[:3, :3].T @ T[:3, 3]
        cam = rec.camera(im.camera_id)
        intrinsics[k] = cam.calibration_matrix()
        sizes[k], camera_ids[k] = (cam.width, cam.height), im.camera_id
    ids = list(rec.point3D_ids())
    keep = subsample(len(ids), max_points, seed)
    pts = [rec.point3D(ids[i]) for i in keep]
    points = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    colors = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    return SceneArrays([im.name for im in images], centers, rotations, intrinsics, sizes, camera_ids, points, colors)


def frustum_scale(centers: np.ndarray, points: np.ndarray) -> float:
    """Depth of the drawn frusta: 4 % of the scene's robust extent, at most the median distance between
    consecutive cameras (a sequence's frusta do not overlap)."""
    cloud = points if len(points) >= 8 else np.concatenate([points, centers])
    if len(cloud) == 0:
        return 1.0
    lo, hi = np.percentile(cloud, [2, 98], axis=0)
    scale = 0.04 * float(np.linalg.norm(hi - lo))
    if len(centers) > 1:
        step = float(np.median(np.linalg.norm(np.diff(centers, axis=0), axis=1)))
        if step > 0:
            scale = min(scale, step) if scale > 0 else step
    return scale if scale > 0 else 1.0


def frustum_lines(centers, rotations, intrinsics, sizes, scale: float) -> np.ndarray:
    """``[N, 8, 2, 3]`` line segments of each camera's frustum at depth ``scale``: centre to the 4 image
    corners, then the image rectangle."""
    w, h = sizes[:, 0], sizes[:, 1]
    u = np.stack([np.zeros_like(w), w, w, np.zeros_like(w)], 1)  # [N, 4] corners, clockwise from top left
    v = np.stack([np.zeros_like(h), np.zeros_like(h), h, h], 1)
    pix = np.stack([u, v, np.ones_like(u)], -1)  # [N, 4, 3]
    rays = np.einsum("nij,nkj->nki", np.linalg.inv(intrinsics), pix)  # camera frame, z = 1
    corners = centers[:, None] + scale * np.einsum("nji,nkj->nki", rotations, rays)  # R^T @ ray
    c = np.broadcast_to(centers[:, None], corners.shape)
    spokes = np.stack([c, corners], 2)
    ring = np.stack([corners, np.roll(corners, -1, axis=1)], 2)
    return np.concatenate([spokes, ring], 1)


def camera_colors(camera_ids: np.ndarray) -> np.ndarray:
    """``[N, 3]`` uint8 RGB: by order (turbo: first blue, last red), or by camera when there are several."""
    import cv2

    groups = np.unique(camera_ids)
    if len(groups) > 1:
        return _PALETTE[np.searchsorted(groups, camera_ids) % len(_PALETTE)]
    ramp = np.linspace(0, 255, max(len(camera_ids), 1)).astype(np.uint8)[: len(camera_ids)]
    bgr = cv2.applyColorMap(ramp[:, None], cv2.COLORMAP_TURBO)[:, 0]
    return bgr[:, ::-1].copy()


def view_axes(rotations: np.ndarray, points: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rows ``(e1, e2, up)``, right-handed: ``up`` the cameras' mean up direction (image -y; the
    points' least-spread direction when the cameras disagree), ``e1`` the main horizontal direction (signed so
    that the last camera lies further along it than the first)."""
    cloud = points if len(points) >= 8 else np.concatenate([points, centers])
    centred = cloud - cloud.mean(0) if len(cloud) else np.eye(3)
    up = -rotations[:, 1, :].mean(0) if len(rotations) else np.zeros(3)  # R^T @ (0, -1, 0) = -(row 1 of R)
    if np.linalg.norm(up) < 0.3:  # no agreed up: the direction the cloud is thinnest in
        up = np.linalg.svd(centred, full_matrices=False)[2][-1] if len(centred) >= 3 else np.array([0, 0, 1.0])
    up = up / np.linalg.norm(up)
    flat = centred - np.outer(centred @ up, up)
    e1 = np.linalg.svd(flat, full_matrices=False)[2][0] if len(flat) >= 2 else np.zeros(3)
    if np.linalg.norm(e1 - (e1 @ up) * up) < 1e-6:
        e1 = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = e1 - (e1 @ up) * up
    e1 /= np.linalg.norm(e1)
    if len(centers) > 1 and (centers[-1] - centers[0]) @ e1 < 0:  # the first camera on the left
        e1 = -e1
    return np.stack([e1, np.cross(up, e1), up])


class _Panel(NamedTuple):
    right: np.ndarray  # world direction of the panel's +x
    up: np.ndarray  # world direction of the panel's up (-y)
    toward: np.ndarray  # world direction toward the viewer (nearer is drawn later)
    title: str


def _panels(axes: np.ndarray) -> list[_Panel]:
    e1, e2, up = axes
    return [_Panel(e1, e2, up, "from above"), _Panel(e1, up, -e2, "from the side")]


def panel_fit(panel: _Panel, points: np.ndarray, frusta: np.ndarray) -> tuple[float, np.ndarray]:
    """``(pixels per unit, offset)`` of a panel, pixel = ``offset + s * (x, -y)`` (:func:`project`): the equal-aspect
    fit into its drawing area of the 1st-99th percentiles of the ``points`` ([M, 3]) joined with the
    0.5th-99.5th of the frusta's ends (``[N, 8, 2, 3]``, :func:`frustum_lines`), so far outliers fall off it
    and the cameras, a few among many points, stay on it."""
    area_w, area_h = PANEL_W - 2 * _MARGIN, PANEL_H - 2 * _MARGIN - _TITLE
    centre = np.array([PANEL_W / 2, _TITLE + _MARGIN + area_h / 2])
    boxes = [np.percentile(xyz @ np.stack([panel.right, panel.up], 1), q, axis=0)
             for xyz, q in ((points, [1, 99]), (frusta.reshape(-1, 3), [0.5, 99.5])) if len(xyz)]  # fmt: skip
    if not boxes:
        return 1.0, centre
    lo, hi = np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)
    span = np.maximum(hi - lo, 1e-9)
    s = float(min(area_w / span[0], area_h / span[1]))
    mid = (lo + hi) / 2
    return s, centre - s * np.array([mid[0], -mid[1]])


def project(xyz: np.ndarray, panel: _Panel, s: float, offset: np.ndarray) -> np.ndarray:
    """``[..., 2]`` pixel coordinates (within the panel) of world points ``xyz`` ([..., 3])."""
    x, y = xyz @ panel.right, xyz @ panel.up
    return offset + s * np.stack([x, -y], -1)


def _draw_panel(img, panel: _Panel, scene: SceneArrays, lines: np.ndarray, cam_bgr: np.ndarray, drawn: np.ndarray):
    import cv2

    pts = scene.points[drawn]
    s, offset = panel_fit(panel, pts, lines)
    if len(pts):
        order = np.argsort(pts @ panel.toward)  # far first: nearer points overwrite
        uv = np.round(project(pts[order], panel, s, offset)).astype(np.int64)
        bgr = scene.colors[drawn][order][:, ::-1]
        splat = range(2 if len(pts) > 20_000 else 3)  # 2x2 or, for a sparse cloud, 3x3 pixels a point
        for du in splat:
            for dv in splat:
                u, v = uv[:, 0] + du, uv[:, 1] + dv
                ok = (u >= 0) & (u < PANEL_W) & (v >= _TITLE) & (v < PANEL_H)
                img[v[ok], u[ok]] = bgr[ok]
    seg = np.round(project(lines, panel, s, offset) * 16).astype(np.int64)  # 4 fractional bits
    lim = 1 << 26  # far-off endpoints (an outlier camera) stay within cv2's integer range
    seg = np.clip(seg, -lim, lim)
    for k in range(len(lines)):
        color = tuple(int(c) for c in cam_bgr[k])
        for a, b in seg[k]:
            cv2.line(img, tuple(map(int, a)), tuple(map(int, b)), color, 1, cv2.LINE_AA, shift=4)
    centres = np.round(project(scene.centers, panel, s, offset)).astype(np.int64)
    for k, (u, v) in enumerate(centres):
        if 0 <= u < PANEL_W and _TITLE <= v < PANEL_H:
            cv2.circle(img, (int(u), int(v)), 2, tuple(int(c) for c in cam_bgr[k]), -1, cv2.LINE_AA)
    img[:_TITLE] = BACKGROUND
    cv2.putText(img, panel.title, (_MARGIN, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (230, 230, 230), 1, cv2.LINE_AA)


def caption_lines(registered: int, n_images: int, n_points: int, reproj_px: float, auc30: float | None = None,
                  n_cameras: int = 1) -> list[str]:  # fmt: skip
    """The caption: registered / total images, points, mean reprojection error (and AUC@30), the colours."""
    first = (
        f"{registered} / {n_images} images registered, {n_points} points, mean reprojection error {reproj_px:.2f} px"
    )
    if auc30 is not None:
        first += f", AUC@30 {auc30:.1f}"
    colours = f"cameras coloured by camera ({n_cameras})" if n_cameras > 1 else "cameras coloured by order (blue first)"
    return [first, f"{colours}; points in their image colour"]


def render_preview(scene: SceneArrays, caption: list[str], seed: int = 0) -> np.ndarray:
    """``[IMAGE_H, IMAGE_W, 3]`` uint8 BGR: the scene from above (left) and from the side (right) over the
    ``caption`` lines. At most :data:`MAX_DRAWN_POINTS` points are drawn."""
    import cv2

    img = np.empty((IMAGE_H, IMAGE_W, 3), np.uint8)
    img[:] = BACKGROUND
    drawn = subsample(len(scene.points), MAX_DRAWN_POINTS, seed)
    lines = frustum_lines(scene.centers, scene.rotations, scene.intrinsics, scene.sizes,
                          frustum_scale(scene.centers, scene.points))  # fmt: skip
    cam_bgr = camera_colors(scene.camera_ids)[:, ::-1]
    for k, panel in enumerate(_panels(view_axes(scene.rotations, scene.points, scene.centers))):
        view = img[:PANEL_H, k * PANEL_W : (k + 1) * PANEL_W]  # a view: drawing into it draws into img
        _draw_panel(view, panel, scene, lines, cam_bgr, drawn)
    cv2.line(img, (PANEL_W, 0), (PANEL_W, PANEL_H), (90, 90, 90), 1)
    cv2.line(img, (0, PANEL_H), (IMAGE_W, PANEL_H), (90, 90, 90), 1)
    for k, line in enumerate(caption[:2]):
        cv2.putText(img, line, (_MARGIN, PANEL_H + 22 + 22 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (230, 230, 230), 1,
                    cv2.LINE_AA)  # fmt: skip
    return img


def png_bytes(image: np.ndarray) -> bytes:
    """A BGR image as PNG."""
    import cv2

    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return data.tobytes()


def glb_transform(scene: SceneArrays) -> np.ndarray:
    """``[4, 4]``: the scene's up (:func:`view_axes`) to glTF's +Y, its median point (or camera) to the origin."""
    e1, e2, up = view_axes(scene.rotations, scene.points, scene.centers)
    cloud = scene.points if len(scene.points) else scene.centers
    centre = np.median(cloud, 0) if len(cloud) else np.zeros(3)
    R = np.stack([e1, up, -e2])  # x right, y up, z toward the viewer (e1 x up = -e2)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ centre
    return T


def scene_glb(scene: SceneArrays, seed: int = 0) -> bytes:
    """The points (at most :data:`MAX_GLB_POINTS`, with colours) and one frustum node per camera as glTF
    binary (needs ``trimesh``)."""
    import trimesh
    from trimesh.path.entities import Line

    out = trimesh.Scene()
    T = glb_transform(scene)
    keep = subsample(len(scene.points), MAX_GLB_POINTS, seed)
    if len(keep):
        rgba = np.concatenate([scene.colors[keep], np.full((len(keep), 1), 255, np.uint8)], 1)
        cloud = trimesh.PointCloud(scene.points[keep], colors=rgba)
        out.add_geometry(cloud, node_name="points", geom_name="points", transform=T)
    lines = frustum_lines(scene.centers, scene.rotations, scene.intrinsics, scene.sizes,
                          frustum_scale(scene.centers, scene.points))  # fmt: skip
    rgb = camera_colors(scene.camera_ids)
    pairs = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)]  # centre 0, corners 1-4
    for k, name in enumerate(scene.names):
        vertices = np.concatenate([lines[k, :1, 0], lines[k, :4, 1]])
        color = np.append(rgb[k], 255).astype(np.uint8)
        path = trimesh.path.Path3D(
            entities=[Line(list(p), color=color) for p in pairs], vertices=vertices, process=False
        )
        out.add_geometry(path, node_name=CAMERA_PREFIX + name, geom_name=CAMERA_PREFIX + name, transform=T)
    return out.export(file_type="glb")


def glb_counts(data: bytes) -> dict:
    """``{"points", "cameras"}`` of a glb :func:`scene_glb` wrote: the points of its point-cloud nodes and its
    ``camera_*`` path nodes (needs ``trimesh``)."""
    import trimesh

    loaded = trimesh.load(io.BytesIO(data), file_type="glb", force="scene")
    points = cameras = 0
    for node in loaded.graph.nodes_geometry:
        geometry = loaded.geometry[loaded.graph[node][1]]
        if isinstance(geometry, trimesh.PointCloud):
            points += len(geometry.vertices)
        elif isinstance(geometry, trimesh.path.Path3D) and node.startswith(CAMERA_PREFIX):
            cameras += 1
    return {"points": points, "cameras": cameras}

"""Camera images of a frame: sky gradient, textured ground with distance haze, object shadows and
z-buffered, shaded, textured object faces.

* Ground: the scene's ground map warped into the image by the homography of the ground plane
  fitted around the ego (one ``cv2.warpPerspective``); sky and haze are computed at quarter
  resolution (they are smooth) and blended in with a soft horizon.
* Objects: every part face that faces the camera is clipped at the near plane, rasterised with
  ``cv2.fillPoly`` in its bounding rectangle, depth-tested per pixel against an inverse-depth
  buffer (``1/z`` is affine in pixel coordinates on a plane), and painted with its texture
  warped by the face's homography, shaded by a sun/ambient model and hazed with distance.
* An id buffer records which actor owns each pixel, giving per-actor visible pixel counts;
  the union of an actor's faces (unoccluded) gives its silhouette, so visibility = visible /
  silhouette (nuScenes ``visibility`` levels).

Cameras are OpenCV (x right, y down, z forward); poses are 4x4 ``cam2global``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from labelfactory.data.synthetic.assets import SceneAssets
from labelfactory.data.synthetic.cameras import CameraSpec
from labelfactory.data.synthetic.lidar import Parts
from labelfactory.data.synthetic.scene import SceneLayout
from labelfactory.geometry.poses import invert_pose
from labelfactory.geometry.iou import clip_polygons

NEAR = 0.1  # metres
FOG_DISTANCE = 120.0  # metres; haze = 1 - exp(-depth / FOG_DISTANCE)
AMBIENT, DIFFUSE = 0.55, 0.5
SHADOW = 0.6  # brightness factor of ground in shadow
_SUBPIXEL = 4  # fillPoly shift bits

# Faces of a unit box: (top-left, top-right, bottom-left) corner signs seen from outside, normal, name.
_FACES = (
    ((1, -1, 1), (1, 1, 1), (1, -1, -1), (1, 0, 0), "front"),
    ((-1, 1, 1), (-1, -1, 1), (-1, 1, -1), (-1, 0, 0), "back"),
    ((1, 1, 1), (-1, 1, 1), (1, 1, -1), (0, 1, 0), "side"),
    ((-1, -1, 1), (1, -1, 1), (-1, -1, -1), (0, -1, 0), "mirror"),
    ((-1, 1, 1), (1, 1, 1), (-1, -1, 1), (0, 0, 1), "top"),
    ((-1, -1, -1), (1, -1, -1), (-1, 1, -1), (0, 0, -1), "bottom"),
)
_FACE_TL, _FACE_TR, _FACE_BL, _FACE_N = (np.array([f[k] for f in _FACES], dtype=np.float64) for k in range(4))
_FACE_NAMES = tuple(f[4] for f in _FACES)


@dataclass
class Rendered:
    """``image`` (H, W, 3) BGR uint8; ``ids`` (H, W) int32 actor index per pixel (-1: ground or
    sky); ``visible`` / ``silhouette`` (N,) pixel counts per actor."""

    image: np.ndarray
    ids: np.ndarray
    visible: np.ndarray
    silhouette: np.ndarray


class CameraRenderer:
    """Renders one camera of the rig; holds the per-camera constants (rays, pixel grids, noise)."""

    def __init__(self, spec: CameraSpec, seed: int):
        self.spec = spec
        self.K = spec.K
        self.K_inv = np.linalg.inv(spec.K)
        w4, h4 = max(2, spec.width // 4), max(2, spec.height // 4)
        u = (np.arange(w4) + 0.5) * (spec.width / w4) - 0.5
        v = (np.arange(h4) + 0.5) * (spec.height / h4) - 0.5
        uu, vv = np.meshgrid(u, v)
        rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ self.K_inv.T
        self.rays = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)
        self.u = np.arange(spec.width, dtype=np.float32)
        self.v = np.arange(spec.height, dtype=np.float32)
        noise = np.random.default_rng(seed).standard_normal((spec.height, spec.width, 3), dtype=np.float32) * 2.5
        self.noise_pos = np.clip(noise, 0, 255).astype(np.uint8)
        self.noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)

    # ------------------------------------------------------------------ background
    def _background(self, layout: SceneLayout, g2c: np.ndarray, cam_centre: np.ndarray, plane: np.ndarray,
                    lit_ground: np.ndarray) -> np.ndarray:
        """Sky gradient and hazed ground (H, W, 3) for the camera at ``g2c`` (global -> camera)."""
        spec = self.spec
        a, b, c = plane
        n_g = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1.0)
        height = (cam_centre[2] - (a * cam_centre[0] + b * cam_centre[1] + c)) * n_g[2]
        n_c = (g2c[:3, :3] @ n_g).astype(np.float32)
        up_c = g2c[:3, 2].astype(np.float32)
        toward = self.rays @ n_c  # < 0: the ray meets the ground
        dist = np.where(toward < -1e-4, height / np.maximum(-toward, 1e-4), np.inf)
        w_ground = np.where(toward < 0, np.exp(-dist / FOG_DISTANCE), 0.0).astype(np.float32)
        elev = np.clip(self.rays @ up_c, 0.0, 1.0) ** 0.6
        zenith, horizon = layout.sky
        sky = (horizon + (zenith - horizon) * elev[..., None]).astype(np.float32)
        size = (spec.width, spec.height)
        sky = cv2.resize(sky, size, interpolation=cv2.INTER_LINEAR).astype(np.uint8)
        w_ground = cv2.resize(w_ground, size, interpolation=cv2.INTER_LINEAR)
        M = np.array([[1.0, 0, 0], [0, 1.0, 0], [a, b, c], [0, 0, 1.0]])
        H = self.K @ g2c[:3, :] @ M @ layout.ground_map.texel_to_global
        ground = cv2.warpPerspective(lit_ground, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                     borderValue=(70, 105, 80))
        return cv2.blendLinear(ground, sky, w_ground, 1.0 - w_ground)

    def _project_polygons(self, poly_g: np.ndarray, count: np.ndarray, g2c: np.ndarray):
        """Clip GLOBAL polygons (K, V, 3) at the near plane; returns camera-frame polygons, counts, pixels."""
        cam = poly_g @ g2c[:3, :3].T + g2c[:3, 3]
        cam, count = clip_polygons(cam, count, axis=2, limit=-NEAR, sign=-1.0)
        z = np.where(cam[..., 2] > 1e-6, cam[..., 2], 1.0)
        uv = (cam @ self.K.T)[..., :2] / z[..., None]
        return cam, count, np.clip(uv, -1e6, 1e6)

    def _shadows(self, img: np.ndarray, boxes: np.ndarray, sun: np.ndarray, plane: np.ndarray, g2c: np.ndarray) -> None:
        """Darken ``img`` in place where the GLOBAL ``boxes`` (N, 7) cast shadows onto the ground plane."""
        if len(boxes) == 0 or sun[2] <= 0.05:
            return
        a, b, c = plane
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) / 2
        cs, sn = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        loc = signs[None] * boxes[:, None, 3:6]
        pts = boxes[:, None, :3] + np.stack([cs[:, None] * loc[..., 0] - sn[:, None] * loc[..., 1],
                                             sn[:, None] * loc[..., 0] + cs[:, None] * loc[..., 1], loc[..., 2]], axis=-1)
        lam = (pts[..., 2] - a * pts[..., 0] - b * pts[..., 1] - c) / (sun[2] - a * sun[0] - b * sun[1])
        foot = pts[..., :2] - lam[..., None] * sun[:2]  # (N, 8, 2) on the ground plane
        hulls = [cv2.convexHull(f.astype(np.float32))[:, 0, :].astype(np.float64) for f in foot]
        count = np.array([len(h) for h in hulls])
        poly = np.zeros((len(hulls), count.max(), 3))
        for k, h in enumerate(hulls):
            poly[k, : len(h), :2] = h
        poly[..., 2] = a * poly[..., 0] + b * poly[..., 1] + c + 0.01
        _, count, uv = self._project_polygons(poly, count, g2c)
        mask = np.zeros(img.shape[:2], dtype=np.uint8)
        for k in np.flatnonzero(count >= 3):  # one call per polygon: overlapping shadows stay filled
            cv2.fillPoly(mask, [np.rint(uv[k, : count[k]] * (1 << _SUBPIXEL)).astype(np.int32)], 1,
                         lineType=cv2.LINE_8, shift=_SUBPIXEL)
        if mask.any():
            cv2.copyTo(cv2.convertScaleAbs(img, alpha=SHADOW), mask, img)

    # ------------------------------------------------------------------ objects
    def render(self, layout: SceneLayout, assets: SceneAssets, lit_ground: np.ndarray, cam2global: np.ndarray,
               plane: np.ndarray, parts: Parts, part_ids: np.ndarray, boxes: np.ndarray, n_actors: int) -> Rendered:
        """Render the camera at ``cam2global`` (4, 4). ``parts`` / ``part_ids`` come from
        :meth:`SceneAssets.place`; ``boxes`` (N', 7) are the GLOBAL GT boxes of the same actors
        (for shadows); ``plane`` (a, b, c) is the ground plane ``z = a x + b y + c``."""
        spec = self.spec
        g2c = invert_pose(cam2global)
        centre = cam2global[:3, 3]
        img = self._background(layout, g2c, centre, plane, lit_ground)
        self._shadows(img, boxes, layout.sun, plane, g2c)
        zbuf = np.zeros((spec.height, spec.width), dtype=np.float32)  # inverse depth, 0 = background
        ids = np.full((spec.height, spec.width), -1, dtype=np.int32)
        silhouette = np.zeros(n_actors, dtype=np.int64)
        faces = self._visible_faces(parts, centre, g2c)
        if faces is not None:
            self._draw_faces(layout, assets, img, zbuf, ids, silhouette, parts, part_ids, faces, g2c)
        visible = np.bincount(ids[ids >= 0], minlength=n_actors)
        img = cv2.GaussianBlur(img, (3, 3), 0.6)
        img = cv2.subtract(cv2.add(img, self.noise_pos), self.noise_neg)
        return Rendered(img, ids, visible, silhouette)

    def _visible_faces(self, parts: Parts, centre: np.ndarray, g2c: np.ndarray) -> dict | None:
        """Camera-facing faces of all parts that land in the image, grouped by actor, nearest first."""
        m = len(parts.yaw)
        if m == 0:
            return None
        c, s = np.cos(parts.yaw), np.sin(parts.yaw)
        R = np.zeros((m, 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        tl, tr, bl = (parts.centre[:, None] + np.einsum("mij,mfj->mfi", R, signs[None] * parts.half[:, None])
                      for signs in (_FACE_TL, _FACE_TR, _FACE_BL))  # (M, 6, 3) each
        normal = np.einsum("mij,fj->mfi", R, _FACE_N)
        sel_m, sel_f = np.nonzero(np.einsum("mfi,mfi->mf", tl - centre, normal) < -1e-9)
        if sel_m.size == 0:
            return None
        tl, tr, bl, normal = tl[sel_m, sel_f], tr[sel_m, sel_f], bl[sel_m, sel_f], normal[sel_m, sel_f]
        quad = np.stack([tl, tr, tr + bl - tl, bl], axis=1)
        _, count, uv = self._project_polygons(quad, np.full(len(sel_m), 4), g2c)
        slot = np.arange(uv.shape[1])[None, :, None] < count[:, None, None]
        lo = np.floor(np.where(slot, uv, np.inf).min(axis=1))
        hi = np.ceil(np.where(slot, uv, -np.inf).max(axis=1)) + 1
        size = np.array([self.spec.width, self.spec.height])
        lo, hi = np.maximum(lo, 0), np.minimum(hi, size)
        keep = (count >= 3) & np.all(hi > lo, axis=1)
        if not keep.any():
            return None
        owner = parts.owner[sel_m]
        depth = (parts.centre[sel_m] - centre) @ g2c[2, :3]
        actor_depth = np.full(owner.max() + 1, np.inf)
        np.minimum.at(actor_depth, owner[keep], depth[keep])
        order = np.flatnonzero(keep)
        order = order[np.lexsort((depth[order], owner[order], actor_depth[owner[order]]))]
        return {"m": sel_m[order], "tl": tl[order], "tr": tr[order], "bl": bl[order], "normal": normal[order],
                "face": sel_f[order], "count": count[order], "uv": uv[order], "lo": lo[order].astype(int),
                "hi": hi[order].astype(int), "owner": owner[order]}

    def _draw_faces(self, layout, assets, img, zbuf, ids, silhouette, parts, part_ids, faces, g2c) -> None:
        """Rasterise ``faces`` (from :meth:`_visible_faces`) into ``img`` / ``zbuf`` / ``ids`` in place and
        add each actor's silhouette (union of its faces, unoccluded) to ``silhouette``."""
        R_gc, t_gc = g2c[:3, :3], g2c[:3, 3]
        horizon = layout.sky[1]
        owner = faces["owner"]
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        for g, start in enumerate(starts):
            stop = starts[g + 1] if g + 1 < len(starts) else len(owner)
            a_lo, a_hi = faces["lo"][start:stop].min(axis=0), faces["hi"][start:stop].max(axis=0)
            union = np.zeros((a_hi[1] - a_lo[1], a_hi[0] - a_lo[0]), dtype=np.uint8)  # the actor's silhouette
            for k in range(start, stop):
                (x0, y0), (x1, y1) = faces["lo"][k], faces["hi"][k]
                mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
                pts = np.rint((faces["uv"][k, : faces["count"][k]] - (x0, y0)) * (1 << _SUBPIXEL)).astype(np.int32)
                cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=_SUBPIXEL)
                sub = union[y0 - a_lo[1]: y1 - a_lo[1], x0 - a_lo[0]: x1 - a_lo[0]]
                np.bitwise_or(sub, mask, out=sub)
                # inverse depth on the face plane: 1/z = (n . K^-1 [u, v, 1]) / (n . X_tl)
                n_c = R_gc @ faces["normal"][k]
                x_tl = R_gc @ faces["tl"][k] + t_gc
                coef = (self.K_inv.T @ n_c) / (n_c @ x_tl)
                inv_z = coef[0] * self.u[None, x0:x1] + (coef[1] * self.v[y0:y1, None] + coef[2])
                zr = zbuf[y0:y1, x0:x1]
                win = (inv_z > zr) & mask.view(bool)
                if not win.any():
                    continue
                name = _FACE_NAMES[faces["face"][k]]
                tex = assets.textures(int(part_ids[faces["m"][k]]))["side" if name == "mirror" else name]
                if name == "mirror":
                    tex = np.ascontiguousarray(tex[:, ::-1])
                th, tw = tex.shape[:2]
                e_u = R_gc @ (faces["tr"][k] - faces["tl"][k]) / tw
                e_v = R_gc @ (faces["bl"][k] - faces["tl"][k]) / th
                plane_to_cam = np.empty((3, 3))  # texel (i, j, 1) -> camera point
                plane_to_cam[:, 0], plane_to_cam[:, 1], plane_to_cam[:, 2] = e_u, e_v, x_tl + 0.5 * (e_u + e_v)
                Hf = self.K @ plane_to_cam
                Hf[0] -= x0 * Hf[2]  # into rectangle pixel coordinates
                Hf[1] -= y0 * Hf[2]
                fog = 1.0 - np.exp(-1.0 / max(float(inv_z[win].mean()), 1e-6) / FOG_DISTANCE)
                light = AMBIENT + DIFFUSE * max(0.0, float(faces["normal"][k] @ layout.sun))
                haze = np.empty_like(tex)
                haze[:] = np.asarray(horizon, dtype=np.uint8)
                shaded = cv2.addWeighted(tex, light * (1.0 - fog), haze, fog, 0.0)
                warped = cv2.warpPerspective(shaded, Hf, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_REPLICATE)
                np.copyto(zr, inv_z, where=win)
                np.copyto(ids[y0:y1, x0:x1], owner[k], where=win)
                cv2.copyTo(warped, win.view(np.uint8), img[y0:y1, x0:x1])
            silhouette[owner[start]] += int(np.count_nonzero(union))

    @staticmethod
    def lit_ground(layout: SceneLayout) -> np.ndarray:
        """The ground map under the scene's sun (Lambert on a horizontal surface plus ambient)."""
        light = AMBIENT + DIFFUSE * max(0.0, float(layout.sun[2]))
        return cv2.convertScaleAbs(layout.ground_map.rgb, alpha=light)

"""Synthetic RGB-D scenes of textured objects, rendered exactly (NumPy z-buffer).

Everything here is host-side NumPy: it produces test and demo data, not traced code. The
z-buffer is :func:`singref6d_jax.metrics.render.rasterize` (also used by the VSD metric).

A scene is one object mesh (a :class:`trimesh.Trimesh` in metres, centred at its bounding
box centre) seen by a pinhole camera ``K`` at pose ``T_m2c`` (object -> camera), in front
of a textured background plane perpendicular to the optical axis. The renderer returns

* ``rgb``: uint8 ``[H, W, 3]``;
* ``depth``: float32 ``[H, W]`` metres along the optical axis, exact (z-buffered, the
  perspective-correct depth of the visible triangle or of the background plane; ``0`` only
  where nothing was hit, which cannot happen with a background);
* ``mask``: bool ``[H, W]``, pixels where the object is the visible surface;
* ``K``: float32 ``[3, 3]``; ``T_m2c``: float32 ``[4, 4]``.

Pixel centres are at integer coordinates ``(u, v) = (column, row)`` (see
:mod:`singref6d_jax.geometry`), so back-projecting pixel ``(v, u)`` with its depth and
``inv(T_m2c)`` lands on the mesh surface up to float32 rounding.

Textures are real photographs shipped with scikit-image (``skimage.data``), attached to the
object surface by box (tri-planar) projection in object coordinates, so they move with the
object and are consistent across views. Shading is Lambertian with a fixed light in the
camera frame plus ambient, times a brightness ``gain``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
import trimesh

__all__ = [
    "OBJECT_KINDS",
    "TEXTURES",
    "make_object",
    "default_intrinsics",
    "look_at_pose",
    "render",
    "RenderedView",
    "ScenePair",
    "make_pair",
    "rotation_about",
]

OBJECT_KINDS = ("box", "cylinder", "mug")

# name -> skimage.data loader name. All of these ship inside the scikit-image wheel.
TEXTURES = {
    "astronaut": "astronaut",
    "chelsea": "chelsea",
    "coffee": "coffee",
    "rocket": "rocket",
    "ihc": "immunohistochemistry",
    "camera": "camera",
    "brick": "brick",
    "grass": "grass",
    "gravel": "gravel",
    "coins": "coins",
}
BACKGROUNDS = ("brick", "grass", "gravel", "coffee", "rocket", "camera", "coins", "plain")


@lru_cache(maxsize=None)
def _texture(name: str) -> np.ndarray:
    """float32 RGB texture in [0, 1], ``[h, w, 3]``."""
    if name not in TEXTURES:
        raise ValueError(f"texture: got {name!r}, expected one of {sorted(TEXTURES)}")
    from skimage import data as skdata

    img = getattr(skdata, TEXTURES[name])()
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    img = img[..., :3].astype(np.float32) / 255.0
    img.setflags(write=False)
    return img


def make_object(kind: str) -> trimesh.Trimesh:
    """A watertight-ish test object in metres, centred at its bounding-box centre.

    ``"box"``: 0.12 x 0.08 x 0.06 m cuboid; ``"cylinder"``: radius 0.04 m, height 0.10 m,
    48 segments; ``"mug"``: a cylinder body (r 0.04 m, h 0.09 m) with a torus handle.
    """
    if kind == "box":
        mesh = trimesh.creation.box(extents=(0.12, 0.08, 0.06))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=48)
    elif kind == "mug":
        body = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=48)
        handle = trimesh.creation.torus(major_radius=0.025, minor_radius=0.007,
                                        major_sections=32, minor_sections=12)
        # torus lies in the XY plane; stand it up in XZ and move it to the +X side.
        handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        handle.apply_translation([0.052, 0.0, 0.0])
        mesh = trimesh.util.concatenate([body, handle])
    else:
        raise ValueError(f"kind: got {kind!r}, expected one of {OBJECT_KINDS}")
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def default_intrinsics(hw: tuple[int, int], fov_x_deg: float = 56.0) -> np.ndarray:
    """Pinhole K (float32) for image size ``hw = (H, W)``, principal point at the centre."""
    H, W = _check_hw(hw)
    f = 0.5 * W / np.tan(np.deg2rad(fov_x_deg) / 2)
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], np.float32)


def rotation_about(axis: str | np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation (float64) about ``"x"``, ``"y"``, ``"z"`` or a given 3-vector."""
    if isinstance(axis, str):
        if axis not in ("x", "y", "z"):
            raise ValueError(f"axis: got {axis!r}, expected 'x', 'y', 'z' or a 3-vector")
        axis = np.eye(3)["xyz".index(axis)]
    return trimesh.transformations.rotation_matrix(angle_rad, np.asarray(axis, float))[:3, :3]


def look_at_pose(distance: float, azimuth_deg: float = 30.0, elevation_deg: float = 25.0,
                 roll_deg: float = 0.0) -> np.ndarray:
    """Object->camera pose of a camera on a sphere of radius ``distance`` (m) looking at
    the object origin; the object's +Z is 'up'. Returns float32 ``[4, 4]``."""
    if not np.isfinite(distance) or distance <= 0:
        raise ValueError(f"distance: got {distance!r}, expected a positive number of metres")
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    eye = distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    fwd = -eye / np.linalg.norm(eye)                  # camera +Z in object coordinates
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-8:                  # looking straight down/up
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)                       # camera +Y points down in the image
    R_c2m = np.stack([right, down, fwd], axis=1)
    R_m2c = rotation_about("z", np.deg2rad(roll_deg)) @ R_c2m.T
    T = np.eye(4)
    T[:3, :3] = R_m2c
    T[:3, 3] = -R_m2c @ eye
    return T.astype(np.float32)


def _check_hw(hw) -> tuple[int, int]:
    try:
        H, W = (int(hw[0]), int(hw[1]))
    except Exception:
        raise ValueError(f"hw: got {hw!r}, expected (H, W) with two positive ints") from None
    if H < 8 or W < 8 or H != hw[0] or W != hw[1]:
        raise ValueError(f"hw: got {tuple(hw)}, expected (H, W) positive ints >= 8")
    return H, W


def _sample(tex: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Bilinear, wrapped sampling of ``tex`` at normalised coords (s, t) (any real)."""
    h, w = tex.shape[:2]
    mapx = (np.mod(s, 1.0) * (w - 1)).astype(np.float32)
    mapy = (np.mod(t, 1.0) * (h - 1)).astype(np.float32)
    return cv2.remap(tex, mapx, mapy, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


@dataclass
class RenderedView:
    """One rendered view (see the module docstring for units and frames)."""
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_m2c: np.ndarray
    meta: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"rgb": self.rgb, "depth": self.depth, "mask": self.mask, "K": self.K,
                "T_m2c": self.T_m2c}


def render(mesh: trimesh.Trimesh, T_m2c: np.ndarray, K: np.ndarray, hw: tuple[int, int], *,
           texture: str = "astronaut", background: str = "brick", gain: float = 1.0,
           background_depth: float | None = None, texture_scale: float = 0.16,
           noise_std: float = 0.0, seed: int = 0) -> RenderedView:
    """Render ``mesh`` at ``T_m2c`` (object -> camera) with intrinsics ``K``.

    Args:
      mesh: object mesh in metres (object frame).
      T_m2c: ``[4, 4]`` pose. K: ``[3, 3]``. hw: ``(H, W)``.
      texture: object texture name (``TEXTURES``).
      background: background texture name (``BACKGROUNDS``; ``"plain"`` = uniform grey).
      gain: brightness multiplier (> 0); the paper's low-light cases are ``gain < 1``.
      background_depth: depth (m) of the fronto-parallel background plane; default 0.25 m
        behind the object's farthest point.
      texture_scale: metres of object surface covered by one texture tile.
      noise_std: std of additive Gaussian pixel noise (in [0, 255] units), seeded by ``seed``.
      seed: controls the background texture offset and the pixel noise (deterministic).
    """
    H, W = _check_hw(hw)
    T = np.asarray(T_m2c, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_m2c: got shape {T.shape}, expected a finite [4, 4] pose")
    from singref6d_jax.geometry import check_intrinsics

    Kf = check_intrinsics(K, "K").astype(np.float64)
    if Kf.shape != (3, 3):
        raise ValueError(f"K: got shape {Kf.shape}, expected [3, 3]")
    if not (gain > 0):
        raise ValueError(f"gain: got {gain!r}, expected a positive brightness multiplier")
    if background not in BACKGROUNDS:
        raise ValueError(f"background: got {background!r}, expected one of {BACKGROUNDS}")
    rng = np.random.default_rng(seed)

    from singref6d_jax.metrics.render import rasterize

    verts_cam = np.asarray(mesh.vertices, np.float64) @ T[:3, :3].T + T[:3, 3]
    depth_obj, fid = rasterize(mesh, T, Kf, (H, W))
    mask = fid >= 0

    if background_depth is None:
        background_depth = float(verts_cam[:, 2].max()) + 0.25
    if background_depth <= 0:
        raise ValueError(f"background_depth: got {background_depth}, expected > 0 metres")
    mask &= depth_obj < background_depth
    depth = np.where(mask, depth_obj, background_depth)

    vv, uu = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64),
                         indexing="ij")
    Kinv = np.linalg.inv(Kf)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ Kinv.T          # z = 1 rays
    pts_cam = rays * depth[..., None]

    # --- background: plane texture in camera-plane coordinates (metres) ---
    if background == "plain":
        bg = np.full((H, W, 3), 0.55, np.float32)
    else:
        btex = _texture(background)
        off = rng.uniform(0, 1, size=2)
        span = 0.5  # metres per background tile
        bg = _sample(btex, pts_cam[..., 0] / span + off[0], pts_cam[..., 1] / span + off[1])
    rgb = bg * 0.8

    # --- object: tri-planar texture in object coordinates + Lambertian shading ---
    if mask.any():
        tex = _texture(texture)
        pts_obj = (pts_cam - T[:3, 3]) @ T[:3, :3]                    # R^T (p - t)
        n_obj = np.asarray(mesh.face_normals, np.float64)[np.where(mask, fid, 0)]
        ax = np.argmax(np.abs(n_obj), axis=-1)
        sgn = np.take_along_axis(n_obj, ax[..., None], -1)[..., 0] > 0
        # the two in-plane coordinates of the dominant axis, with a per-face-class offset
        a1 = np.where(ax == 0, pts_obj[..., 1], pts_obj[..., 0])
        a2 = np.where(ax == 2, pts_obj[..., 1], pts_obj[..., 2])
        offs = (ax * 2 + sgn) * 0.173
        s = a1 / texture_scale + offs
        t = a2 / texture_scale + 0.61 * offs
        col = _sample(tex, s, t)
        n_cam = n_obj @ T[:3, :3].T
        light = np.array([-0.35, -0.45, -1.0])
        light /= np.linalg.norm(light)
        lam = np.clip(n_cam @ light, 0.0, 1.0)
        shade = (0.45 + 0.55 * lam)[..., None]
        rgb = np.where(mask[..., None], col * shade, rgb)

    img = rgb * 255.0 * gain
    if noise_std > 0:
        img = img + rng.normal(0, noise_std, img.shape)
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return RenderedView(rgb=img, depth=depth.astype(np.float32), mask=mask,
                        K=Kf.astype(np.float32), T_m2c=T.astype(np.float32),
                        meta={"texture": texture, "background": background, "gain": gain,
                              "background_depth": background_depth})


@dataclass
class ScenePair:
    """A (query, reference) pair of views of one object.

    ``T_q2r`` maps query-camera points to reference-camera points (the paper's
    ``T_q->r``), so ``T_query = inv(T_q2r) @ T_ref``.
    """
    query: RenderedView
    ref: RenderedView
    T_q2r: np.ndarray
    mesh: trimesh.Trimesh
    meta: dict = field(default_factory=dict)


def make_pair(kind: str = "box", *, axis: str = "z", angle_deg: float = 30.0,
              hw: tuple[int, int] = (480, 640), distance: float = 0.45,
              azimuth_deg: float = 35.0, elevation_deg: float = 30.0,
              texture: str = "astronaut", query_background: str = "grass",
              ref_background: str = "brick", query_gain: float = 1.0, ref_gain: float = 1.0,
              noise_std: float = 1.0, seed: int = 0) -> ScenePair:
    """Two views of the same object with different backgrounds and a chosen relative
    rotation, as in the paper's viewpoint-gap study.

    The reference camera looks at the object from (``azimuth_deg``, ``elevation_deg``) at
    ``distance`` metres. The query pose rotates the object by ``angle_deg`` about the
    reference *camera's* ``axis`` ("x": out-of-plane tilt, "z": in-plane roll about the
    optical axis), pivoting at the object centre:
    ``R_query = R_axis(angle) @ R_ref``, ``t_query = t_ref``.
    """
    if axis not in ("x", "y", "z"):
        raise ValueError(f"axis: got {axis!r}, expected 'x', 'y' or 'z'")
    if not np.isfinite(angle_deg):
        raise ValueError(f"angle_deg: got {angle_deg!r}, expected a finite angle in degrees")
    mesh = make_object(kind)
    K = default_intrinsics(hw)
    T_ref = look_at_pose(distance, azimuth_deg, elevation_deg).astype(np.float64)
    T_q = T_ref.copy()
    T_q[:3, :3] = rotation_about(axis, np.deg2rad(angle_deg)) @ T_ref[:3, :3]
    ref = render(mesh, T_ref, K, hw, texture=texture, background=ref_background, gain=ref_gain,
                 noise_std=noise_std, seed=2 * seed + 1)
    query = render(mesh, T_q, K, hw, texture=texture, background=query_background,
                   gain=query_gain, noise_std=noise_std, seed=2 * seed)
    T_q2r = T_ref @ np.linalg.inv(T_q)
    return ScenePair(query=query, ref=ref, T_q2r=T_q2r.astype(np.float32), mesh=mesh,
                     meta={"kind": kind, "axis": axis, "angle_deg": float(angle_deg),
                           "seed": seed})

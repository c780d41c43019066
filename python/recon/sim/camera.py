"""Pinhole RGB-D camera model: intrinsics, projection, back-projection, Kinect-like noise.

Camera frame: OpenCV convention (x right, y down, z forward along the optical axis). Pixel
``(u, v)`` = (column, row), with integer coordinates at pixel centres:
``u = fx * x / z + cx``, ``v = fy * y / z + cy``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from recon.spatial import backproject, transform_points
from recon.validation import as_points, invalid

__all__ = [
    "CameraIntrinsics",
    "add_kinect_noise",
    "depth_to_points",
    "look_at",
    "opengl_projection",
    "opengl_view",
    "pixels_to_points",
    "project_points",
    "transform_points",
    "valid_depth_mask",
]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels plus the depth clipping range in metres.

    Attributes
    ----------
    fx, fy, cx, cy : float, pixels
    width, height : int, pixels
    near, far : float, metres (depth outside ``[near, far]`` is invalid)
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float = 0.4
    far: float = 4.0

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "near", "far"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"fx and fy must be positive, got {self.fx}, {self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"width and height must be positive, got {self.width}x{self.height}")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")

    @classmethod
    def from_fov(
        cls,
        width: int = 640,
        height: int = 480,
        fov_x_deg: float = 58.0,
        fov_y_deg: float = 45.0,
        near: float = 0.4,
        far: float = 4.0,
    ) -> CameraIntrinsics:
        """Centred intrinsics from full fields of view in degrees (Kinect: 58 x 45)."""
        if not (0 < fov_x_deg < 180 and 0 < fov_y_deg < 180):
            raise ValueError(
                f"fields of view must be in (0, 180) degrees: {fov_x_deg}, {fov_y_deg}"
            )
        fx = width / 2.0 / np.tan(np.radians(fov_x_deg) / 2.0)
        fy = height / 2.0 / np.tan(np.radians(fov_y_deg) / 2.0)
        return cls(
            fx, fy, width / 2.0 - 0.5, height / 2.0 - 0.5, int(width), int(height), near, far
        )

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same field of view at another resolution."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            int(width),
            int(height),
            self.near,
            self.far,
        )

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def half_fov(self) -> tuple[float, float]:
        """Half fields of view (x, y) in radians (of the centred image)."""
        return (
            float(np.arctan((self.width / 2.0) / self.fx)),
            float(np.arctan((self.height / 2.0) / self.fy)),
        )


def valid_depth_mask(depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W) bool: finite depth within ``[near, far]`` (0 and inf mark missing returns)."""
    depth = np.asarray(depth)
    return np.isfinite(depth) & (depth >= intrinsics.near) & (depth <= intrinsics.far)


def depth_to_points(
    depth: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray | None = None
) -> np.ndarray:
    """Back-project a metric depth image to points in the camera frame.

    Parameters
    ----------
    depth : (H, W) float, metres along the optical axis (0 or inf = invalid)
    intrinsics : CameraIntrinsics
    mask : (H, W) bool or None
        Extra pixel selection (e.g. ``~frame.robot_mask``).

    Returns
    -------
    points_in_camera : (n, 3) float64, metres
        One point per valid selected pixel, in row-major pixel order
        (``np.nonzero(valid_depth_mask(depth) & mask)``).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise invalid("depth", f"must have shape ({intrinsics.height}, {intrinsics.width}), "
                      f"got {depth.shape}")
    valid = valid_depth_mask(depth, intrinsics)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise invalid("mask", f"must have shape {depth.shape}, got {mask.shape}")
        valid &= mask
    return backproject(depth, intrinsics, valid)


def pixels_to_points(
    pixels: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics
) -> np.ndarray:
    """Back-project pixels (n, 2) ``(u, v)`` with depths (n,) metres to camera points (n, 3)."""
    pixels = np.asarray(pixels, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels must have shape (n, 2), got {pixels.shape}")
    if depth.shape != (pixels.shape[0],):
        raise ValueError(f"depth must have shape ({pixels.shape[0]},), got {depth.shape}")
    x = (pixels[:, 0] - intrinsics.cx) * depth / intrinsics.fx
    y = (pixels[:, 1] - intrinsics.cy) * depth / intrinsics.fy
    return np.stack([x, y, depth], axis=1)


def project_points(
    points_in_camera: np.ndarray, intrinsics: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to pixels.

    Parameters
    ----------
    points_in_camera : (n, 3) float64, metres; z must be > 0

    Returns
    -------
    pixels : (n, 2) float64, ``(u, v)`` = (column, row)
    depth : (n,) float64, metres (z)
    """
    points = as_points(points_in_camera, "points_in_camera")
    z = points[:, 2]
    if np.any(z <= 0):
        raise ValueError("points_in_camera must lie in front of the camera (z > 0)")
    u = intrinsics.fx * points[:, 0] / z + intrinsics.cx
    v = intrinsics.fy * points[:, 1] / z + intrinsics.cy
    return np.stack([u, v], axis=1), z.copy()


def look_at(eye: np.ndarray, target: np.ndarray, up: npt.ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_camera`` (4, 4) of an OpenCV camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, y, z, eye
    return out


def opengl_view(world_from_camera: np.ndarray) -> list[float]:
    """PyBullet ``viewMatrix`` (column-major 16 floats) for an OpenCV ``world_from_camera``."""
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    view = gl_from_cv @ np.linalg.inv(np.asarray(world_from_camera, dtype=np.float64))
    return view.T.reshape(-1).tolist()


def opengl_projection(intrinsics: CameraIntrinsics) -> list[float]:
    """PyBullet ``projectionMatrix`` (column-major 16 floats) matching the intrinsics.

    PyBullet's renderers sample each pixel at its lower-left corner in OpenGL terms (column
    ``u`` at NDC ``x = 2 u / W - 1``, row ``v`` from the top at ``y = 1 - 2 (v + 1) / H``; measured
    with small spheres), so the matrix is shifted to make the sample of pixel ``(u, v)`` fall on
    the ray ``((u - cx) / fx, (v - cy) / fy, 1)`` of these intrinsics.
    """
    w, h = intrinsics.width, intrinsics.height
    n, f = intrinsics.near, intrinsics.far
    proj = np.zeros((4, 4))
    proj[0, 0] = 2.0 * intrinsics.fx / w
    proj[0, 2] = (w - 2.0 * intrinsics.cx) / w
    proj[1, 1] = 2.0 * intrinsics.fy / h
    proj[1, 2] = -(h - 2.0 * intrinsics.cy - 2.0) / h
    proj[2, 2] = -(f + n) / (f - n)
    proj[2, 3] = -2.0 * f * n / (f - n)
    proj[3, 2] = -1.0
    return proj.T.reshape(-1).tolist()


def depth_buffer_to_metres(buffer: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Convert an OpenGL depth buffer in [0, 1] to metric z; the far plane maps to inf."""
    n, f = intrinsics.near, intrinsics.far
    buffer = np.asarray(buffer, dtype=np.float64)
    with np.errstate(divide="ignore"):
        depth = f * n / (f - (f - n) * buffer)
    depth[buffer >= 1.0 - 1e-7] = np.inf
    return depth


def add_kinect_noise(
    depth: np.ndarray,
    rng: np.random.Generator,
    axial: bool = True,
    quantise: bool = True,
    disparity_step: float = 1.0 / (580.0 * 0.075 * 8.0),
) -> np.ndarray:
    """Kinect-like depth noise.

    Axial Gaussian noise with ``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2`` metres (Nguyen et al.,
    3DIMPVT 2012), then quantisation of inverse depth in steps of ``disparity_step`` (1/m;
    default: 1/8 pixel disparity for a 580 px focal length and 7.5 cm baseline, i.e. a depth
    step of ~2.9 mm at 1 m growing as z^2). Invalid pixels (0/inf) stay invalid.

    Parameters
    ----------
    depth : (H, W) float, metres
    rng : numpy.random.Generator
    """
    depth = np.array(depth, dtype=np.float64)
    ok = np.isfinite(depth) & (depth > 0)
    z = depth[ok]
    if axial:
        z = z + rng.normal(size=z.shape) * (0.0012 + 0.0019 * (z - 0.4) ** 2)
        z = np.maximum(z, 1e-3)
    if quantise:
        z = 1.0 / (disparity_step * np.maximum(np.round(1.0 / (disparity_step * z)), 1.0))
    depth[ok] = z
    return depth

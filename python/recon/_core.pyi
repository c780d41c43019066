"""Type stubs for the compiled extension ``recon._core`` (thin bindings over the Rust cores)."""

__version__: str

# --- raycast ---
# Bindings of crates/raycast (src/raycast.rs). Public API: recon.raycast, which validates inputs.
from typing import Any

import numpy as np
from numpy.typing import NDArray

class RayMesh:
    def __init__(self, vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> None: ...
    def cast(
        self,
        origins: NDArray[np.float64],
        directions: NDArray[np.float64],
        min_distance: float,
        max_distance: float,
    ) -> tuple[
        NDArray[np.float64],
        NDArray[np.int64],
        NDArray[np.float64],
        NDArray[np.float64],
        NDArray[np.float64],
    ]: ...
    def occluded(
        self,
        origins: NDArray[np.float64],
        directions: NDArray[np.float64],
        min_distance: float,
        max_distance: float,
    ) -> NDArray[np.bool_]: ...
    @property
    def n_degenerate(self) -> int: ...
    @property
    def n_bvh_nodes(self) -> int: ...
    @property
    def bounds(self) -> tuple[list[float], list[float]]: ...

class RayCamera:
    @staticmethod
    def pinhole(
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        stride: int,
        near: float,
        far: float,
    ) -> RayCamera: ...
    @staticmethod
    def angular(
        horizontal_angles: list[float], vertical_angles: list[float], near: float, far: float
    ) -> RayCamera: ...
    @property
    def rows(self) -> int: ...
    @property
    def cols(self) -> int: ...
    def directions(self) -> NDArray[np.float64]: ...

def ray_render(
    camera: RayCamera,
    meshes: list[RayMesh],
    camera_from_mesh: NDArray[np.float64],
    footprint: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]: ...
def ray_visible(
    mesh: RayMesh,
    camera: RayCamera,
    camera_from_object: NDArray[np.float64],
    n_trajectories: int,
    occluder_meshes: list[RayMesh],
    occluder_poses: list[NDArray[np.float64]],
    points: NDArray[np.float64] | None,
    footprint: bool,
    keep_points: bool,
) -> dict[str, Any]: ...

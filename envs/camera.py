"""Cameras: RGB, depth in metres and a segmentation mask of body ids from PyBullet's renderer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as p


@dataclass(frozen=True)
class CameraFrame:
    """One rendered frame.

    Attributes:
        rgb: (H, W, 3) uint8.
        depth_m: (H, W) float32, distance along the optical axis in metres (``far_m`` where empty).
        segmentation: (H, W) int32 body id per pixel, -1 for background.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    segmentation: np.ndarray


@dataclass(frozen=True)
class Lighting:
    """TinyRenderer light: direction (world, towards the light), colour and shading coefficients."""

    direction: tuple[float, float, float] = (0.5, 0.3, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05
    shadow: bool = False


@dataclass(frozen=True)
class Camera:
    """A pinhole camera orbiting ``target_m`` (PyBullet's yaw/pitch/distance convention, degrees)."""

    target_m: tuple[float, float, float]
    distance_m: float
    yaw_deg: float
    pitch_deg: float
    width: int = 640
    height: int = 480
    fov_deg: float = 45.0
    near_m: float = 0.05
    far_m: float = 4.0
    view_matrix: tuple[float, ...] = field(init=False, repr=False, compare=False)
    projection_matrix: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        view = p.computeViewMatrixFromYawPitchRoll(
            list(self.target_m), self.distance_m, self.yaw_deg, self.pitch_deg, 0.0, 2
        )
        projection = p.computeProjectionMatrixFOV(
            self.fov_deg, self.width / self.height, self.near_m, self.far_m
        )
        object.__setattr__(self, "view_matrix", tuple(view))
        object.__setattr__(self, "projection_matrix", tuple(projection))

    def _matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """View and projection as 4x4 arrays acting on column vectors (PyBullet stores them column-major)."""
        return (np.array(self.view_matrix).reshape(4, 4, order="F"),
                np.array(self.projection_matrix).reshape(4, 4, order="F"))

    @property
    def size_px(self) -> tuple[int, int]:
        """The image's (width, height) in pixels."""
        return self.width, self.height

    @property
    def eye_m(self) -> np.ndarray:
        """The camera's position in the world (m)."""
        view, _ = self._matrices()
        return -view[:3, :3].T @ view[:3, 3]

    def project(self, point_m: np.ndarray) -> np.ndarray:
        """Pixel (u, v) of a world point; u to the right, v down, (0, 0) the top-left pixel's corner."""
        view, projection = self._matrices()
        clip = projection @ view @ np.append(np.asarray(point_m, dtype=float), 1.0)
        ndc = clip[:3] / clip[3]
        return np.array([(ndc[0] + 1) * self.width / 2, (1 - ndc[1]) * self.height / 2])

    def pixel_ray(self, u: float, v: float) -> np.ndarray:
        """Unit direction (world) of the ray from :attr:`eye_m` through pixel position (u, v)."""
        view, projection = self._matrices()
        ndc = np.array([2 * u / self.width - 1, 1 - 2 * v / self.height, 1.0, 1.0])
        camera_point = np.linalg.solve(projection, ndc)
        world_point = np.linalg.solve(view, camera_point / camera_point[3])[:3]
        direction = world_point - self.eye_m
        return direction / np.linalg.norm(direction)

    def back_project(self, u: np.ndarray, v: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` (m) at pixel positions (u, v) whose depth along the optical axis is
        ``depth_m`` (as :attr:`CameraFrame.depth_m`); arrays of one shape, or scalars."""
        view, projection = self._matrices()
        depth = np.asarray(depth_m, dtype=float)
        x_ndc = 2 * np.asarray(u, dtype=float) / self.width - 1
        y_ndc = 1 - 2 * np.asarray(v, dtype=float) / self.height
        # OpenGL: the camera looks down its -z axis and x_ndc = P[0, 0] * x / -z.
        camera_points = np.stack([x_ndc * depth / projection[0, 0], y_ndc * depth / projection[1, 1], -depth], -1)
        return (camera_points - view[:3, 3]) @ view[:3, :3]

    def back_project_to_plane(self, u: float, v: float, plane_z_m: float) -> np.ndarray:
        """Where the ray through pixel (u, v) meets the horizontal plane ``z = plane_z_m`` (world, m)."""
        direction = self.pixel_ray(u, v)
        if abs(direction[2]) < 1e-9:
            raise ValueError(f"pixel ({u}, {v}) looks parallel to the plane z = {plane_z_m}")
        eye = self.eye_m
        return eye + direction * ((plane_z_m - eye[2]) / direction[2])

    def resized(self, width: int, height: int) -> Camera:
        """The same pose at another resolution."""
        return Camera(self.target_m, self.distance_m, self.yaw_deg, self.pitch_deg, width, height,
                      self.fov_deg, self.near_m, self.far_m)

    def render(self, client_id: int, lighting: Lighting | None = None, link_segmentation: bool = False) -> CameraFrame:
        """Render with the TinyRenderer (CPU, works headless); PyBullet's default light if ``lighting`` is None.

        With ``link_segmentation`` the mask holds ``body_id + ((link_index + 1) << 24)`` per pixel
        (PyBullet's encoding; base links have link index -1), so single links of a body can be told apart.
        """
        light = {} if lighting is None else {
            "lightDirection": list(lighting.direction), "lightColor": list(lighting.color),
            "lightAmbientCoeff": lighting.ambient, "lightDiffuseCoeff": lighting.diffuse,
            "lightSpecularCoeff": lighting.specular, "shadow": int(lighting.shadow),
        }
        _, _, rgba, depth_buffer, segmentation = p.getCameraImage(
            self.width, self.height, self.view_matrix, self.projection_matrix,
            renderer=p.ER_TINY_RENDERER, physicsClientId=client_id,
            flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if link_segmentation else 0, **light,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[..., :3]
        depth_buffer = np.asarray(depth_buffer, dtype=np.float64).reshape(self.height, self.width)
        near, far = self.near_m, self.far_m
        depth_m = (far * near / (far - (far - near) * depth_buffer)).astype(np.float32)
        seg = np.asarray(segmentation, dtype=np.int32).reshape(self.height, self.width)
        return CameraFrame(rgb=np.ascontiguousarray(rgb), depth_m=depth_m, segmentation=seg)


#: Looks down on the tray from above the robot's side: the detector's view (seed: 640x480, FOV 45).
DETECTOR_CAMERA = Camera(target_m=(0.64, 0.075, -0.19), distance_m=0.9, yaw_deg=90.0, pitch_deg=-65.0)
#: Sees the whole arm from 45 degrees above the table, for SA-Net.
OBSERVER_CAMERA = Camera(target_m=(0.3, 0.0, 0.0), distance_m=1.9, yaw_deg=45.0, pitch_deg=-45.0)

"""What the labelling page draws and picks, in numpy: point colours, the camera poses that
frame a voxel (free, top, side), its neighbourhood box, and the points under a click (brush)
or inside a dragged rectangle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib import colormaps

from pcal.select.labelling import UNLABELLED

#: Points of the current voxel that no one has labelled yet.
UNLABELLED_RGB = (255, 255, 255)
#: Points labelled "ignored" (id 0).
IGNORED_RGB = (128, 128, 128)
#: Points selected (by brush or rectangle) for the next class key.
SELECTED_RGB = (0, 255, 255)
#: Points of the other open voxels of the scan.
OPEN_RGB = (255, 140, 0)
#: Box colours: the current voxel, open voxels, saved voxels.
CURRENT_BOX_RGB = (255, 40, 40)
SAVED_BOX_RGB = (40, 200, 90)
#: The neighbourhood box of the focus view.
BOX_RGB = (150, 150, 150)
#: The scan's own points are drawn this much darker, so that the queried voxels stand out.
SCAN_DIMMING = 0.6
#: The scene's background (viser's dark theme), which every class colour must read against.
BACKGROUND_RGB = (20, 20, 20)
#: The least contrast (WCAG's ratio) of a class colour against the background.
MIN_CONTRAST = 3.0
#: How far the camera stands from the voxel it frames, in sides of the neighbourhood box
#: (behind the voxel as seen from the sensor, and above it): outside the box, taking it in.
CAMERA_BACK, CAMERA_UP = 0.8, 0.6


def class_rgb(labels: np.ndarray, colors: list[list[int]]) -> np.ndarray:
    """(N, 3) uint8 colours of unified ids 1..C (``colors[id - 1]``), :data:`UNLABELLED_RGB`
    for :data:`UNLABELLED` and grey for 0 (ignored)."""
    table = np.array([IGNORED_RGB, *colors, UNLABELLED_RGB], np.uint8)
    return table[np.where(labels == UNLABELLED, len(table) - 1, labels)]


def luminance(rgb) -> float:
    """WCAG's relative luminance of an sRGB colour (0..255 channels).

    >>> luminance((255, 255, 255)), luminance((0, 0, 0))
    (1.0, 0.0)
    """
    c = np.asarray(rgb, np.float64) / 255
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(linear @ [0.2126, 0.7152, 0.0722])


def contrast(a, b) -> float:
    """WCAG's contrast ratio of two colours, 1 (none) to 21 (black on white)."""
    high, low = sorted((luminance(a), luminance(b)), reverse=True)
    return (high + 0.05) / (low + 0.05)


def readable_rgb(rgb, background=BACKGROUND_RGB, minimum: float = MIN_CONTRAST
                 ) -> tuple[int, int, int]:
    """``rgb`` mixed with white in the least steps of 5% that give it ``minimum`` contrast
    against ``background`` (the hue kept; a colour that reads already, unchanged).

    >>> readable_rgb((75, 0, 75)), readable_rgb((255, 0, 0))
    ((138, 89, 138), (255, 0, 0))
    """
    base = np.asarray(rgb, np.float64)
    for step in range(21):
        mixed = tuple(int(v) for v in np.rint(base + step / 20 * (255 - base)))
        if contrast(mixed, background) >= minimum:
            return mixed
    return (255, 255, 255)


def intensity_rgb(intensity: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of intensities in [0, 1] (viridis, stretched to the scan's 1st to
    99th percentile so that a dim scan is not one colour)."""
    low, high = np.percentile(intensity, [1, 99]) if len(intensity) else (0.0, 1.0)
    scaled = np.clip((intensity - low) / max(high - low, 1e-6), 0, 1)
    return (colormaps["viridis"](scaled)[:, :3] * 255).astype(np.uint8)


def camera_pose(center: np.ndarray, size: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a camera framing a voxel at ``center`` in its neighbourhood box
    of side ``size``: behind it on the line from the sensor (at the origin) and above it, so
    the view is the sensor's, closer."""
    return center - CAMERA_BACK * size * _outward(center) + \
        np.array([0.0, 0.0, CAMERA_UP * size]), center


def _outward(center: np.ndarray) -> np.ndarray:
    """The horizontal unit vector from the sensor (the origin) towards ``center``."""
    outward = np.array([center[0], center[1], 0.0])
    norm = np.linalg.norm(outward)
    return outward / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])


def view_pose(center: np.ndarray, kind: str, size: float) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a ``kind`` view of a voxel at ``center`` whose neighbourhood
    box is ``size`` metres: ``free`` as :func:`camera_pose`; ``top`` from above (north up,
    a hair off vertical so the up direction stays defined); ``side`` level with it, across
    the sensor's line of sight, far enough back to take in the box."""
    if kind == "free":
        return camera_pose(center, size)
    distance = 1.2 * size
    if kind == "top":
        return center + np.array([0.0, -1e-3 * distance, distance]), center
    if kind == "side":
        outward = _outward(center)
        return center + distance * np.array([-outward[1], outward[0], 0.0]), center
    raise ValueError(f"no view {kind!r}")


def in_box(xyz: np.ndarray, center: np.ndarray, size: float,
           heights: tuple[float, float] = (-np.inf, np.inf)) -> np.ndarray:
    """(N,) bool: points inside the cube of side ``size`` about ``center`` whose height above
    the centre lies in ``heights`` (the box's height slice)."""
    offset = np.asarray(xyz, np.float64) - center
    return np.all(np.abs(offset) <= size / 2, axis=1) & (offset[:, 2] >= heights[0]) & \
        (offset[:, 2] <= heights[1])


def box_edges(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(12, 2, 3) float32: the edges of the axis-aligned box between two corners, as line
    segments (start, end).

    >>> box_edges(np.zeros(3), np.ones(3)).shape
    (12, 2, 3)
    """
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8)
             if np.abs(corners[a] - corners[b]).sum() == 1]
    unit = corners[np.array(pairs)]
    return (lower + unit * (np.asarray(upper) - lower)).astype(np.float32)


def flight_steps(count: int = 12) -> np.ndarray:
    """Fractions 0 < t <= 1 of a camera flight, eased in and out (smoothstep), ending at 1.

    >>> flight_steps(4).round(3).tolist()
    [0.156, 0.5, 0.844, 1.0]
    """
    t = np.arange(1, count + 1) / count
    return t * t * (3 - 2 * t)


@dataclass
class Camera:
    """A pinhole camera as the browser reports it: ``position``, orientation ``wxyz`` (camera
    to world, OpenCV axes: x right, y down, z forward), vertical ``fov`` (radians), ``aspect``
    (width / height)."""

    position: np.ndarray
    wxyz: np.ndarray
    fov: float
    aspect: float

    @classmethod
    def looking_at(cls, position, look_at, fov: float, aspect: float,
                   up=(0.0, 0.0, 1.0)) -> Camera:
        """The camera at ``position`` looking at ``look_at`` with world ``up`` at the top of
        its screen, as the browser places one.

        >>> top = Camera.looking_at((0, 0, 5), (0, 0, 0), 1.0, 1.0)
        >>> top.screen(np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))[0].round(3).tolist()
        [[0.5, 0.5], [0.5, 0.317]]
        """
        position = np.asarray(position, np.float64)
        forward = np.asarray(look_at, np.float64) - position
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:  # looking along `up`: any right will do
            right = np.cross(forward, (0.0, 1.0, 0.0))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return cls(position, wxyz_of(np.column_stack([right, down, forward])), fov, aspect)

    def rotation(self) -> np.ndarray:
        """(3, 3) camera-to-world rotation."""
        w, x, y, z = self.wxyz
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])

    def screen(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) screen positions (0..1, origin top left) of world points, and (N,) whether
        each lies in front of the camera."""
        local = (np.asarray(xyz, np.float64) - self.position) @ self.rotation()
        depth = local[:, 2]
        safe = np.where(depth > 1e-6, depth, 1.0)
        half_height = np.tan(self.fov / 2)
        u = 0.5 + local[:, 0] / safe / (2 * half_height * self.aspect)
        v = 0.5 + local[:, 1] / safe / (2 * half_height)
        return np.column_stack([u, v]), depth > 1e-6

    def ray(self, screen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(origin, direction) in the world of the ray through screen position ``screen``
        (0..1, origin top left): the inverse of :meth:`screen`."""
        half_height = np.tan(self.fov / 2)
        local = np.array([(screen[0] - 0.5) * 2 * half_height * self.aspect,
                          (screen[1] - 0.5) * 2 * half_height, 1.0])
        return np.asarray(self.position, np.float64), self.rotation() @ local


def wxyz_of(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of a (3, 3) rotation matrix."""
    m = rotation
    trace = np.trace(m)
    if trace > 0:
        s = 2 * np.sqrt(1 + trace)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))  # the largest diagonal term keeps the root away from 0
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        q = np.zeros(4)
        q[0], q[1 + i] = (m[k, j] - m[j, k]) / s, s / 4
        q[1 + j], q[1 + k] = (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
    return np.asarray(q, np.float64)


def in_rectangle(camera: Camera, xyz: np.ndarray, corner_a: tuple[float, float],
                 corner_b: tuple[float, float]) -> np.ndarray:
    """(N,) bool: points that project inside the screen rectangle between two corners."""
    screen, ahead = camera.screen(xyz)
    low, high = np.minimum(corner_a, corner_b), np.maximum(corner_a, corner_b)
    return ahead & np.all((screen >= low) & (screen <= high), axis=1)


def in_polygon(camera: Camera, xyz: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) bool: points that project inside the screen ``polygon`` ((M, 2), closed by its
    last edge; even-odd rule), a lasso."""
    screen, ahead = camera.screen(xyz)
    x, y = screen[:, 0], screen[:, 1]
    inside = np.zeros(len(xyz), bool)
    for (x0, y0), (x1, y1) in zip(polygon, np.roll(polygon, -1, axis=0)):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < at)
    return ahead & inside


def near_ray(xyz: np.ndarray, origin: np.ndarray, direction: np.ndarray,
             radius: float) -> np.ndarray:
    """(N,) bool: points ahead of the ray within ``radius`` metres of it (a brush stroke)."""
    direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    offset = np.asarray(xyz, np.float64) - origin
    along = offset @ direction
    across = np.linalg.norm(offset - along[:, None] * direction, axis=1)
    return (along > 0) & (across <= radius)

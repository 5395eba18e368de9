"""Hand crops: a depth map -> the 3D points inside a cube around a reference centre.

All coordinates are canonical camera mm (x right, y down, z forward) unless a name says ``_px``.

A crop keeps the depth pixels whose back-projected point lies inside the axis-aligned cube of
edge ``cube_mm`` centred on the reference centre *and* whose depth is inside the dataset's depth
range (``CorpusSpec.depth_range_mm``). It runs in two steps so that the cost does not grow with
the image: first the pixel box the cube projects to (a window of the image, cheap), then the
exact 3D test on the pixels of that window only.

Reference centres ("centre sources"; the pipeline records which one each frame used):

- ``"gt"``: :func:`center_from_joints`, the mean of the ground-truth joints (training);
- ``"file"``: a centre file, e.g. V2V-PoseNet's ``center_*_refined.txt``
  (:func:`handbench.preprocess.centers.read_centers`);
- ``"bbox"``: :func:`center_from_bbox`, a HANDS2017 test bounding box;
- ``"com"``: :func:`center_of_mass`, DeepPrior's depth centre of mass.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from handbench.core.camera import Intrinsics, depth_to_points, uvd_to_xyz

#: Depth types :func:`crop_pixels` takes (OpenCV's; others go through :func:`crop_cube`).
FAST_CROP_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))
#: Their largest values (a saturated reading, never kept).
_DTYPE_TOP = {dtype: int(np.iinfo(dtype).max) for dtype in FAST_CROP_DTYPES}

#: The centre sources, in the order of their integer codes in a prepared store.
CENTER_SOURCES: tuple[str, ...] = ("gt", "file", "bbox", "com")

#: DeepPrior's centre-of-mass depth limits (mm): depths within [max(10, min), min(1500, max)].
COM_DEPTH_LIMITS_MM = (10.0, 1500.0)


def center_from_joints(joints_mm: np.ndarray) -> np.ndarray:
    """Ground-truth reference centre: the mean of the joints.

    The plain mean of all joints of the corpus's layout (not a palm or MCP subset) is used so
    that the rule is the same for every layout; with a cube of 250-300 mm the whole hand lies
    inside the crop for any pose.

    Args:
        joints_mm: (J, 3) joints in camera mm.

    Returns:
        (3,) float64 centre in camera mm (NaN when a joint is NaN).
    """
    joints = np.asarray(joints_mm).reshape(-1, 3)
    # The ufunc directly: ndarray.mean's Python wrapper costs more than the sum of 21 joints.
    return np.add.reduce(joints, axis=0, dtype=np.float64) / len(joints)


def cube_pixel_box(
    center_mm: np.ndarray,
    cube_mm: float,
    cam: Intrinsics,
    depth_range_mm: tuple[float, float] | None = None,
) -> tuple[int, int, int, int]:
    """The pixel window that holds every pixel whose point can lie in the crop.

    The crop volume is the cube ``|x - c| <= cube_mm / 2`` (per axis) cut by the depth range. It
    is convex, so its image is the convex hull of its 8 projected corners; the window is that
    hull's bounding box, reduced to the integer pixel positions inside it and clipped to the
    image.

    Args:
        center_mm: (3,) cube centre, camera mm.
        cube_mm: cube edge in mm.
        cam: the camera (its ``width`` and ``height`` clip the window).
        depth_range_mm: (near, far) mm, or None.

    Returns:
        ``(u0, u1, v0, v1)`` half-open pixel bounds (columns ``u0 <= u < u1``, rows
        ``v0 <= v < v1``); ``u0 >= u1`` or ``v0 >= v1`` means the window is empty.
    """
    cx, cy, cz = (float(x) for x in np.asarray(center_mm, dtype=np.float64).reshape(3))
    h = cube_mm / 2.0
    near, far = cz - h, cz + h
    if depth_range_mm is not None:
        near, far = max(near, depth_range_mm[0]), min(far, depth_range_mm[1])
    near = max(near, 1.0)  # points at or behind the camera have no pixel
    if not (far >= near) or not math.isfinite(cx + cy + cz):
        return 0, 0, 0, 0
    # Plain floats: 8 corners are too few for numpy to pay off (this runs once per frame).
    us = [(x * cam.fx / z + cam.cx) for x in (cx - h, cx + h) for z in (near, far)]
    vs = [(y * cam.fy / z + cam.cy) for y in (cy - h, cy + h) for z in (near, far)]
    # Pixel u (an integer) can see the volume only if min(us) <= u <= max(us); the margin keeps
    # pixels exactly on a face despite rounding in the projection.
    eps = 1e-6
    u0 = max(0, math.ceil(min(us) - eps))
    u1 = min(cam.width, math.floor(max(us) + eps) + 1)
    v0 = max(0, math.ceil(min(vs) - eps))
    v1 = min(cam.height, math.floor(max(vs) + eps) + 1)
    return u0, u1, v0, v1


def crop_cube(
    depth_mm: np.ndarray,
    cam: Intrinsics,
    center_mm: np.ndarray,
    cube_mm: float,
    depth_range_mm: tuple[float, float],
) -> np.ndarray:
    """The hand points inside the cube around ``center_mm``.

    Args:
        depth_mm: (H, W) depth in mm (uint16 or float), 0 = no data.
        cam: the camera.
        center_mm: (3,) reference centre in camera mm.
        cube_mm: cube edge in mm.
        depth_range_mm: (near, far): only depths ``near <= d <= far`` are kept.

    Returns:
        (P, 3) float64 points in camera mm, in row-major pixel order of the window (P may be 0).
    """
    depth_mm = np.asarray(depth_mm)
    u0, u1, v0, v1 = cube_pixel_box(center_mm, cube_mm, cam, depth_range_mm)
    if u0 >= u1 or v0 >= v1:
        return np.zeros((0, 3))
    c = np.asarray(center_mm, dtype=np.float64).reshape(3)
    h = cube_mm / 2.0
    near = max(c[2] - h, depth_range_mm[0])
    far = min(c[2] + h, depth_range_mm[1])
    window = depth_mm[v0:v1, u0:u1]
    # The z test on the raw depths first: it is cheap and removes most of the window.
    in_z = (window >= near) & (window <= far) & (window > 0)
    sub_cam = _window_camera(cam, u0, u1, v0, v1)
    points = depth_to_points(window, sub_cam, mask=in_z)
    inside = (np.abs(points[:, 0] - c[0]) <= h) & (np.abs(points[:, 1] - c[1]) <= h)
    return points[inside]


class HandCrop:
    """The pixels of a crop, as coordinates in the image window (nothing back-projected yet).

    Built by :func:`crop_pixels`. The pipeline asks for the count, the centroid (computed from
    image moments, without building the points) and the back-projection of the sampled pixels
    only.

    Attributes:
        depth_mm: (H, W) the depth map (C-contiguous).
        u0, v0: the top-left pixel of the window the crop was searched in.
        uv: (P, 2) int32 ``(column, row)`` of the cropped pixels relative to ``(u0, v0)``, in
            row-major order.
        camera: the intrinsics.
    """

    __slots__ = ("_centroid", "camera", "depth_mm", "u0", "uv", "v0")

    def __init__(self, depth_mm, u0: int, v0: int, uv: np.ndarray, camera: Intrinsics, centroid):
        self.depth_mm, self.u0, self.v0, self.uv = depth_mm, u0, v0, uv
        self.camera, self._centroid = camera, centroid

    def __len__(self) -> int:
        return len(self.uv)

    def pixels(self, indices: np.ndarray | None = None):
        """``(u, v, d)`` of all cropped pixels, or of ``indices`` into them: int64, int64,
        float64 mm."""
        du, dv, d = self._gather(indices)
        u, v = np.add(du, self.u0, dtype=np.int64), np.add(dv, self.v0, dtype=np.int64)
        return u, v, d.astype(np.float64)

    def points(self, indices: np.ndarray | None = None) -> np.ndarray:
        """(P, 3) or (len(indices), 3) float64 points in camera mm.

        The back-projection of :func:`handbench.core.camera.uvd_to_xyz`,
        ``x = (u - cx) d / fx``, with ``(u - cx) / fx`` taken from a per-camera table.
        """
        du, dv, d = self._gather(indices)
        t = _slopes(self.camera)
        out = np.empty((len(d), 3))
        z = out[:, 2]
        z[:] = d
        np.multiply(np.take(t.k_u[self.u0 :], du), z, out=out[:, 0])
        np.multiply(np.take(t.k_v[self.v0 :], dv), z, out=out[:, 1])
        return out

    def _gather(self, indices):
        """Window column, row (int32) and depth (the map's type) of the pixels ``indices``."""
        # np.take on flat positions: half the time of fancy indexing (uv[i], depth[v, u]).
        uv = self.uv if indices is None else np.take(self.uv, indices, axis=0)
        du, dv = uv[:, 0], uv[:, 1]
        width = self.depth_mm.shape[1]
        flat = (dv + self.v0) * width + (du + self.u0)
        return du, dv, np.take(self.depth_mm.reshape(-1), flat)

    def centroid(self) -> np.ndarray:
        """(3,) float64 mean of all the points in camera mm (NaN for an empty crop)."""
        return self._centroid.copy()


@dataclasses.dataclass(frozen=True)
class _Slopes:
    """Per-camera tables for :func:`crop_pixels` (computed once per camera).

    ``k_u = (u - cx) / fx`` per column (a point's x is ``k_u d``) and ``k_v`` per row.

    The depth bounds: at column u a point's x is ``k d``, so ``|x - c| <= h`` is the interval
    ``d in [c/k - h/|k|, c/k + h/|k|]`` (its ends swap with the sign of k, which the absolute
    value takes care of); likewise per row with y. With the W columns then the H rows in one
    (W + H,) axis, ``basis`` is the (3, W + H) matrix ``[1/k on columns (0 on rows); 1/k on rows
    (0 on columns); 1/|k|]`` (0 where ``k = 0``), so that ``[[c_x, c_y, -h], [c_x, c_y, h]] @
    basis`` gives every lower and upper bound in one product. ``axis_u`` and ``axis_v`` are the
    positions of the principal column and row (k = 0, x = 0 at every depth; -1 if none).
    """

    k_u: np.ndarray
    k_v: np.ndarray
    basis: np.ndarray
    axis_u: int
    axis_v: int


@functools.lru_cache(maxsize=16)
def _slopes(cam: Intrinsics) -> _Slopes:
    k_u = (np.arange(cam.width) - cam.cx) / cam.fx
    k_v = (np.arange(cam.height) - cam.cy) / cam.fy
    k = np.concatenate([k_u, k_v])
    inv = np.zeros_like(k)
    np.divide(1.0, k, out=inv, where=k != 0)
    is_row = np.arange(len(k)) >= cam.width
    basis = np.stack([np.where(is_row, 0.0, inv), np.where(is_row, inv, 0.0), np.abs(inv)])
    zero_u, zero_v = np.flatnonzero(k_u == 0), np.flatnonzero(k_v == 0)
    for a in (k_u, k_v, basis):
        a.setflags(write=False)
    axis_u = int(zero_u[0]) if zero_u.size else -1
    axis_v = cam.width + int(zero_v[0]) if zero_v.size else -1
    return _Slopes(k_u, k_v, basis, axis_u, axis_v)


def crop_pixels(
    depth_mm: np.ndarray,
    cam: Intrinsics,
    center_mm: np.ndarray,
    cube_mm: float,
    depth_range_mm: tuple[float, float],
) -> HandCrop:
    """The pixels of :func:`crop_cube`'s points, found without back-projecting the window.

    The same two steps, made cheaper: the pixel window of the cube first; then the 3D test
    written as a depth interval per pixel. A pixel (u, v) holds a point in the cube exactly
    when its depth lies in the intersection of the depth range, the cube's z slab, the interval
    where ``|x(u, d) - c_x| <= h`` (one per column) and the one where ``|y(v, d) - c_y| <= h``
    (one per row). Depths are integers, so the bounds are rounded inwards and the whole test is
    two integer comparisons per pixel. :func:`crop_cube` is the readable reference (the same
    points, tested); the pipeline uses this one and back-projects only the sampled pixels.

    Args:
        depth_mm: (H, W) depth in mm (uint16, or uint8: :data:`FAST_CROP_DTYPES`), 0 = no
            data; its largest value (65535 for uint16, a saturated reading) is never kept.
        cam, center_mm, cube_mm, depth_range_mm: as for :func:`crop_cube`.

    Returns:
        A :class:`HandCrop` (P may be 0).
    """
    import cv2

    depth_mm = np.ascontiguousarray(depth_mm)
    if depth_mm.dtype not in FAST_CROP_DTYPES:
        raise TypeError(f"crop_pixels needs uint8 or uint16 depths (mm), got {depth_mm.dtype}")
    if depth_mm.shape != (cam.height, cam.width):
        raise ValueError(f"depth map {depth_mm.shape} does not match the camera's image size")
    u0, u1, v0, v1 = cube_pixel_box(center_mm, cube_mm, cam, depth_range_mm)
    cx, cy, cz = (float(x) for x in np.asarray(center_mm, dtype=np.float64).reshape(3))
    h = cube_mm / 2.0
    top = _DTYPE_TOP[depth_mm.dtype]
    # Integer depths: near <= d <= far  <=>  ceil(near) <= d <= floor(far).
    near = math.ceil(max(cz - h, depth_range_mm[0], 1.0))  # 1: depth 0 means no data
    far = math.floor(min(cz + h, depth_range_mm[1], top - 1))
    if u0 >= u1 or v0 >= v1 or near > far:
        return _empty_crop(depth_mm, cam)
    # The z test alone first (scalar bounds: one cheap pass over the window), then the full
    # test on the bounding rectangle of what passed it: every pixel of the crop passes the z
    # test, so none lies outside that rectangle, which on hand frames is a quarter of the
    # window (measured on synthetic frames: median 26%).
    in_z = cv2.inRange(depth_mm[v0:v1, u0:u1], near, far)
    x, y, w, hgt = cv2.boundingRect(in_z)
    if w == 0 or hgt == 0:
        return _empty_crop(depth_mm, cam)
    u0, u1, v0, v1 = u0 + x, u0 + x + w, v0 + y, v0 + y + hgt
    t = _slopes(cam)
    # Row 0 the lower, row 1 the upper depth bound of every column and row (see _Slopes),
    # clipped to [near, far]. d integer: lo <= d <= hi  <=>  ceil(lo) <= d <= floor(hi); the
    # upper bounds are >= 0 here, so the cast to the map's type truncates them to their floor.
    bounds = np.array([[cx, cy, -h], [cx, cy, h]]) @ t.basis
    np.maximum(bounds, [[near], [0.0]], out=bounds)
    np.minimum(bounds, [[top], [far]], out=bounds)
    np.ceil(bounds[0], out=bounds[0])
    lo, hi = bounds.astype(depth_mm.dtype)
    for axis, c in ((t.axis_u, cx), (t.axis_v, cy)):
        if axis >= 0:  # the principal column/row: x = 0 there at every depth
            inside = abs(c) <= h
            lo[axis] = near if inside else top
            hi[axis] = far if inside else 0
    width = cam.width
    lo_u, hi_u = lo[u0:u1], hi[u0:u1]
    lo_v, hi_v = lo[width + v0 : width + v1], hi[width + v0 : width + v1]
    window = depth_mm[v0:v1, u0:u1]
    # OpenCV's kernels, one pass each over the rectangle (NumPy's masks, flatnonzero and masked
    # sums took twice the time).
    mask = cv2.inRange(
        window, np.maximum(lo_v[:, None], lo_u[None, :]), np.minimum(hi_v[:, None], hi_u[None, :])
    )
    found = cv2.findNonZero(mask)  # (P, 1, 2) int32 (column, row) in row-major order, or None
    if found is None:
        return _empty_crop(depth_mm, cam)
    uv = found.reshape(-1, 2)
    centroid = _masked_centroid(window, mask, u0, v0, cam, len(uv))
    return HandCrop(depth_mm, u0, v0, uv, cam, centroid)


def _masked_centroid(window, mask, u0: int, v0: int, cam: Intrinsics, count: int) -> np.ndarray:
    """(3,) mean point (camera mm) of the ``count`` pixels of ``mask`` in ``window``.

    From the depth-weighted image moments (exact sums in float64): x = (u - cx) d / fx is linear
    in the column, so the sum of x is (m10 + (u0 - cx) m00) / fx with m00 = sum d and
    m10 = sum u d over the window's columns u; likewise y.
    """
    import cv2

    m = cv2.moments(cv2.bitwise_and(window, window, mask=mask))
    sums = [
        (m["m10"] + (u0 - cam.cx) * m["m00"]) / cam.fx,
        (m["m01"] + (v0 - cam.cy) * m["m00"]) / cam.fy,
        m["m00"],
    ]
    return np.array(sums) / count


def _empty_crop(depth_mm: np.ndarray, cam: Intrinsics) -> HandCrop:
    return HandCrop(depth_mm, 0, 0, np.empty((0, 2), np.int32), cam, np.full(3, np.nan))


def _window_camera(cam: Intrinsics, u0: int, u1: int, v0: int, v1: int) -> Intrinsics:
    """The camera of the image window ``[v0:v1, u0:u1]``: the principal point shifted."""
    return dataclasses.replace(cam, cx=cam.cx - u0, cy=cam.cy - v0, width=u1 - u0, height=v1 - v0)


def _clip_range(depth_range_mm: tuple[float, float]) -> tuple[float, float]:
    lo, hi = COM_DEPTH_LIMITS_MM
    return max(lo, float(depth_range_mm[0])), min(hi, float(depth_range_mm[1]))


def center_of_mass(
    depth_mm: np.ndarray, cam: Intrinsics, depth_range_mm: tuple[float, float]
) -> np.ndarray | None:
    """DeepPrior's reference centre: the centre of mass of the depths in range.

    DeepPrior (Oberweger et al.) keeps the depths within ``[max(10, min), min(1500, max)]`` and
    takes the mean pixel position and the mean depth of what is left, then back-projects. Its
    ``min``/``max`` are the image's, which for a depth map with holes (zeros) amounts to
    [10, 1500]; here they are the dataset's depth range, so the limits are
    ``[max(10, near), min(1500, far)]``. This assumes the hand is the closest object in range,
    as DeepPrior does.

    Args:
        depth_mm: (H, W) depth in mm, 0 = no data.
        cam: the camera.
        depth_range_mm: the dataset's (near, far) in mm.

    Returns:
        (3,) float64 centre in camera mm, or None when no depth is in range.
    """
    lo, hi = _clip_range(depth_range_mm)
    depth_mm = np.asarray(depth_mm)
    keep = (depth_mm >= lo) & (depth_mm <= hi)
    v, u = np.nonzero(keep)
    if u.size == 0:
        return None
    d = depth_mm[v, u].astype(np.float64)
    uvd = np.array([u.mean(), v.mean(), d.mean()])
    return uvd_to_xyz(uvd, cam)


#: Percentile of the in-range depths in a hand box taken as the hand's near surface.
BBOX_NEAR_PERCENTILE = 2.0
#: Depth slab behind that surface, as a fraction of the cube edge, whose pixels give the centre.
BBOX_SLAB_FRACTION = 0.75


def bbox_pixel_box(bbox_px, width: int, height: int) -> tuple[int, int, int, int]:
    """The pixels of a box ``(x, y, w, h)``: every pixel it touches, clipped to the image.

    Returns:
        ``(u0, u1, v0, v1)`` half-open bounds, as :func:`cube_pixel_box`'s.
    """
    x, y, w, h = (float(b) for b in bbox_px)
    u0, u1 = max(0, math.floor(x)), min(width, math.ceil(x + w))
    v0, v1 = max(0, math.floor(y)), min(height, math.ceil(y + h))
    return u0, u1, v0, v1


def center_from_bbox(
    depth_mm: np.ndarray,
    bbox_px: tuple[float, float, float, float],
    cam: Intrinsics,
    depth_range_mm: tuple[float, float],
    cube_mm: float,
) -> np.ndarray | None:
    """Reference centre from a 2D hand box (HANDS2017 test ``BoundingBox.txt``).

    The pixels inside the box with a depth in range are taken. The hand is the nearest surface in
    its box, but it may cover less than half of it (an open hand, a detector's margin), so the
    median depth can land on the background: the reference depth ``d_ref`` is instead a low
    percentile (:data:`BBOX_NEAR_PERCENTILE`, robust to a few noisy near pixels), and the centre
    is the 3D centre of mass of the pixels within ``[d_ref, d_ref + BBOX_SLAB_FRACTION *
    cube_mm]``. ``d_ref`` is a depth of the box (NumPy's ``"lower"`` percentile, not one
    interpolated between two pixels), so the slab always holds a pixel: an interpolated value
    can fall in the gap between a hand that covers few of the box's pixels and the wall behind
    it, leaving the slab empty (no centre) or on the wall. uint8 and uint16 maps take OpenCV
    kernels (:func:`_bbox_centre_integer`), others the NumPy code here (the same centre, tested).

    Args:
        depth_mm: (H, W) depth in mm, 0 = no data.
        bbox_px: ``(x, y, w, h)`` pixels, ``(x, y)`` the top-left corner, ``w`` along u,
            ``h`` along v.
        cam: the camera.
        depth_range_mm: (near, far) mm.
        cube_mm: the crop cube edge (mm); the depth slab is ``BBOX_SLAB_FRACTION`` of it.

    Returns:
        (3,) float64 centre in camera mm, or None when the box holds no depth in range.
    """
    depth_mm = np.asarray(depth_mm)
    height, width = depth_mm.shape
    u0, u1, v0, v1 = bbox_pixel_box(bbox_px, width, height)
    if u0 >= u1 or v0 >= v1:
        return None
    window = depth_mm[v0:v1, u0:u1]
    slab_mm = BBOX_SLAB_FRACTION * cube_mm
    if depth_mm.dtype in FAST_CROP_DTYPES:
        return _bbox_centre_integer(window, u0, v0, cam, depth_range_mm, slab_mm)
    near, far = depth_range_mm
    keep = (window >= near) & (window <= far) & (window > 0)
    if not keep.any():
        return None
    d_ref = float(np.percentile(window[keep], BBOX_NEAR_PERCENTILE, method="lower"))
    slab = window.astype(np.float64) - d_ref
    keep &= (slab >= 0.0) & (slab <= slab_mm)
    sub_cam = _window_camera(cam, u0, u1, v0, v1)
    return depth_to_points(window, sub_cam, mask=keep).mean(axis=0)


def _bbox_centre_integer(
    window: np.ndarray,
    u0: int,
    v0: int,
    cam: Intrinsics,
    depth_range_mm: tuple[float, float],
    slab_mm: float,
) -> np.ndarray | None:
    """:func:`center_from_bbox` for integer depths on OpenCV kernels (the same centre, tested).

    Integer depths make each depth test one ``inRange`` with integer bounds, the percentile one
    in-place partition, and the 3D centre of mass the depth-weighted image moments of the slab
    (as in :func:`crop_pixels`), with no float copy of the box and no back-projection.
    """
    import cv2

    top = _DTYPE_TOP[window.dtype]
    near, far = depth_range_mm
    lo, hi = max(math.ceil(near), 1), min(math.floor(far), top)  # 0 means no data
    if lo > hi:
        return None
    count = cv2.countNonZero(cv2.inRange(window, lo, hi))
    if count == 0:
        return None
    # np.percentile's "lower" method: the order statistic at floor((n - 1) q) of the n depths in
    # range. Subtracting lo in the map's unsigned type wraps the depths below lo (and 0, no
    # data) to above top - lo, and those above hi stay above hi - lo, so the depths in range
    # become the n smallest values, in the same order: no boolean gather of them is needed
    # (which cost twice the partition).
    k = math.floor((count - 1) * (BBOX_NEAR_PERCENTILE / 100.0))
    shifted = np.subtract(window, window.dtype.type(lo)).reshape(-1)
    shifted.partition(k)
    d_ref = int(shifted[k]) + lo
    # Integers: d - d_ref <= slab_mm  <=>  d <= d_ref + floor(slab_mm).
    s_lo, s_hi = d_ref, min(d_ref + math.floor(slab_mm), hi)
    mask = cv2.inRange(window, s_lo, s_hi)
    return _masked_centroid(window, mask, u0, v0, cam, cv2.countNonZero(mask))

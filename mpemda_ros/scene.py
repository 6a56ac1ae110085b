"""
Obstacle scene: poses (Eq. 2), exact vectorized distances (Eq. 3-6), meshes, clouds, YAML.

The distance d_obs of Section II.C is the minimum over all obstacles of the exact Euclidean
distance from a point to the obstacle's solid, 0 inside any of them.  Every obstacle lives in
its body frame {O_obsi}, posed in the world frame {O_XYZ} by Eq. 2::

    T = Trans(d_x, d_y, d_z) * Rot(Z, phi_z) * Rot(Y, phi_y) * Rot(X, phi_x)

A world point p is taken to the body frame by the inverse of Eq. 2, ``R^T (p - d)``.

Body frames (as in the paper, Fig. 2 and Table 1):

- :class:`Sphere`: origin at the centre.
- :class:`Cuboid`: origin at the centre, edges ``a, b, c`` along body x, y, z.
- :class:`Cylinder`: origin at the centre of the bottom face, axis +z, top at ``z = h``.
- :class:`Cone`: apex at the origin, axis +z, base disc of radius ``r`` at ``z = h``.
- :class:`IncompleteCylinder`: a cylinder cut by a plane parallel to its axis at distance
  ``a`` (the ``cut``) from it; the flat face lies at body ``x = -a`` and the part holding the
  axis (body ``x >= -a``) is kept.
- :class:`HalfSpace`: a wall; the free side is where the normal points.
- :class:`TriangleMesh`: a closed triangle mesh (exact point-triangle distance, inside test).
- :class:`PointCloud`: sensed points (KD-tree), optional voxel downsampling, inflation.

:meth:`Scene.distance` evaluates every primitive at once: the points of a chunk are taken
into all primitive body frames and onto all wall normals by ONE matrix product (homogeneous
coordinates, a ``(R, 4)`` matrix of stacked rotations), then each kind of primitive is
evaluated for all its instances by its element function of :mod:`mpemda_ros.kernels`,
as numpy on blocks of rows, or, once numba has loaded them, by their compiled loop
(:func:`mpemda_ros.kernels.chunk_distance`): the same bits either way.  There is no Python
loop over points, only over the few obstacle kinds and over chunks of rows.

All arrays are float64.  Points are ``(M, 3)`` arrays; distances are ``(M,)``.
"""

import dataclasses
import math
import os
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, TYPE_CHECKING
import warnings as _warnings

from mpemda_ros import kernels
import numpy as np
import yaml

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

__all__ = [
    'SceneError', 'Pose', 'Sphere', 'Cuboid', 'Cylinder', 'Cone', 'IncompleteCylinder',
    'HalfSpace', 'TriangleMesh', 'PointCloud', 'voxel_downsample',
    'Scene', 'load_scene', 'scene_from_dict',
    'scene_to_dict', 'load_mesh_file', 'load_cloud_file', 'OVERLAP_MARGIN',
]

#: Start or goal closer than this to an obstacle (or inside it) gives a scene warning.
OVERLAP_MARGIN = 1e-3

#: Rows of points evaluated together in :meth:`Scene.distance` (keeps the work in cache).
CHUNK_ROWS = 8192
#: The (R, 4) x (4, m) product of a chunk is kept below this many multiply-adds: OpenBLAS
#: runs larger products multi-threaded, which on a loaded machine stalls for up to ~10 ms a
#: call (measured: 9000 points 10.5 ms instead of 0.55).
BLAS_SERIAL_WORK = 240000

#: Broad phase of :meth:`Scene.distance`: a primitive is left out of a chunk of points when
#: its lower bound exceeds the upper bound of the nearest by more than this (rounding).
CULL_MARGIN = 1e-9
#: Row and parameter sets (one per set of kept primitives) cached per scene.
CULL_CACHE = 256
#: The broad phase runs for scenes of at least this many primitives: with fewer, its dozen
#: small array operations a chunk cost about what the kernels it saves do (ES3, callgrind
#: instructions with / without it: 5 primitives +5%, 10 +4%, 20 -1%, 50 -7%, 100 -13%;
#: 400 primitives 2.2x faster).
CULL_MIN_PRIMITIVES = 16

#: Bound on point x triangle pairs held in memory at once by :class:`TriangleMesh`.
MESH_PAIR_CHUNK = 1 << 18

#: Meshes with more triangles than this use the KD-tree prefilter for the distance.
MESH_TREE_MIN = 64


class SceneError(ValueError):
    """A scene is invalid; the message names the file, the obstacle and the field."""


def _as_points(points: Any) -> np.ndarray:
    """Return ``points`` as a float64 (M, 3) array or raise ValueError."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f'points must be an (M, 3) array, got shape {p.shape}')
    return p


def _readonly(a: np.ndarray) -> np.ndarray:
    """Return a read-only float64 copy of ``a``."""
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _finite_positive(value: Any, what: str) -> float:
    """Return ``value`` as a float that is finite and > 0, or raise ValueError."""
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f'{what} must be finite and > 0, got {value!r}')
    return v


# ---------------------------------------------------------------------------------------
# Poses (Eq. 2)
# ---------------------------------------------------------------------------------------

def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True, eq=False)
class Pose:
    """
    Rigid transform body -> world, ``p_world = R p_body + t``.

    Attributes
    ----------
    matrix : ndarray, shape (4, 4)
        Homogeneous body->world matrix (read-only); ``R = matrix[:3, :3]`` is a rotation.

    """

    matrix: np.ndarray

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f'pose matrix must be (4, 4), got shape {m.shape}')
        if not np.all(np.isfinite(m)):
            raise ValueError('pose matrix must be finite')
        r = m[:3, :3]
        if (not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) <= 0.0
                or not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0])):
            raise ValueError('pose matrix must be a rigid transform (rotation, det +1)')
        m.setflags(write=False)
        object.__setattr__(self, 'matrix', m)

    @property
    def rotation(self) -> np.ndarray:
        """Return the rotation R, shape (3, 3) (columns: body axes in world)."""
        return self.matrix[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """Return the translation t (the body origin in world), shape (3,)."""
        return self.matrix[:3, 3]

    @classmethod
    def identity(cls) -> 'Pose':
        """Return the identity pose."""
        return cls(np.eye(4))

    @classmethod
    def from_xyz_rpy(cls, xyz: Sequence[float], rpy: Sequence[float]) -> 'Pose':
        """
        Build the pose of Eq. 2, ``Trans(xyz) Rot(Z, rz) Rot(Y, ry) Rot(X, rx)``.

        Parameters
        ----------
        xyz : sequence of 3 float
            Translation (d_x, d_y, d_z).
        rpy : sequence of 3 float
            ``[phi_x, phi_y, phi_z]`` in radians.

        Returns
        -------
        Pose

        """
        t = np.asarray(xyz, dtype=np.float64)
        a = np.asarray(rpy, dtype=np.float64)
        if t.shape != (3,) or a.shape != (3,):
            raise ValueError('xyz and rpy must each have 3 elements')
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
            raise ValueError('xyz and rpy must be finite')
        m = np.eye(4)
        m[:3, :3] = _rot_z(a[2]) @ _rot_y(a[1]) @ _rot_x(a[0])
        m[:3, 3] = t
        return cls(m)

    @classmethod
    def from_xyz_quat(cls, xyz: Sequence[float], quat_xyzw: Sequence[float]) -> 'Pose':
        """
        Build a pose from a translation and a quaternion ``[x, y, z, w]`` (normalised).

        Raises
        ------
        ValueError
            For a zero or non-finite quaternion or a bad translation.

        """
        t = np.asarray(xyz, dtype=np.float64)
        q = np.asarray(quat_xyzw, dtype=np.float64)
        if t.shape != (3,) or q.shape != (4,):
            raise ValueError('xyz must have 3 and quat_xyzw 4 elements')
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise ValueError('xyz and quaternion must be finite')
        n = float(np.linalg.norm(q))
        if n < 1e-12:
            raise ValueError('quaternion must not be zero')
        x, y, z, w = q / n
        m = np.eye(4)
        m[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
        m[:3, 3] = t
        return cls(m)

    def to_rpy(self) -> np.ndarray:
        """Return ``[phi_x, phi_y, phi_z]`` such that Eq. 2 rebuilds the rotation, shape (3,)."""
        r = self.rotation
        ry = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
        if math.hypot(r[0, 0], r[1, 0]) < 1e-9:      # gimbal lock: fold phi_x into phi_z
            return np.array([0.0, ry, math.atan2(-r[0, 1], r[1, 1])])
        return np.array([math.atan2(r[2, 1], r[2, 2]), ry, math.atan2(r[1, 0], r[0, 0])])

    def to_body(self, points: np.ndarray) -> np.ndarray:
        """Take world points to the body frame (inverse of Eq. 2): (M, 3) -> (M, 3)."""
        p = _as_points(points)
        return (p - self.translation) @ self.rotation

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Take body points to the world frame (Eq. 2): (M, 3) -> (M, 3)."""
        p = _as_points(points)
        return p @ self.rotation.T + self.translation

    def compose(self, other: 'Pose') -> 'Pose':
        """Return ``self * other`` (apply ``other`` first, then ``self``)."""
        return Pose(self.matrix @ other.matrix)

    def inverse(self) -> 'Pose':
        """Return the inverse transform (world -> body)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[:3, 3] = -self.rotation.T @ self.translation
        return Pose(m)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Pose):
            return NotImplemented
        return bool(np.array_equal(self.matrix, other.matrix))

    def __hash__(self) -> int:
        return hash(self.matrix.tobytes())

    def __repr__(self) -> str:
        return (f'Pose(xyz={np.round(self.translation, 6).tolist()}, '
                f'rpy={np.round(self.to_rpy(), 6).tolist()})')


# ---------------------------------------------------------------------------------------
# Body-frame kernels: the element functions of mpemda_ros.kernels (Eq. 3-6), evaluated
# here as numpy on blocks (the rows of n obstacles of one kind for m points, parameters as
# (n, 1) columns) and there compiled, point by point, when numba is loaded.
# ---------------------------------------------------------------------------------------

def _kernel_params(rows: np.ndarray) -> Tuple[np.ndarray, ...]:
    """Return a kernel's parameters from an (n, k) table: k columns (n, 1)."""
    rows = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)
    return tuple(np.ascontiguousarray(rows[:, j:j + 1]) for j in range(rows.shape[1]))


def _block(kernel, b: np.ndarray, n: int, params: Tuple[np.ndarray, ...]) -> np.ndarray:
    """Evaluate a kernel on a block b (3 n, m) of body coordinates: (n, m)."""
    return kernel(b[:n], b[n:2 * n], b[2 * n:], params)


def _eval_kernel(kernel, squared: bool, params: Tuple[float, ...],
                 pose: 'Pose', points: np.ndarray) -> np.ndarray:
    """Evaluate one primitive's kernel on world points: (M, 3) -> (M,)."""
    p = _as_points(points)
    local = np.ascontiguousarray(((p - pose.translation) @ pose.rotation).T)
    out = _block(kernel, local, 1, _kernel_params([params]))[0]
    if squared:
        np.sqrt(out, out=out)
    np.maximum(out, 0.0, out=out)
    return out


def _default_pose() -> 'Pose':
    return Pose.identity()


class _Primitive:
    """Mixin: a primitive evaluated by a body-frame kernel."""

    _kernel = None
    _squared = True

    def _params(self) -> Tuple[float, ...]:
        raise NotImplementedError

    def _body_box(self) -> Tuple[Tuple[float, ...], Tuple[float, ...], Tuple[float, ...]]:
        """Return (lo, hi, inside): a body-frame box holding the solid, a point of the solid."""
        raise NotImplementedError

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Return the exact distance of world points to the solid, 0 inside: (M, 3) -> (M,)."""
        return _eval_kernel(type(self)._kernel, self._squared, self._params(), self.pose,
                            points)

    def _check_pose(self) -> None:
        if not isinstance(self.pose, Pose):
            raise ValueError(f'pose must be a Pose, got {type(self.pose).__name__}')
        object.__setattr__(self, 'name', str(self.name))


@dataclasses.dataclass(frozen=True)
class Sphere(_Primitive):
    """
    Sphere of radius ``radius`` centred at the body origin.

    Distance: ``max(|p_b| - r, 0)`` with ``p_b`` the body coordinates.
    """

    radius: float
    pose: Pose = dataclasses.field(default_factory=_default_pose)
    name: str = ''

    _kernel = staticmethod(kernels.sphere)
    _squared = False

    def __post_init__(self) -> None:
        object.__setattr__(self, 'radius', _finite_positive(self.radius, 'radius'))
        self._check_pose()

    def _params(self) -> Tuple[float, ...]:
        return (self.radius,)

    def _body_box(self):
        r = self.radius
        return (-r, -r, -r), (r, r, r), (0.0, 0.0, 0.0)

    def bounding_radius(self) -> float:
        """Return the radius of a sphere about the body origin holding the solid."""
        return self.radius


@dataclasses.dataclass(frozen=True)
class Cuboid(_Primitive):
    """
    Box centred at the body origin with edges ``size = (a, b, c)`` along body x, y, z.

    Distance: ``|max(|p_b| - size / 2, 0)|`` (component-wise max).
    """

    size: Tuple[float, float, float]
    pose: Pose = dataclasses.field(default_factory=_default_pose)
    name: str = ''

    _kernel = staticmethod(kernels.cuboid)

    def __post_init__(self) -> None:
        s = tuple(float(v) for v in self.size)
        if len(s) != 3:
            raise ValueError(f'size must have 3 elements, got {len(s)}')
        object.__setattr__(self, 'size',
                           tuple(_finite_positive(v, 'size element') for v in s))
        self._check_pose()

    def _params(self) -> Tuple[float, ...]:
        return tuple(0.5 * v for v in self.size)

    def _body_box(self):
        half = tuple(0.5 * v for v in self.size)
        return tuple(-v for v in half), half, (0.0, 0.0, 0.0)

    def bounding_radius(self) -> float:
        """Return the radius of a sphere about the body origin holding the solid."""
        return 0.5 * math.sqrt(sum(v * v for v in self.size))


@dataclasses.dataclass(frozen=True)
class _RoundSolid(_Primitive):
    """
    Base of the solids of revolution about body +z from z = 0 to ``height``.

    Fields ``radius``, ``height`` (both finite and > 0), ``pose``, ``name``; the solid lies
    within ``hypot(radius, height)`` of the body origin.
    """

    radius: float
    height: float
    pose: Pose = dataclasses.field(default_factory=_default_pose)
    name: str = ''

    def __post_init__(self) -> None:
        object.__setattr__(self, 'radius', _finite_positive(self.radius, 'radius'))
        object.__setattr__(self, 'height', _finite_positive(self.height, 'height'))
        self._check_pose()

    def bounding_radius(self) -> float:
        """Return the radius of a sphere about the body origin holding the solid."""
        return math.hypot(self.radius, self.height)

    def _body_box(self):
        # The axis point at mid height lies in the cylinder and in the cone.
        r, h = self.radius, self.height
        return (-r, -r, 0.0), (r, r, h), (0.0, 0.0, 0.5 * h)


@dataclasses.dataclass(frozen=True)
class Cylinder(_RoundSolid):
    """
    Cylinder of ``radius`` and ``height``: bottom face centred at the origin, axis +z.

    Distance (a product of a disc and a slab): ``sqrt(max(rho - r, 0)^2 + dz^2)`` with
    ``rho = sqrt(x^2 + y^2)`` and ``dz = max(-z, z - h, 0)``.
    """

    _kernel = staticmethod(kernels.cylinder)

    def _params(self) -> Tuple[float, ...]:
        return (self.radius, 0.5 * self.height)


@dataclasses.dataclass(frozen=True)
class Cone(_RoundSolid):
    """
    Cone: apex at the body origin, axis +z, base disc of ``radius`` at ``z = height``.

    Eq. 3 splits the meridian half-plane (rho, z) into five areas: 4-1 above the base disc
    (``d = z - h``; the paper prints ``d = h``, a misprint, see paper_notes point 8), 4-2
    beyond the rim (distance to the rim circle), 4-3 beside the slant
    (``(h rho - r z) / sqrt(h^2 + r^2)``), 4-4 below the apex (``|p|``) and 4-5 the solid (0).
    The implementation computes the same exact distance without classifying areas: the
    minimum of the squared distances to the base segment and to the slant segment, and 0
    inside.
    """

    _kernel = staticmethod(kernels.cone)

    def _params(self) -> Tuple[float, ...]:
        r, h = self.radius, self.height
        return (r, h, 1.0 / (r * r + h * h))


@dataclasses.dataclass(frozen=True)
class IncompleteCylinder(_Primitive):
    """
    Cylinder (``radius`` r, ``height`` h, bottom face at the origin, axis +z) cut flat.

    The cutting plane is parallel to the axis at distance ``cut`` = a (0 <= a < r): the flat
    face lies at body ``x = -a`` and the solid is ``{x^2 + y^2 <= r^2, x >= -a, 0 <= z <= h}``
    (the part that holds the axis, Eq. 4).

    Derivation of the exact distance.  The solid is the product of a convex 2D cross-section
    S (a circular segment: the disc cut by the line x = -a) and the slab 0 <= z <= h.  For a
    product of convex sets the nearest point splits by coordinates, so
    ``d^2 = d_S(x, y)^2 + dz^2`` with ``dz = max(-z, z - h, 0)``; this is Eq. 4's structure,
    ``k_z5 (z - k_h5 h)^2`` being dz^2 by Eq. 5-6 (k_z5 = 1, k_h5 = 1 above; k_z5 = 0 in the
    slab; k_z5 = 1, k_h5 = 0 below).  The flat face ends at the two edges
    E_pm = (-a, pm s), ``s = sqrt(r^2 - a^2)``.  The normal cone of each edge is bounded by
    the face normal (-1, 0) and the arc normal E_pm / r, i.e. by the line through the origin
    and the edge, so the five areas of Fig. 3(b) are:

    ====  ==============================  ========================  ==========================
    area  region (x, y)                   d_S                       Eq. 4 k_xy, k_a, k_y, k_b,
                                                                    k_r
    ====  ==============================  ========================  ==========================
    5-1   ``s x + a |y| >= 0``, rho > r   ``rho - r`` (arc)         1, 0, 1, 0, 1
    5-2   ``s x + a y < 0``, ``y > s``    ``|(x, y) - E_+|``        1, 1, 1, -1, 0
    5-3   ``x < -a``, ``|y| <= s``        ``-a - x`` (flat face)    1, 1, 0, (any), 0
    5-4   ``s x - a y < 0``, ``y < -s``   ``|(x, y) - E_-|``        1, 1, 1, +1, 0
    5-5   inside S                        0                         0, (any), (any), (any), 0
    ====  ==============================  ========================  ==========================

    Table 2 of the paper (the k coefficients per area) is unreadable in the OCR copy; the
    table above is derived here, and the numbering of the areas is our reading of Fig. 3(b).
    The implementation evaluates the same thing branch-free: inside the wedge
    ``s x + a |y| < 0`` (areas 5-2, 5-3, 5-4 and the triangle of S next to the face) the
    distance is ``hypot(max(-a - x, 0), max(|y| - s, 0))``, elsewhere ``max(rho - r, 0)``.
    """

    radius: float
    height: float
    cut: float
    pose: Pose = dataclasses.field(default_factory=_default_pose)
    name: str = ''

    _kernel = staticmethod(kernels.incomplete_cylinder)

    def __post_init__(self) -> None:
        r = _finite_positive(self.radius, 'radius')
        object.__setattr__(self, 'radius', r)
        object.__setattr__(self, 'height', _finite_positive(self.height, 'height'))
        a = float(self.cut)
        if not math.isfinite(a) or a < 0.0 or a >= r:
            raise ValueError(f'cut must be finite with 0 <= cut < radius ({r}), got {self.cut!r}')
        object.__setattr__(self, 'cut', a)
        self._check_pose()

    def _params(self) -> Tuple[float, ...]:
        r, a = self.radius, self.cut
        return (r, a, math.sqrt(r * r - a * a), 0.5 * self.height)

    def _body_box(self):
        # x >= -a, and the axis (x = 0 >= -a) lies in the solid.
        r, h = self.radius, self.height
        return (-self.cut, -r, 0.0), (r, r, h), (0.0, 0.0, 0.5 * h)

    def bounding_radius(self) -> float:
        """Return the radius of a sphere about the body origin holding the solid."""
        return math.hypot(self.radius, self.height)


@dataclasses.dataclass(frozen=True, eq=False)
class HalfSpace:
    """
    A wall: the obstacle is the side opposite to ``normal`` of the plane through ``point``.

    Distance: ``max(0, (p - point) . n)`` with ``n`` the unit normal (the free side is where
    the normal points).
    """

    point: np.ndarray
    normal: np.ndarray
    name: str = ''

    def __post_init__(self) -> None:
        q = np.asarray(self.point, dtype=np.float64)
        n = np.asarray(self.normal, dtype=np.float64)
        if q.shape != (3,) or n.shape != (3,):
            raise ValueError('point and normal must have 3 elements')
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(n))):
            raise ValueError('point and normal must be finite')
        ln = float(np.linalg.norm(n))
        if ln < 1e-12:
            raise ValueError('normal must not be zero')
        object.__setattr__(self, 'point', _readonly(q))
        object.__setattr__(self, 'normal', _readonly(n / ln))
        object.__setattr__(self, 'name', str(self.name))

    @property
    def pose(self) -> Pose:
        """Return the identity transform (a wall is given in world coordinates)."""
        return Pose.identity()

    @property
    def offset(self) -> float:
        """Return ``point . n``: the plane is ``p . n = offset``."""
        return float(self.point @ self.normal)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Return ``max(0, (p - point) . n)`` for world points: (M, 3) -> (M,)."""
        p = _as_points(points)
        d = p @ self.normal
        d -= self.offset
        np.maximum(d, 0.0, out=d)
        return d


# ---------------------------------------------------------------------------------------
# Triangle meshes
# ---------------------------------------------------------------------------------------

def _closest_barycentric(d1, d2, aa, ab, cc):
    """
    Return (v, w) of the closest triangle point ``a + v (b - a) + w (c - a)``.

    Ericson, Real-Time Collision Detection, 5.1.5, vectorized: ``d1 = ab . ap``,
    ``d2 = ac . ap`` per (point, triangle) pair; ``aa = |ab|^2``, ``ab = ab . ac``,
    ``cc = |ac|^2`` per triangle.  The regions are applied in reverse priority order.
    """
    d3 = d1 - aa                       # ab . bp
    d4 = d2 - ab                       # ac . bp
    d5 = d1 - ab                       # ab . cp
    d6 = d2 - cc                       # ac . cp
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide='ignore', invalid='ignore'):
        den = va + vb + vc
        v = vb / den                   # face region
        w = vc / den
        # edge BC
        e43 = d4 - d3
        e56 = d5 - d6
        m = (va <= 0.0) & (e43 >= 0.0) & (e56 >= 0.0)
        wbc = e43 / (e43 + e56)
        v = np.where(m, 1.0 - wbc, v)
        w = np.where(m, wbc, w)
        # edge AC
        m = (vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0)
        v = np.where(m, 0.0, v)
        w = np.where(m, d2 / (d2 - d6), w)
        # vertex C
        m = (d6 >= 0.0) & (d5 <= d6)
        v = np.where(m, 0.0, v)
        w = np.where(m, 1.0, w)
        # edge AB
        m = (vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0)
        v = np.where(m, d1 / (d1 - d3), v)
        w = np.where(m, 0.0, w)
        # vertex B
        m = (d3 >= 0.0) & (d4 <= d3)
        v = np.where(m, 1.0, v)
        w = np.where(m, 0.0, w)
        # vertex A
        m = (d1 <= 0.0) & (d2 <= 0.0)
        v = np.where(m, 0.0, v)
        w = np.where(m, 0.0, w)
    # degenerate triangles (den == 0 on the face branch) fall back to vertex A
    bad = ~np.isfinite(v) | ~np.isfinite(w)
    if np.any(bad):
        v = np.where(bad, 0.0, v)
        w = np.where(bad, 0.0, w)
    return v, w


def _pair_sq(apx, apy, apz, e1, e2, aa, ab, cc):
    """
    Squared point-triangle distances; ``ap`` components and triangle data broadcast.

    ``e1 = b - a``, ``e2 = c - a`` have shape (..., 3) (last axis x, y, z); the others
    broadcast against the ``ap`` components.
    """
    d1 = apx * e1[..., 0] + apy * e1[..., 1] + apz * e1[..., 2]
    d2 = apx * e2[..., 0] + apy * e2[..., 1] + apz * e2[..., 2]
    v, w = _closest_barycentric(d1, d2, aa, ab, cc)
    rx = apx - v * e1[..., 0] - w * e2[..., 0]
    ry = apy - v * e1[..., 1] - w * e2[..., 1]
    rz = apz - v * e1[..., 2] - w * e2[..., 2]
    return rx * rx + ry * ry + rz * rz


@dataclasses.dataclass(frozen=True, eq=False)
class TriangleMesh:
    """
    Closed triangle mesh posed by ``pose``: exact point-triangle distance, 0 inside.

    The distance is the minimum over triangles of the exact point-triangle distance
    (Ericson's Voronoi regions, vectorized over points x triangles and chunked so that at
    most :data:`MESH_PAIR_CHUNK` pairs are held at once).  The inside test is the generalized
    winding number (the sum of the signed solid angles of the triangles, van Oosterom and
    Strackee): ``|w| > 1/2`` is inside.  It does not depend on the face orientation and
    degrades gracefully for small holes; only points in the mesh's bounding box are tested.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        Body-frame vertices.
    faces : ndarray of int, shape (F, 3)
        Vertex indices of the triangles.

    """

    vertices: np.ndarray
    faces: np.ndarray
    pose: Pose = dataclasses.field(default_factory=_default_pose)
    name: str = ''

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
            raise ValueError(f'vertices must be a (V >= 3, 3) array, got shape {v.shape}')
        if not np.all(np.isfinite(v)):
            raise ValueError('vertices must be finite')
        f_in = np.asarray(self.faces)
        if f_in.ndim != 2 or f_in.shape[1] != 3 or f_in.shape[0] < 1:
            raise ValueError(f'faces must be an (F >= 1, 3) array, got shape {f_in.shape}')
        if f_in.dtype.kind not in 'iu' and not np.all(np.mod(f_in, 1) == 0):
            raise ValueError('faces must hold integer vertex indices')
        f = f_in.astype(np.int64)
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(f'face indices must lie in [0, {v.shape[0] - 1}]')
        if not isinstance(self.pose, Pose):
            raise ValueError('pose must be a Pose')
        f.setflags(write=False)
        object.__setattr__(self, 'vertices', _readonly(v))
        object.__setattr__(self, 'faces', f)
        object.__setattr__(self, 'name', str(self.name))
        # world-frame triangle data, shifted by the centre for numerical accuracy
        w = self.pose.to_world(v)
        centre = 0.5 * (w.min(axis=0) + w.max(axis=0))
        a = w[f[:, 0]] - centre
        b = w[f[:, 1]] - centre
        c = w[f[:, 2]] - centre
        e1 = b - a
        e2 = c - a
        pre = {
            'centre': centre, 'a': a, 'b': b, 'c': c, 'e1': e1, 'e2': e2,
            'aa': np.einsum('ij,ij->i', e1, e1), 'ab': np.einsum('ij,ij->i', e1, e2),
            'cc': np.einsum('ij,ij->i', e2, e2),
            'lo': w.min(axis=0) - 1e-9, 'hi': w.max(axis=0) + 1e-9,
        }
        object.__setattr__(self, '_pre', pre)
        if f.shape[0] > MESH_TREE_MIN:
            self._build_tree()

    @property
    def is_closed(self) -> bool:
        """Return True when every edge is shared by exactly two faces (watertight)."""
        f = self.faces
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        return bool(np.all(counts == 2))

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """
        Return the unsigned distance of world points to the surface: (M, 3) -> (M,).

        Small meshes (up to :data:`MESH_TREE_MIN` triangles): all point x triangle pairs, in
        chunks.  Larger meshes use an exact KD-tree prefilter over the triangle centroids
        c_t with radii rho_t = max |v - c_t|: the exact distance ``u`` to the triangles of
        the few nearest centroids bounds the answer from above, and only triangles with
        ``|p - c_t| - rho_t <= u`` can be closer, so only those pairs are evaluated.
        """
        p = _as_points(points) - self._pre['centre']
        pre = self._pre
        nf = pre['a'].shape[0]
        out = np.empty(p.shape[0])
        if nf > MESH_TREE_MIN:
            return self._surface_distance_tree(p, out)
        rows = max(1, MESH_PAIR_CHUNK // nf)
        a, e1, e2 = pre['a'], pre['e1'], pre['e2']
        for i in range(0, p.shape[0], rows):
            q = p[i:i + rows]
            d = _pair_sq(q[:, 0:1] - a[:, 0], q[:, 1:2] - a[:, 1], q[:, 2:3] - a[:, 2],
                         e1, e2, pre['aa'], pre['ab'], pre['cc'])
            out[i:i + rows] = np.sqrt(d.min(axis=1))
        return out

    def _surface_distance_tree(self, p: np.ndarray, out: np.ndarray) -> np.ndarray:
        pre = self._pre
        if 'tree' not in pre:
            self._build_tree()
        tree, cen, rad = pre['tree'], pre['cen'], pre['rad']
        k = min(4, cen.shape[0])
        rows = max(1, MESH_PAIR_CHUNK // 64)
        for i in range(0, p.shape[0], rows):
            q = p[i:i + rows]
            _, near = tree.query(q, k=k)
            ub = np.sqrt(self._pairs(q, np.repeat(np.arange(len(q)), k), near.ravel())
                         .reshape(len(q), k).min(axis=1))
            lists = tree.query_ball_point(q, ub + pre['rmax'] + 1e-12)
            lens = np.fromiter(map(len, lists), dtype=np.int64, count=len(q))
            tri = np.concatenate([np.asarray(li, dtype=np.int64) for li in lists])
            pt = np.repeat(np.arange(len(q)), lens)
            keep = np.linalg.norm(q[pt] - cen[tri], axis=1) - rad[tri] <= ub[pt] + 1e-12
            pt, tri = pt[keep], tri[keep]
            best = np.full(len(q), np.inf)
            np.minimum.at(best, pt, self._pairs(q, pt, tri))
            out[i:i + rows] = np.minimum(np.sqrt(best), ub)
        return out

    def _build_tree(self) -> None:
        pre = self._pre
        cen = (pre['a'] + pre['b'] + pre['c']) / 3.0
        rad = np.sqrt(np.max(np.stack([((pre[k] - cen) ** 2).sum(1) for k in 'abc']), 0))
        # Imported here for start-up time: scipy.spatial takes ~0.4 s to import; only
        # meshes and clouds need a KD-tree.
        from scipy.spatial import cKDTree
        pre.update(tree=cKDTree(cen), cen=cen, rad=rad, rmax=float(rad.max()))

    def _pairs(self, q: np.ndarray, pt: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """Squared distances of (point pt[i], triangle tri[i]) pairs (centred frame)."""
        pre = self._pre
        ap = q[pt] - pre['a'][tri]
        return _pair_sq(ap[:, 0], ap[:, 1], ap[:, 2], pre['e1'][tri], pre['e2'][tri],
                        pre['aa'][tri], pre['ab'][tri], pre['cc'][tri])

    def winding_number(self, points: np.ndarray) -> np.ndarray:
        """
        Return the generalized winding number of world points: (M, 3) -> (M,).

        ``w = sum_t Omega_t / (4 pi)``, with the signed solid angle of each triangle
        ``tan(Omega / 2) = a . (b x c) / (|a||b||c| + (a.b)|c| + (a.c)|b| + (b.c)|a|)``
        (a, b, c the vertices relative to the point).  About +-1 inside a closed mesh, 0
        outside.
        """
        p = _as_points(points) - self._pre['centre']
        pre = self._pre
        nf = pre['a'].shape[0]
        out = np.empty(p.shape[0])
        rows = max(1, MESH_PAIR_CHUNK // nf)
        for i in range(0, p.shape[0], rows):
            q = p[i:i + rows, None, :]
            a = pre['a'][None] - q
            b = pre['b'][None] - q
            c = pre['c'][None] - q
            la = np.linalg.norm(a, axis=2)
            lb = np.linalg.norm(b, axis=2)
            lc = np.linalg.norm(c, axis=2)
            det = np.einsum('ijk,ijk->ij', a, np.cross(b, c))
            den = (la * lb * lc + np.einsum('ijk,ijk->ij', a, b) * lc
                   + np.einsum('ijk,ijk->ij', a, c) * lb + np.einsum('ijk,ijk->ij', b, c) * la)
            out[i:i + rows] = np.arctan2(det, den).sum(axis=1) / (2.0 * math.pi)
        return out

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Return True for world points inside the mesh (winding number test): (M,) bool."""
        p = _as_points(points)
        pre = self._pre
        inside = np.zeros(p.shape[0], dtype=bool)
        box = np.all((p >= pre['lo']) & (p <= pre['hi']), axis=1)
        if np.any(box):
            inside[box] = np.abs(self.winding_number(p[box])) > 0.5
        return inside

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Return the exact distance of world points to the solid, 0 inside: (M, 3) -> (M,)."""
        p = _as_points(points)
        d = self.surface_distance(p)
        d[self.contains(p)] = 0.0
        return d


# ---------------------------------------------------------------------------------------
# Point clouds
# ---------------------------------------------------------------------------------------

#: cKDTree build options of :class:`PointCloud`.  Sliding-midpoint splits of the cell
#: without shrinking the boxes to the data (``balanced_tree=False, compact_nodes=False``)
#: give fat cells; on sensed surfaces queried from free space they answer the planner's
#: queries 2.5x (1e5 points) to 9x (1e6) faster than scipy's default median splits, and
#: build 2x faster (bench/bench_cloud.py).  Any tree gives the exact nearest distance.
CLOUD_TREE_OPTIONS = {'leafsize': 32, 'balanced_tree': False, 'compact_nodes': False}

#: A cloud tree whose nodes hold more than this many points on average has large leaves of
#: repeated points (a sensor that reports missing returns as one fixed point): the tree is
#: then built on the distinct points (same distances; a query no longer scans the leaf).
CLOUD_DUPLICATE_RATIO = 64

#: :func:`voxel_downsample` labels voxels through a dense occupancy map instead of a sort
#: when the keys' range is at most this many times the number of points.
VOXEL_DENSE_RATIO = 8


def _group_labels(keys: np.ndarray, cells: int) -> Tuple[np.ndarray, np.ndarray]:
    """
    Label equal keys by their rank among the distinct keys (as ``np.unique`` does).

    Parameters
    ----------
    keys : ndarray, shape (P,) int64
        Values in ``[0, cells)``.
    cells : int
        Bound of the keys.

    Returns
    -------
    labels : ndarray, shape (P,) intp
        ``labels[i]`` = the rank of ``keys[i]`` among the sorted distinct keys.
    counts : ndarray, shape (Q,) intp
        How many keys have each label.

    """
    if cells <= VOXEL_DENSE_RATIO * keys.shape[0]:
        # O(P + cells), no sort: mark the occupied cells, rank them in key order.
        occupied = np.zeros(cells, dtype=bool)
        occupied[keys] = True
        distinct = np.flatnonzero(occupied)
        rank = np.empty(cells, dtype=np.intp)
        rank[distinct] = np.arange(distinct.shape[0])
        labels = rank[keys]
        return labels, np.bincount(labels, minlength=distinct.shape[0])
    # np.unique(return_inverse=True) sorts stably (mergesort); the labels do not depend on
    # the order among equal keys, so the faster unstable argsort gives the same result.
    order = np.argsort(keys)
    ranked = keys[order]
    first = np.empty(ranked.shape[0], dtype=bool)
    first[0] = True
    np.not_equal(ranked[1:], ranked[:-1], out=first[1:])
    labels = np.empty(ranked.shape[0], dtype=np.intp)
    labels[order] = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    return labels, np.diff(np.append(starts, ranked.shape[0]))


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """
    Replace the points of each voxel of edge ``voxel_size`` by their centroid.

    Parameters
    ----------
    points : ndarray, shape (P, 3)
        The points to thin out.
    voxel_size : float
        Edge length (> 0).

    Returns
    -------
    ndarray, shape (Q, 3), Q <= P
        One point per occupied voxel (each within half a voxel diagonal of its points),
        in the order of the voxels' (x, y, z) indices.

    """
    p = _as_points(points)
    if p.shape[0] == 0:
        return p.copy()
    cell = p / voxel_size
    np.floor(cell, out=cell)
    # Column by column: numpy reduces and broadcasts an (P, 3) array over axis 0 with an
    # inner loop of length 3, ~10x slower (25 ms per reduction at 1e6 points).
    cols = [cell[:, k].astype(np.int64) for k in range(3)]
    for c in cols:
        c -= c.min()
    extent = [int(c.max()) + 1 for c in cols]
    if float(extent[0]) * float(extent[1]) * float(extent[2]) < 2.0 ** 62:
        # One int64 key per voxel (mixed radix): sorting a 1-D array is several times
        # faster than np.unique on rows, and bincount faster than add.at.
        flat = cols[0] * extent[1]
        flat += cols[1]
        flat *= extent[2]
        flat += cols[2]
        inv, counts = _group_labels(flat, extent[0] * extent[1] * extent[2])
    else:   # a huge, sparse extent: fall back to rows
        keys = np.column_stack(cols)
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
    out = np.empty((counts.shape[0], 3))
    for k in range(3):
        out[:, k] = np.bincount(inv, weights=p[:, k], minlength=counts.shape[0])
    out /= counts[:, None]
    return out


_IDENTITY4 = np.eye(4)


def _cloud_tree(points: np.ndarray) -> Optional['cKDTree']:
    """
    Return the KD-tree of a cloud (None when empty), see :data:`CLOUD_TREE_OPTIONS`.

    Parameters
    ----------
    points : ndarray, shape (Q, 3)
        C-contiguous float64 (the tree keeps a reference, no copy).

    """
    if points.shape[0] == 0:
        return None
    # Imported here for start-up time: scipy.spatial takes ~0.4 s to import (as above).
    from scipy.spatial import cKDTree
    tree = cKDTree(points, **CLOUD_TREE_OPTIONS)
    if tree.n > CLOUD_DUPLICATE_RATIO * tree.size:
        tree = cKDTree(np.unique(points, axis=0), **CLOUD_TREE_OPTIONS)
    return tree


@dataclasses.dataclass(frozen=True, eq=False)
class PointCloud:
    """
    Sensed obstacle points, each inflated to a ball of radius ``inflation``.

    Distance: ``max(nearest-point distance - inflation, 0)``, exact (scipy cKDTree built
    with :data:`CLOUD_TREE_OPTIONS`, one worker).  ``voxel_size > 0`` first replaces the
    points of each voxel by their centroid.  An empty cloud is far from everything
    (distance +inf).

    Attributes
    ----------
    points : ndarray, shape (P, 3)
        Points in the cloud's frame (as given, a read-only copy; ``pose`` takes them to
        the world).

    """

    points: np.ndarray
    inflation: float = 0.0
    voxel_size: float = 0.0
    pose: Pose = dataclasses.field(default_factory=_default_pose)
    name: str = ''

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        if p.size == 0:
            p = p.reshape(0, 3)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f'points must be a (P, 3) array, got shape {p.shape}')
        if not np.isfinite(p).all():
            raise ValueError('points must be finite')
        infl = float(self.inflation)
        vox = float(self.voxel_size)
        if not math.isfinite(infl) or infl < 0.0:
            raise ValueError(f'inflation must be finite and >= 0, got {self.inflation!r}')
        if not math.isfinite(vox) or vox < 0.0:
            raise ValueError(f'voxel_size must be finite and >= 0, got {self.voxel_size!r}')
        if not isinstance(self.pose, Pose):
            raise ValueError('pose must be a Pose')
        p = _readonly(p)
        object.__setattr__(self, 'points', p)
        object.__setattr__(self, 'inflation', infl)
        object.__setattr__(self, 'voxel_size', vox)
        object.__setattr__(self, 'name', str(self.name))
        # New arrays only where something changes (an identity pose shares the points).
        w = p
        if not np.array_equal(self.pose.matrix, _IDENTITY4):
            w = self.pose.to_world(p)
        if vox > 0.0:
            w = voxel_downsample(w, vox)
        if w is not p:
            w = np.ascontiguousarray(w)
            w.setflags(write=False)
        object.__setattr__(self, '_world', w)
        object.__setattr__(self, '_tree', _cloud_tree(w))

    @property
    def world_points(self) -> np.ndarray:
        """Return the (downsampled) points in the world frame, shape (Q, 3)."""
        return self._world

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Return ``max(nearest distance - inflation, 0)`` for world points: (M,)."""
        p = _as_points(points)
        if self._tree is None:
            return np.full(p.shape[0], np.inf)
        d, _ = self._tree.query(p, k=1)
        d = np.asarray(d, dtype=np.float64)
        d -= self.inflation
        np.maximum(d, 0.0, out=d)
        return d


# ---------------------------------------------------------------------------------------
# Scene and its fused evaluator
# ---------------------------------------------------------------------------------------

#: Per kind of primitive: its class, its element function, squared (else signed).
_KINDS = (
    (Sphere, kernels.sphere, False),
    (Cuboid, kernels.cuboid, True),
    (Cylinder, kernels.cylinder, True),
    (Cone, kernels.cone, True),
    (IncompleteCylinder, kernels.incomplete_cylinder, True),
)


_KIND_IDS = {kernel: kernels.KIND_IDS[kernel.__name__] for _, kernel, _ in _KINDS}


def _cull_table(primitives: Sequence[Any]) -> np.ndarray:
    """
    Return the broad-phase table (2, K, 6) of :class:`_Evaluator`.

    Row k of the first half is ``[lo_k, -hi_k]`` of the world box A_k holding primitive k
    (its body box's eight corners taken to the world), of the second ``[c_k, -c_k]`` with
    c_k a point of the solid.
    """
    table = np.empty((2, len(primitives), 6))
    signs = np.array([[(i >> b) & 1 for b in range(3)] for i in range(8)], dtype=bool)
    for k, o in enumerate(primitives):
        lo, hi, inside = (np.asarray(v, dtype=np.float64) for v in o._body_box())
        corners = np.where(signs, hi, lo)                     # (8, 3) body corners
        world = corners @ o.pose.rotation.T + o.pose.translation
        c = o.pose.rotation @ inside + o.pose.translation
        table[0, k, :3], table[0, k, 3:] = world.min(axis=0), -world.max(axis=0)
        table[1, k, :3], table[1, k, 3:] = c, -c
    return table


class _Plan(list):
    """The groups a chunk evaluates, with their primitives packed for the compiled loop."""

    _packed = None

    def packed(self, walls: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return (index (K, 4), params (K, 4)) of ``kernels.chunk_distance``.

        First the walls (their rows ``walls``), then the primitives of the groups.
        Primitive i of a group of n holds its body x, y, z in rows i, n + i, 2 n + i of the
        group's rows, its parameters in row i of the group's columns.
        """
        if self._packed is None:
            index = [np.column_stack([np.full(len(walls), kernels.KIND_IDS['wall'])]
                                     + [walls] * 3)]
            params = [np.zeros((len(walls), 4))]
            for kernel, _, rows, n, columns in self:
                rows = np.arange(rows.start, rows.stop) if isinstance(rows, slice) \
                    else np.asarray(rows)
                index.append(np.column_stack([np.full(n, _KIND_IDS[kernel]),
                                              rows.reshape(3, n).T]))
                table = np.zeros((n, 4))
                table[:, :len(columns)] = np.concatenate(columns, axis=1)
                params.append(table)
            self._packed = (np.ascontiguousarray(np.concatenate(index), dtype=np.int64),
                            np.ascontiguousarray(np.concatenate(params)))
        return self._packed


class _Evaluator:
    """
    Precomputed stacked transforms of a scene (see :meth:`Scene.distance`).

    Broad phase.  With ``cull`` and at least :data:`CULL_MIN_PRIMITIVES` primitives, each
    chunk of query points first leaves out the primitives that cannot be nearest to any of
    its points.  With B the chunk's axis-aligned box and, per primitive k, a world box A_k
    holding the solid and a point c_k of the solid:

    * ``lb_k = dist(B, A_k) <= d_k(p)`` for every p in B, and
    * ``ub = min_k max_{p in B} |p - c_k| >= d_obs(p)`` for every p in B (and ub is at most
      the largest wall distance of the chunk's points, known before the kernels run),

    so a primitive with ``lb_k > ub`` lies above the nearest of the others at every point of
    the chunk, and leaving it out gives the same minimum, bit for bit (min rounds nothing;
    the margin :data:`CULL_MARGIN` covers the rounding of the bounds).  The primitive that
    attains ``ub`` is always kept.  The chunk's world coordinates come with the body
    coordinates out of the one matrix product (rows x, y, z, -x, -y, -z), and the kernels run on
    the kept rows only; the row and parameter sets are cached per set of kept primitives
    (at most :data:`CULL_CACHE`).  Meshes and clouds are not culled.
    """

    def __init__(self, obstacles: Sequence[Any], walls: Sequence[HalfSpace],
                 cull: bool = True) -> None:
        rows: List[np.ndarray] = []
        self.groups: List[Tuple[Any, bool, Any, int, Tuple[np.ndarray, ...]]] = []
        self._tables: List[np.ndarray] = []       # per group: its (n, k) parameter table
        primitives: List[Any] = []
        by_kind = {cls: [o for o in obstacles if type(o) is cls] for cls, _, _ in _KINDS}
        if by_kind[Cylinder] and by_kind[IncompleteCylinder]:
            # A cylinder is an incomplete cylinder cut at its radius (half chord 0: no point
            # lies behind the flat face, so the kernel takes the arc branch, the same
            # operations as the cylinder kernel): one kernel call for both kinds.
            by_kind[IncompleteCylinder] += by_kind.pop(Cylinder)
        for cls, kernel, squared in _KINDS:
            objs = by_kind.get(cls)
            if not objs:
                continue
            primitives += objs
            start = len(rows)
            for k in range(3):
                for o in objs:
                    col = o.pose.rotation[:, k]
                    rows.append(np.append(col, -col @ o.pose.translation))
            table = np.array([(o.radius, o.radius, 0.0, 0.5 * o.height)
                              if type(o) is Cylinder and cls is IncompleteCylinder
                              else o._params() for o in objs], dtype=np.float64)
            self._tables.append(table)
            self.groups.append((kernel, squared, slice(start, start + 3 * len(objs)),
                                len(objs), _kernel_params(table)))
        self.wall_start = len(rows)
        self.n_walls = len(walls)
        for w in walls:
            rows.append(np.append(w.normal, -w.offset))
        self.wall_rows = np.arange(self.wall_start, len(rows), dtype=np.int64)
        self.groups = _Plan(self.groups)
        self.extras = tuple(o for o in obstacles if type(o) not in [k[0] for k in _KINDS])
        self.count = len(primitives)
        self.bounds = None
        if self.count >= CULL_MIN_PRIMITIVES:
            # (cull=False keeps the same rows: the same products, for comparisons.)
            self.bounds = _cull_table(primitives) if cull else None
            self.xyz_start = len(rows)
            # x, y, z, -x, -y, -z of the points: their box by two row reductions.
            rows += [np.eye(4)[k] for k in range(3)] + [-np.eye(4)[k] for k in range(3)]
            self._plans: dict = {}
        self.wt = np.array(rows, dtype=np.float64).reshape(-1, 4)
        # Rows of a chunk: CHUNK_ROWS, fewer when the product would go multi-threaded.
        self.chunk_rows = min(CHUNK_ROWS,
                              max(512, BLAS_SERIAL_WORK // (4 * max(1, self.wt.shape[0]))))
        self.packed = self.groups.packed(self.wall_rows)

    def distance(self, p: np.ndarray) -> np.ndarray:
        m_all = p.shape[0]
        out = np.empty(m_all)
        if m_all == 0:
            return out
        impl = None
        if self.wt.shape[0] == 0:
            out.fill(np.inf)
        else:
            impl = kernels.compiled()
            if impl is None:
                for i, m, hp in self._chunks(p):
                    out[i:i + m] = self._chunk(hp, m)
            elif self.bounds is None and m_all <= self.chunk_rows:
                # One chunk of the plain scene, inline: this call's fixed cost is the
                # planner's.
                impl.chunk_distance(self._product(p, impl), *self.packed, out)
            else:
                for i, m, hp in self._chunks(p):
                    loc = self._dot(hp)
                    impl.chunk_distance(loc, *self._packing(loc), out[i:i + m])
                    del loc     # before the next product: its pages are reused
        if impl is not None and not self.extras:
            return out                            # clipped by the compiled loop
        for o in self.extras:
            np.minimum(out, o.distance(p), out=out)
        np.maximum(out, 0.0, out=out)
        return out

    def field_tables(self) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
        """Return (wt, index, params, chunk rows) of a one-chunk :meth:`field`, or None."""
        if self.extras or self.wt.shape[0] == 0 or self.bounds is not None:
            return None
        return (self.wt,) + tuple(self.packed) + (self.chunk_rows,)

    def field(self, impl: Any, p: np.ndarray, targets: np.ndarray, squared: bool,
              continuous: bool, cap: float) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """
        Return (E, d_obs) of p (M, 3) by ``impl.field_energy``, or None when it cannot.

        One compiled call per chunk (:meth:`Scene.field`); None with meshes or clouds
        (their distances are not in the kernels) or without obstacles and walls.
        """
        if self.extras or self.wt.shape[0] == 0:
            return None
        m_all = p.shape[0]
        energy, d_obs = np.empty(m_all), np.empty(m_all)
        if self.bounds is None and m_all <= self.chunk_rows:
            impl.field_energy(self._product(p, impl), *self.packed, p, targets, squared,
                              continuous, cap, energy, d_obs)     # one chunk, inline
            return energy, d_obs
        per_point = targets.shape[0] > 1
        for i, m, hp in self._chunks(p):
            loc = self._dot(hp)
            impl.field_energy(loc, *self._packing(loc), p[i:i + m], targets[i:i + m]
                              if per_point else targets, squared, continuous, cap,
                              energy[i:i + m], d_obs[i:i + m])
            del loc         # before the next product: its pages are reused
        return energy, d_obs

    def _product(self, p: np.ndarray, impl: Any) -> np.ndarray:
        """Return the product (R, m) of one chunk of points p (m, 3): body and wall rows."""
        hp = np.empty((p.shape[0], 4))
        impl.homogeneous(kernels.c_array(p), hp)
        return self._dot(hp)

    def _dot(self, hp: np.ndarray) -> np.ndarray:
        """Return the product (R, m) of homogeneous points hp (m, 4), C-contiguous rows."""
        # np.dot calls the same BLAS product as matmul (the same bits), with less overhead.
        return np.dot(self.wt, hp.T)

    def _chunks(self, p: np.ndarray) -> Iterator[Tuple[int, int, np.ndarray]]:
        """Yield (first row, rows, homogeneous points (m, 4)) of each chunk of p (M, 3)."""
        # One buffer for all chunks: fresh arrays of this size are fresh pages each time.
        m_all = p.shape[0]
        rows = min(m_all, self.chunk_rows)
        ph = np.empty((rows, 4))
        ph[:, 3] = 1.0
        for i in range(0, m_all, rows):
            m = min(rows, m_all - i)
            hp = ph[:m]
            hp[:, :3] = p[i:i + m]
            yield i, m, hp

    def _packing(self, loc: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return the (index, params) of ``kernels.chunk_distance`` for a chunk's product.

        All primitives, or in the broad phase those kept for the chunk.
        """
        if self.bounds is None:
            return self.packed
        walls = None
        if self.n_walls:
            walls = loc[self.wall_start:self.wall_start + self.n_walls].min(axis=0)
        return self._kept_groups(loc, walls).packed(self.wall_rows)

    def _kept_groups(self, loc: np.ndarray, walls: Optional[np.ndarray]) -> list:
        """
        Return the groups to evaluate for a chunk whose product is ``loc`` (class doc).

        ``walls`` (m,), the chunk's distances to the nearest wall (None without walls),
        tightens the upper bound: ``ub <= max_p walls``.
        """
        if self.bounds is None:
            return self.groups
        xyz = loc[self.xyz_start:]
        # [hi_B, -lo_B] and [lo_B, -hi_B]; the rows of bounds, [lo_k, -hi_k] and
        # [c_k, -c_k], minus them give the per-axis gaps between B and A_k and the
        # per-axis reach of B from c_k, each the larger of two columns.
        box = np.concatenate((xyz.max(axis=1), xyz.min(axis=1))).reshape(2, 1, 6)
        gap = (self.bounds - box).reshape(2 * self.count, 2, 3).max(axis=1)
        np.maximum(gap, 0.0, out=gap)
        gap *= gap
        reach = gap.sum(axis=1)                   # squared
        upper = math.sqrt(reach[self.count:].min())
        if walls is not None:
            upper = min(upper, float(walls.max()))
        upper = max(upper, 0.0) + CULL_MARGIN
        drop = reach[:self.count] > upper * upper
        if not np.count_nonzero(drop):
            return self.groups
        key = drop.tobytes()
        kept = self._plans.get(key)
        if kept is None:
            if len(self._plans) >= CULL_CACHE:
                self._plans.clear()
            kept = self._plans[key] = _Plan(self._subset(drop))
        return kept

    def _subset(self, drop: np.ndarray) -> list:
        """Return the groups of the primitives not in ``drop`` (K,), their rows and params."""
        out, first = [], 0
        for (kernel, squared, rows, n, params), table in zip(self.groups, self._tables):
            keep = np.flatnonzero(~drop[first:first + n])
            first += n
            if len(keep) == n:
                out.append((kernel, squared, rows, n, params))
            elif len(keep):
                index = rows.start + np.concatenate([keep, keep + n, keep + 2 * n])
                out.append((kernel, squared, index, len(keep), _kernel_params(table[keep])))
        return out

    def _chunk(self, hp: np.ndarray, m: int) -> np.ndarray:
        loc = self._dot(hp)
        sq = None
        direct = None
        if self.n_walls:
            wl = loc[self.wall_start:self.wall_start + self.n_walls]
            direct = wl[0].copy() if self.n_walls == 1 else wl.min(axis=0)
        for kernel, squared, rows, n, params in self._kept_groups(loc, direct):
            res = _block(kernel, loc[rows], n, params)
            red = res[0] if n == 1 else res.min(axis=0)
            if squared:
                if sq is None:
                    sq = red
                else:
                    np.minimum(sq, red, out=sq)
            elif direct is None:
                direct = red
            else:
                np.minimum(direct, red, out=direct)
        if sq is not None:
            np.sqrt(sq, out=sq)
            if direct is None:
                return sq
            np.minimum(sq, direct, out=sq)
            return sq
        return direct


def _vec3(value: Any, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f'{what} must be 3 finite numbers, got {value!r}')
    v.setflags(write=False)
    return v


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """
    Obstacles, walls, start, straight feed length and goal of a planning problem.

    Attributes
    ----------
    obstacles : tuple
        Primitives, :class:`TriangleMesh` and :class:`PointCloud` objects.
    walls : tuple of HalfSpace
    start : ndarray, shape (3,)
        The platform's start point (it feeds along +X).
    straight_length : float
        Straight run along +X before the planned part (>= 0).
    goal : ndarray, shape (3,)
    frame_id : str
        The planning frame.
    source : str
        Where the scene came from (a file name, ``'<dict>'``, ...).
    warnings : tuple of str
        Computed: start or goal inside or within :data:`OVERLAP_MARGIN` of an obstacle, or
        an open mesh.  :func:`scene_from_dict` also emits them with ``warnings.warn``.

    """

    obstacles: tuple
    walls: tuple
    start: np.ndarray
    straight_length: float
    goal: np.ndarray
    frame_id: str = 'world'
    source: str = ''
    warnings: Tuple[str, ...] = dataclasses.field(init=False, default=())

    def __post_init__(self) -> None:
        obs = tuple(self.obstacles)
        walls = tuple(self.walls)
        for o in obs:
            if not hasattr(o, 'distance') or isinstance(o, HalfSpace):
                raise ValueError(f'not an obstacle (walls go into walls): {o!r}')
        for w in walls:
            if not isinstance(w, HalfSpace):
                raise ValueError(f'walls must be HalfSpace objects, got {type(w).__name__}')
        sl = float(self.straight_length)
        if not math.isfinite(sl) or sl < 0.0:
            raise ValueError(f'straight_length must be finite and >= 0, got {sl!r}')
        object.__setattr__(self, 'obstacles', obs)
        object.__setattr__(self, 'walls', walls)
        object.__setattr__(self, 'start', _vec3(self.start, 'start'))
        object.__setattr__(self, 'goal', _vec3(self.goal, 'goal'))
        object.__setattr__(self, 'straight_length', sl)
        object.__setattr__(self, 'frame_id', str(self.frame_id))
        object.__setattr__(self, 'source', str(self.source))
        object.__setattr__(self, '_ev', _Evaluator(obs, walls))
        object.__setattr__(self, 'warnings', self._compute_warnings())

    def _compute_warnings(self) -> Tuple[str, ...]:
        out = []
        items = list(self.obstacles) + list(self.walls)
        labels = [_label(o, i, 'obstacle') for i, o in enumerate(self.obstacles)]
        labels += [_label(w, i, 'wall') for i, w in enumerate(self.walls)]
        if items:
            d = self.distances_by_obstacle(np.stack([self.start, self.goal]))
            for row, what in ((0, 'start'), (1, 'goal')):
                for j in np.nonzero(d[row] <= OVERLAP_MARGIN)[0]:
                    how = 'inside' if d[row, j] <= 0.0 else 'within %g of' % OVERLAP_MARGIN
                    out.append(f'{self.source}: {what} {getattr(self, what).tolist()} is '
                               f'{how} {labels[j]}')
        for i, o in enumerate(self.obstacles):
            if isinstance(o, TriangleMesh) and not o.is_closed:
                out.append(f'{self.source}: {labels[i]} is not a closed mesh: the inside '
                           'test is approximate')
        return tuple(out)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """
        Return d_obs = min over obstacles and walls, 0 inside any: (M, 3) -> (M,).

        Section II.C: ``d_obs = min_i d_obsi``.  All primitives and walls are evaluated for a
        chunk of :data:`CHUNK_ROWS` points by one (R, 4) x (4, m) matrix product that takes
        the points into every body frame (inverse of Eq. 2) and onto every wall normal, then
        by one vectorized kernel per kind of primitive (in scenes of many primitives, only
        those that may be nearest to some point of the chunk: the broad phase of
        ``_Evaluator``, exact).  Meshes and clouds are added by their own ``distance``.  An
        empty scene gives +inf.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f'points must be an (M, 3) array, got shape {p.shape}')
        return self._ev.distance(p)

    def field(self, points: np.ndarray, targets: np.ndarray, squared: bool, continuous: bool,
              cap: float) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """
        Return (E, d_obs) of points (M, 3) fused: d_obs and Eq. 7 in one compiled call.

        :func:`mpemda_ros.kernels.field_energy` per chunk (the product as in
        :meth:`distance`, then the kernels and E = f(d_aim) - f(min(d_obs, cap)) point by
        point, ``targets`` (1, 3) or (M, 3)); the same bits as :meth:`distance` followed by
        :mod:`mpemda_ros.potential`. None while the compiled path is not loaded, with meshes
        or clouds, or without obstacles and walls: the caller takes the two steps then
        (:func:`mpemda_ros.planners.mpemda.field.energy_at`).
        """
        impl = kernels.compiled()
        if impl is None:
            return None
        p = kernels.c_array(points)             # the one signature compiled ahead
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f'points must be an (M, 3) array, got shape {p.shape}')
        return self._ev.field(impl, p, targets, squared, continuous, cap)

    def field_tables(self) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
        """
        Return what a compiled call needs to answer :meth:`field` itself, or None.

        ``(wt, index, params, chunk_rows)``: the product's rows (R, 4) and the packed
        primitives of :func:`mpemda_ros.kernels.scene_field`, which gives the bits of
        :meth:`field` for up to ``chunk_rows`` points. None with meshes or clouds, in the
        broad phase (many primitives) or without obstacles and walls.
        """
        return self._ev.field_tables()

    def distances_by_obstacle(self, points: np.ndarray) -> np.ndarray:
        """Return each obstacle's and wall's distance: (M, 3) -> (M, K), obstacles then walls."""
        p = _as_points(points)
        cols = [o.distance(p) for o in self.obstacles] + [w.distance(p) for w in self.walls]
        if not cols:
            return np.zeros((p.shape[0], 0))
        return np.stack(cols, axis=1)

    def segment_distance(self, p0: np.ndarray, p1: np.ndarray,
                         spacing: float = 0.02, with_upper: bool = False) -> Any:
        """
        Return a guaranteed lower bound of min d_obs over each segment: (S,).

        Each segment is sampled at ``k >= ceil(|p1 - p0| / spacing) + 1`` equally spaced
        points (gap ``delta <= spacing``).  d_obs is 1-Lipschitz, so on the piece between two
        samples with distances d_a, d_b it is at least ``(d_a + d_b - delta) / 2``; the bound
        is the minimum of that over the pieces (clipped at 0).  It lies within
        ``delta / 2 <= spacing / 2`` below the true minimum.

        Parameters
        ----------
        p0, p1 : ndarray, shape (S, 3)
            Segment end points.
        spacing : float
            Largest gap between samples (> 0).
        with_upper : bool
            Also return the smallest sampled distance of each segment (S,), an upper bound
            of its minimum: ``(lower, upper)``.

        """
        a = _as_points(p0)
        b = _as_points(p1)
        if a.shape != b.shape:
            raise ValueError(f'p0 and p1 must have the same shape, got {a.shape}, {b.shape}')
        spacing = _finite_positive(spacing, 'spacing')
        s = a.shape[0]
        if s == 0:
            return (np.zeros(0), np.zeros(0)) if with_upper else np.zeros(0)
        length = np.linalg.norm(b - a, axis=1)
        k = np.ceil(length / spacing).astype(np.int64) + 1
        delta = length / np.maximum(k - 1, 1)
        impl = kernels.compiled()
        if impl is not None:
            pts = np.empty((int(k.sum()), 3))
            a, b = kernels.c_array(a), kernels.c_array(b)
            impl.segment_points(a, b, k, pts)
            d = kernels.c_array(self.distance(pts))
            lb, ub = np.empty(s), np.empty(s)
            impl.segment_bounds(d, k, delta, lb, ub)
            return (lb, ub) if with_upper else lb
        offs = np.zeros(s + 1, dtype=np.int64)
        np.cumsum(k, out=offs[1:])
        seg = np.repeat(np.arange(s), k)
        idx = np.arange(offs[-1]) - offs[seg]
        t = idx / np.maximum(k - 1, 1)[seg]
        pts = kernels.lerp(a[seg], b[seg], t[:, None])
        d = self.distance(pts)
        pair = kernels.pair_bound(d[:-1], d[1:], delta[seg[:-1]])
        pair = np.append(pair, np.inf)
        pair[offs[1:] - 1] = np.inf                 # no pair across segment ends
        single = k == 1
        lb = np.minimum.reduceat(pair, offs[:-1])
        lb[single] = d[offs[:-1][single]]
        np.maximum(lb, 0.0, out=lb)
        if with_upper:
            return lb, np.minimum.reduceat(d, offs[:-1])
        return lb

    def replace(self, **fields: Any) -> 'Scene':
        """Return a copy with some fields replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **fields)


def _label(o: Any, index: int, kind: str) -> str:
    name = getattr(o, 'name', '')
    return f"{kind} '{name}' (#{index})" if name else f'{kind} #{index}'


# ---------------------------------------------------------------------------------------
# Files: meshes and clouds
# ---------------------------------------------------------------------------------------

def _read_stl(path: str) -> Tuple[np.ndarray, np.ndarray]:
    with open(path, 'rb') as fh:
        data = fh.read()
    head = data[:512].lstrip().lower()
    if head.startswith(b'solid') and b'facet' in data[:4096].lower():
        verts = []
        for line in data.decode('ascii', errors='replace').splitlines():
            parts = line.split()
            if parts and parts[0].lower() == 'vertex':
                verts.append([float(v) for v in parts[1:4]])
        tri = np.array(verts, dtype=np.float64).reshape(-1, 3)
    else:
        if len(data) < 84:
            raise ValueError('binary STL too short')
        n = int(np.frombuffer(data, dtype='<u4', count=1, offset=80)[0])
        rec = np.dtype([('n', '<f4', 3), ('v', '<f4', (3, 3)), ('attr', '<u2')])
        if len(data) < 84 + n * 50:
            raise ValueError('binary STL truncated')
        tri = np.frombuffer(data, dtype=rec, count=n, offset=84)['v'].reshape(-1, 3)
        tri = tri.astype(np.float64)
    if tri.shape[0] == 0 or tri.shape[0] % 3:
        raise ValueError('STL holds no complete triangles')
    verts, inv = np.unique(tri, axis=0, return_inverse=True)
    return verts, inv.reshape(-1, 3)


def _read_obj(path: str) -> Tuple[np.ndarray, np.ndarray]:
    verts: List[List[float]] = []
    faces: List[List[int]] = []
    with open(path, 'r', encoding='utf-8', errors='replace') as fh:
        for line in fh:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == 'v':
                verts.append([float(v) for v in parts[1:4]])
            elif parts[0] == 'f':
                idx = []
                for tok in parts[1:]:
                    i = int(tok.split('/')[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                for j in range(1, len(idx) - 1):       # fan triangulation of polygons
                    faces.append([idx[0], idx[j], idx[j + 1]])
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)


def load_mesh_file(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """
    Read a triangle mesh from ``.stl`` (ASCII or binary), ``.obj`` or ``.npz``.

    Returns
    -------
    vertices : ndarray, shape (V, 3)
    faces : ndarray of int, shape (F, 3)
        (``.npz`` holds the arrays ``vertices`` and ``faces``.)

    """
    ext = os.path.splitext(path)[1].lower()
    if ext == '.stl':
        return _read_stl(path)
    if ext == '.obj':
        return _read_obj(path)
    if ext == '.npz':
        with np.load(path) as z:
            return np.asarray(z['vertices'], dtype=np.float64), np.asarray(z['faces'])
    raise ValueError(f'unsupported mesh file type {ext!r} (use .stl, .obj or .npz)')


def load_cloud_file(path: str) -> np.ndarray:
    """
    Read cloud points from ``.npy`` (P, 3), ``.xyz`` (whitespace) or ``.csv`` (commas).

    Text files: the first three columns are x, y, z; a non-numeric header line and lines
    starting with ``#`` are skipped.

    Returns
    -------
    ndarray, shape (P, 3)

    """
    ext = os.path.splitext(path)[1].lower()
    if ext == '.npy':
        p = np.load(path, allow_pickle=False)
    elif ext in ('.xyz', '.csv', '.txt'):
        delim = ',' if ext == '.csv' else None
        with open(path, 'r', encoding='utf-8', errors='replace') as fh:
            lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith('#')]
        if lines:
            try:
                [float(v) for v in lines[0].replace(',', ' ').split()[:3]]
            except ValueError:
                lines = lines[1:]                     # header
        if not lines:
            return np.zeros((0, 3))
        p = np.loadtxt(lines, delimiter=delim, ndmin=2, usecols=(0, 1, 2))
    else:
        raise ValueError(f'unsupported cloud file type {ext!r} (use .npy, .xyz or .csv)')
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f'cloud must be (P, 3), got shape {p.shape}')
    return p[:, :3]


# ---------------------------------------------------------------------------------------
# YAML scene files
# ---------------------------------------------------------------------------------------

_TYPE_FIELDS = {
    'sphere': ('radius',),
    'cuboid': ('size',),
    'cylinder': ('radius', 'height'),
    'cone': ('radius', 'height'),
    'incomplete_cylinder': ('radius', 'height', 'cut'),
    'mesh': (),
    'cloud': (),
}
_OPTIONAL_FIELDS = {
    'mesh': ('vertices', 'faces', 'file'),
    'cloud': ('points', 'file', 'inflation', 'voxel_size'),
}
_COMMON_FIELDS = ('name', 'type', 'pose')
_TOP_FIELDS = ('frame_id', 'start', 'straight_length', 'goal', 'walls', 'obstacles')


class _Ctx:
    """Builds SceneError messages: '<file>: <obstacle>, field '<f>': <problem>'."""

    def __init__(self, source: str, what: str = '') -> None:
        self.source = source
        self.what = what

    def error(self, field: str, problem: str) -> SceneError:
        where = f'{self.source}: {self.what}, ' if self.what else f'{self.source}: '
        return SceneError(f"{where}field '{field}': {problem}")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _get_number(d: Dict[str, Any], key: str, ctx: _Ctx, low: str = 'positive',
                default: Any = None) -> float:
    if key not in d:
        if default is not None:
            return float(default)
        raise ctx.error(key, 'missing')
    v = d[key]
    if not _is_number(v):
        raise ctx.error(key, f'must be a number, got {v!r}')
    v = float(v)
    if not math.isfinite(v):
        raise ctx.error(key, f'must be finite, got {v!r}')
    if low == 'positive' and v <= 0.0:
        raise ctx.error(key, f'must be > 0, got {v!r}')
    if low == 'nonnegative' and v < 0.0:
        raise ctx.error(key, f'must be >= 0, got {v!r}')
    return v


def _get_vector(d: Dict[str, Any], key: str, ctx: _Ctx, n: int,
                positive: bool = False, default: Any = None) -> List[float]:
    if key not in d:
        if default is not None:
            return list(default)
        raise ctx.error(key, 'missing')
    v = d[key]
    if not isinstance(v, (list, tuple)):
        raise ctx.error(key, f'must be a list of {n} numbers, got {v!r}')
    if len(v) != n:
        raise ctx.error(key, f'must have {n} elements, got {len(v)}')
    out = []
    for i, e in enumerate(v):
        if not _is_number(e):
            raise ctx.error(key, f'element {i} must be a number, got {e!r}')
        e = float(e)
        if not math.isfinite(e):
            raise ctx.error(key, f'element {i} must be finite, got {e!r}')
        if positive and e <= 0.0:
            raise ctx.error(key, f'element {i} must be > 0, got {e!r}')
        out.append(e)
    return out


def _get_array(d: Dict[str, Any], key: str, ctx: _Ctx, integer: bool = False) -> np.ndarray:
    v = d[key]
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ctx.error(key, 'must be a list of 3-element lists of numbers') from None
    if a.size == 0:
        a = a.reshape(0, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ctx.error(key, f'must be a list of 3-element lists, got shape {a.shape}')
    if not np.all(np.isfinite(a)):
        raise ctx.error(key, 'must hold finite numbers')
    if integer:
        if not np.all(a == np.round(a)):
            raise ctx.error(key, 'must hold integer vertex indices')
        return a.astype(np.int64)
    return a


def _parse_pose(d: Dict[str, Any], ctx: _Ctx) -> Pose:
    if 'pose' not in d or d['pose'] is None:
        return Pose.identity()
    pd = d['pose']
    if not isinstance(pd, dict):
        raise ctx.error('pose', f'must be a mapping with xyz and rpy, got {pd!r}')
    unknown = set(pd) - {'xyz', 'rpy', 'quat'}
    if unknown:
        raise ctx.error('pose.' + sorted(map(str, unknown))[0], 'unknown field')
    if 'rpy' in pd and 'quat' in pd:
        raise ctx.error('pose', 'give either rpy or quat, not both')
    pctx = _PrefixCtx(ctx, 'pose.')
    xyz = _get_vector(pd, 'xyz', pctx, 3, default=[0.0, 0.0, 0.0])
    if 'quat' in pd:
        q = _get_vector(pd, 'quat', pctx, 4)
        if math.sqrt(sum(e * e for e in q)) < 1e-12:
            raise pctx.error('quat', 'must not be zero')
        return Pose.from_xyz_quat(xyz, q)
    rpy = _get_vector(pd, 'rpy', pctx, 3, default=[0.0, 0.0, 0.0])
    return Pose.from_xyz_rpy(xyz, rpy)


class _PrefixCtx(_Ctx):
    """A context whose field names get a prefix (``pose.xyz``)."""

    def __init__(self, ctx: _Ctx, prefix: str) -> None:
        super().__init__(ctx.source, ctx.what)
        self.prefix = prefix

    def error(self, field: str, problem: str) -> SceneError:
        return super().error(self.prefix + field, problem)


def _resolve(path: Any, base_dir: str, ctx: _Ctx) -> str:
    if not isinstance(path, str) or not path:
        raise ctx.error('file', f'must be a file name, got {path!r}')
    full = path if os.path.isabs(path) else os.path.join(base_dir, path)
    if not os.path.isfile(full):
        raise ctx.error('file', f'no such file {full!r}')
    return full


def _parse_obstacle(d: Any, index: int, source: str, base_dir: str) -> Any:
    if not isinstance(d, dict):
        raise _Ctx(source, f'obstacle #{index}').error('', f'must be a mapping, got {d!r}')
    name = d.get('name', '')
    if not isinstance(name, str):
        raise _Ctx(source, f'obstacle #{index}').error('name', f'must be a string, got {name!r}')
    ctx = _Ctx(source, f"obstacle '{name}' (#{index})" if name else f'obstacle #{index}')
    if 'type' not in d:
        raise ctx.error('type', 'missing')
    kind = d['type']
    if kind not in _TYPE_FIELDS:
        raise ctx.error('type', f'unknown type {kind!r} (known: {", ".join(_TYPE_FIELDS)})')
    allowed = set(_COMMON_FIELDS) | set(_TYPE_FIELDS[kind]) | set(_OPTIONAL_FIELDS.get(kind, ()))
    unknown = sorted(str(k) for k in d if k not in allowed)
    if unknown:
        raise ctx.error(unknown[0], f'unknown field for type {kind!r}')
    pose = _parse_pose(d, ctx)
    if kind == 'sphere':
        return Sphere(radius=_get_number(d, 'radius', ctx), pose=pose, name=name)
    if kind == 'cuboid':
        return Cuboid(size=tuple(_get_vector(d, 'size', ctx, 3, positive=True)), pose=pose,
                      name=name)
    if kind in ('cylinder', 'cone'):
        cls = Cylinder if kind == 'cylinder' else Cone
        return cls(radius=_get_number(d, 'radius', ctx), height=_get_number(d, 'height', ctx),
                   pose=pose, name=name)
    if kind == 'incomplete_cylinder':
        r = _get_number(d, 'radius', ctx)
        h = _get_number(d, 'height', ctx)
        a = _get_number(d, 'cut', ctx, low='nonnegative')
        if a >= r:
            raise ctx.error('cut', f'must be smaller than radius ({r!r}), got {a!r}')
        return IncompleteCylinder(radius=r, height=h, cut=a, pose=pose, name=name)
    if kind == 'mesh':
        if 'file' in d:
            if 'vertices' in d or 'faces' in d:
                raise ctx.error('file', 'give either file or vertices/faces, not both')
            full = _resolve(d['file'], base_dir, ctx)
            try:
                v, f = load_mesh_file(full)
            except (OSError, ValueError, KeyError, IndexError) as exc:
                raise ctx.error('file', f'cannot read mesh {full!r}: {exc}') from None
        else:
            for key in ('vertices', 'faces'):
                if key not in d:
                    raise ctx.error(key, 'missing (or give file)')
            v = _get_array(d, 'vertices', ctx)
            f = _get_array(d, 'faces', ctx, integer=True)
        try:
            return TriangleMesh(vertices=v, faces=f, pose=pose, name=name)
        except ValueError as exc:
            raise ctx.error('file' if 'file' in d else 'faces', str(exc)) from None
    # cloud
    if 'file' in d:
        if 'points' in d:
            raise ctx.error('file', 'give either file or points, not both')
        full = _resolve(d['file'], base_dir, ctx)
        try:
            pts = load_cloud_file(full)
        except (OSError, ValueError) as exc:
            raise ctx.error('file', f'cannot read cloud {full!r}: {exc}') from None
        if not np.all(np.isfinite(pts)):
            raise ctx.error('file', f'cloud {full!r} holds non-finite points')
    elif 'points' in d:
        pts = _get_array(d, 'points', ctx)
    else:
        raise ctx.error('points', 'missing (or give file)')
    infl = _get_number(d, 'inflation', ctx, low='nonnegative', default=0.0)
    vox = _get_number(d, 'voxel_size', ctx, low='nonnegative', default=0.0)
    return PointCloud(points=pts, inflation=infl, voxel_size=vox, pose=pose, name=name)


def _parse_wall(d: Any, index: int, source: str) -> HalfSpace:
    if not isinstance(d, dict):
        raise _Ctx(source, f'wall #{index}').error('', f'must be a mapping, got {d!r}')
    name = d.get('name', '')
    if not isinstance(name, str):
        raise _Ctx(source, f'wall #{index}').error('name', f'must be a string, got {name!r}')
    ctx = _Ctx(source, f"wall '{name}' (#{index})" if name else f'wall #{index}')
    unknown = sorted(str(k) for k in d if k not in ('name', 'point', 'normal'))
    if unknown:
        raise ctx.error(unknown[0], 'unknown field')
    q = _get_vector(d, 'point', ctx, 3)
    n = _get_vector(d, 'normal', ctx, 3)
    if math.sqrt(sum(e * e for e in n)) < 1e-12:
        raise ctx.error('normal', 'must not be zero')
    return HalfSpace(point=q, normal=n, name=name)


def scene_from_dict(data: Any, source: str = '<dict>',
                    base_dir: Optional[str] = None) -> Scene:
    """
    Build a :class:`Scene` from the parsed YAML mapping (format: docs/scene_format.md).

    Parameters
    ----------
    data : dict
        Top-level mapping: ``frame_id``, ``start``, ``straight_length``, ``goal``, ``walls``,
        ``obstacles``.
    source : str
        Named in error messages and kept in ``Scene.source``.
    base_dir : str, optional
        Folder against which relative ``file:`` paths are resolved (default: the folder of
        ``source`` when it is a file, else the working directory).

    Raises
    ------
    SceneError
        With a message naming the source, the obstacle (name or index) and the field.

    Warns
    -----
    UserWarning
        For each entry of ``Scene.warnings`` (start or goal overlapping an obstacle, ...).

    """
    ctx = _Ctx(source)
    if not isinstance(data, dict):
        raise SceneError(f'{source}: the top level must be a mapping, got '
                         f'{type(data).__name__}')
    unknown = sorted(str(k) for k in data if k not in _TOP_FIELDS)
    if unknown:
        raise ctx.error(unknown[0], 'unknown top-level field')
    if base_dir is None:
        base_dir = os.path.dirname(os.path.abspath(source)) if os.path.isfile(source) else '.'
    frame_id = data.get('frame_id', 'world')
    if not isinstance(frame_id, str) or not frame_id:
        raise ctx.error('frame_id', f'must be a non-empty string, got {frame_id!r}')
    start = _get_vector(data, 'start', ctx, 3)
    goal = _get_vector(data, 'goal', ctx, 3)
    straight = _get_number(data, 'straight_length', ctx, low='nonnegative')
    walls_in = data.get('walls') or []
    obs_in = data.get('obstacles') or []
    if not isinstance(walls_in, list):
        raise ctx.error('walls', f'must be a list, got {type(walls_in).__name__}')
    if not isinstance(obs_in, list):
        raise ctx.error('obstacles', f'must be a list, got {type(obs_in).__name__}')
    walls = [_parse_wall(w, i, source) for i, w in enumerate(walls_in)]
    obstacles = [_parse_obstacle(o, i, source, base_dir) for i, o in enumerate(obs_in)]
    seen: Dict[str, int] = {}
    for i, o in enumerate(obstacles + walls):
        if o.name:
            if o.name in seen:
                kind = 'obstacle' if i < len(obstacles) else 'wall'
                j = i if i < len(obstacles) else i - len(obstacles)
                raise _Ctx(source, f"{kind} '{o.name}' (#{j})").error(
                    'name', 'duplicate name')
            seen[o.name] = i
    scene = Scene(obstacles=tuple(obstacles), walls=tuple(walls), start=start,
                  straight_length=straight, goal=goal, frame_id=frame_id, source=source)
    for w in scene.warnings:
        _warnings.warn(w, UserWarning, stacklevel=2)
    return scene


def load_scene(path: str) -> Scene:
    """
    Load a YAML scene file (format: docs/scene_format.md).

    Relative ``file:`` entries of meshes and clouds are resolved against the folder of
    ``path``.

    Raises
    ------
    SceneError
        The file cannot be read or parsed, or it describes an invalid scene; the message
        names the file, the obstacle and the field.

    """
    path = os.fspath(path)
    try:
        with open(path, 'r', encoding='utf-8') as fh:
            text = fh.read()
    except OSError as exc:
        raise SceneError(f'{path}: cannot read the scene file: {exc.strerror or exc}') from None
    except UnicodeDecodeError as exc:
        raise SceneError(f'{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason})') \
            from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneError(f'{path}: invalid YAML: {exc}') from None
    except ValueError as exc:   # PyYAML's scanner: an escape "\U..." beyond Unicode
        raise SceneError(f'{path}: invalid YAML: {exc}') from None
    return scene_from_dict(data, source=path,
                           base_dir=os.path.dirname(os.path.abspath(path)))


def _pose_dict(pose: Pose) -> Dict[str, List[float]]:
    return {'xyz': [float(v) for v in pose.translation],
            'rpy': [float(v) for v in pose.to_rpy()]}


def scene_to_dict(scene: Scene) -> Dict[str, Any]:
    """
    Return the YAML-ready mapping of ``scene`` (``scene_from_dict`` rebuilds it).

    Meshes and clouds are written inline (vertices/faces, points as given in their frame).
    """
    obs: List[Dict[str, Any]] = []
    for o in scene.obstacles:
        d: Dict[str, Any] = {}
        if o.name:
            d['name'] = o.name
        if isinstance(o, Sphere):
            d.update(type='sphere', radius=o.radius)
        elif isinstance(o, Cuboid):
            d.update(type='cuboid', size=list(o.size))
        elif isinstance(o, Cylinder):
            d.update(type='cylinder', radius=o.radius, height=o.height)
        elif isinstance(o, Cone):
            d.update(type='cone', radius=o.radius, height=o.height)
        elif isinstance(o, IncompleteCylinder):
            d.update(type='incomplete_cylinder', radius=o.radius, height=o.height, cut=o.cut)
        elif isinstance(o, TriangleMesh):
            d.update(type='mesh', vertices=o.vertices.tolist(), faces=o.faces.tolist())
        elif isinstance(o, PointCloud):
            d.update(type='cloud', points=o.points.tolist(), inflation=o.inflation,
                     voxel_size=o.voxel_size)
        else:
            raise ValueError(f'cannot write obstacle of type {type(o).__name__}')
        d['pose'] = _pose_dict(o.pose)
        obs.append(d)
    walls = []
    for w in scene.walls:
        wd: Dict[str, Any] = {'name': w.name} if w.name else {}
        wd.update(point=[float(v) for v in w.point], normal=[float(v) for v in w.normal])
        walls.append(wd)
    return {
        'frame_id': scene.frame_id,
        'start': [float(v) for v in scene.start],
        'straight_length': float(scene.straight_length),
        'goal': [float(v) for v in scene.goal],
        'walls': walls,
        'obstacles': obs,
    }

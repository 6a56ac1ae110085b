"""
Follow-the-leader motion of the hyper-redundant arm along a polyline path.

Model (docs/interface.md, "The manipulator model"; paper Section II.A, Eq. 1)
-------------------------------------------------------------------------------
* N links of length L. Joint 0 sits on the platform, which runs on a rail along +X through
  the start point; joints 1..N are the link ends, joint N is the tip.
* The path (K, 3) starts at the start point. Internally a straight run of length N*L is
  prepended behind the start along -X, so that at feed 0 the arm lies straight along +X
  behind the start with the tip on the start point, and every joint is on the (extended)
  path from the first instant.
* ``feed`` is the travel of the platform from that initial pose: joint 0 is at
  ``start + (feed - N*L) e_x`` (``base_x = start_x + feed - N*L``). Joint i+1 is where the
  sphere of radius L about joint i *first* meets the path further on (beyond joint i's
  path parameter). For a polyline this is exact: the first vertex beyond joint i that lies
  at distance >= L from it ends the segment holding the crossing (a segment whose two ends
  are inside the ball stays inside it), and the crossing is the larger root of the
  quadratic ``|a + t u - J|^2 = L^2`` on that segment.
* The motion ends at ``feed_end``, the first feed at which the tip's path parameter reaches
  the goal (the end of the path), found by Brent's method to 1e-13. The prepended run
  makes every feed in [0, feed_end] well defined: the tip parameter is >= feed + N*L (arc
  >= chord), so ``feed_end <= P_long`` and no joint ever runs off the end of the path.
* Platform: joint 0 stays on its rail. The path is followed exactly while joint 0 is still on
  the path's own straight run along +X (length ``straight_run``, measured on the path).
  ``platform_ok`` says that the platform never goes beyond its straight feed:
  ``feed_end - N*L <= min(straight_length, straight_run)`` (joint 0's x is monotone in the
  feed, so its final position is its farthest). When this fails, joint 0 keeps moving along
  the rail off the path and the search for joint 1 starts at the end of the straight run:
  the configuration is then a best effort (reported, not exact follow-the-leader).
* Frames by Eq. 1: ``R_0 = I`` (platform axis +X), ``R_i = R_{i-1} Rz(alpha_i) Ry(theta_i)``
  with ``R_i e_x`` the unit axis of link i (joint i-1 to joint i). In frame i-1 the link
  axis is ``u = (cos a cos t, sin a cos t, -sin t)``, hence ``theta = atan2(-u_z,
  hypot(u_x, u_y))`` and ``alpha = atan2(u_y, u_x)`` (alpha = 0 at the singular
  theta = +-90 deg). The deflection psi_i is the angle between link i and link i-1 (link 0
  is +X): ``cos psi_i = cos alpha_i cos theta_i``.
* Sampling of the motion: a uniform feed grid, plus the *event* feeds at which a joint
  passes a path vertex (psi is smooth between events and has its kinks, hence most of its
  peaks, at events; located by one vectorized regula-falsi step after interpolation), plus
  a local refinement around the largest local maxima of max_i psi_i. The samples are sorted
  and define the setpoints of the motion (not uniformly spaced).
* Whole-body clearance (beyond the paper): a guaranteed lower bound of the distance from
  every link segment to the obstacles over the whole continuous motion; see
  :func:`body_clearance`.
"""

import dataclasses
import math
from typing import Any, List, Optional, Sequence, Tuple

from mpemda_ros import kernels
import numpy as np

_E_X = np.array([1.0, 0.0, 0.0])
_DUP_TOL = 1e-12     # consecutive vertices closer than this are merged
_RAY_TOL = 1e-9      # tolerance of "on the +X ray through the start"


@dataclasses.dataclass(frozen=True)
class ArmModel:
    """Geometry of the arm: ``num_links`` links of length ``link_length``."""

    num_links: int = 8
    link_length: float = 2.0

    def __post_init__(self) -> None:
        if isinstance(self.num_links, bool) or int(self.num_links) != self.num_links \
                or self.num_links < 1:
            raise ValueError(f'num_links must be an integer >= 1, got {self.num_links!r}')
        if not (math.isfinite(self.link_length) and self.link_length > 0):
            raise ValueError(f'link_length must be finite and > 0, got {self.link_length!r}')

    @property
    def arm_length(self) -> float:
        """Return N*L, the length of the straight arm."""
        return self.num_links * self.link_length


def _as_points(array: Any, name: str, min_rows: int = 1) -> np.ndarray:
    arr = np.asarray(array, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < min_rows:
        raise ValueError(f'{name} must have shape (K, 3) with K >= {min_rows}, '
                         f'got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{name} contains non-finite values')
    return arr


class _ExtendedPath:
    """
    The path with the straight run of length N*L prepended behind the start (-X).

    A sentinel vertex far beyond the goal continues the last segment straight (the chain
    past the goal), so that the search for the next joint always ends on a vertex and the
    per-joint step has no special cases.
    """

    def __init__(self, path: Any, arm: ArmModel) -> None:
        pts = _as_points(path, 'path', 2)
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > _DUP_TOL
        pts = pts[keep]
        if len(pts) < 2:
            raise ValueError('path must contain at least two distinct points')
        self.start = pts[0].copy()
        self.goal = pts[-1].copy()
        self.arm = arm
        nl = arm.arm_length
        self.vertices = np.vstack([self.start - nl * _E_X, pts])          # (K, 3)
        seg = np.diff(self.vertices, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)                           # (K-1,)
        self.seg_dir = seg / self.seg_len[:, None]                           # (K-1, 3)
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])          # (K,)
        self.total = float(self.cum[-1])
        self.path_length = self.total - nl                                   # P_long
        # Straight run of the path itself along +X from the start (joint 0's rail on path).
        rel = pts - self.start
        on_ray = (np.hypot(rel[:, 1], rel[:, 2]) <= _RAY_TOL) & (rel[:, 0] >= -_RAY_TOL)
        run = 0.0
        for i in range(1, len(pts)):   # short walk over the leading vertices only
            if not on_ray[i] or rel[i, 0] < run:
                break
            run = float(rel[i, 0])
        self.straight_run = run
        # Sentinel: the last segment continued far beyond the goal (farther than any joint
        # can get from it), so that a vertex at distance >= L always exists ahead.
        far = self.total + 2.0 * nl + 10.0 * arm.link_length
        sentinel = self.goal + far * self.seg_dir[-1]
        verts = np.vstack([self.vertices, sentinel])                          # (K+1, 3)
        dirs = np.vstack([self.seg_dir, self.seg_dir[-1]])
        lens = np.append(self.seg_len, far)
        cum = np.append(self.cum, self.total + far)
        self._segdata = np.hstack([verts[:-1], dirs, lens[:, None], cum[:-1, None]])
        # The vectorized chain works on contiguous 1-D coordinate arrays (a numpy call on
        # F values costs about as much as one on F x 3, and far less than a strided one).
        self._verts = np.ascontiguousarray(verts.T)                           # (3, K+1)
        self._segs = np.ascontiguousarray(self._segdata.T)                    # (8, K)
        self._vx, self._vy, self._vz = self._verts                            # (K+1,) each
        self._sx, self._sy, self._sz, self._ux, self._uy, self._uz, self._slen, \
            self._scum = self._segs                                           # (K,) each
        # The vertices less than L of arc length beyond a joint on the path are inside its
        # ball (chord <= arc): the search starts at the first vertex at least ``_skip`` of
        # arc beyond it. The margin covers rounding and joint 0's offset from the path
        # within the ray tolerance.
        self._cum_ext = cum                                                   # (K+1,)
        self._skip = arm.link_length * (1.0 - 1e-6)
        # The scalar chain of the root finder (kernels.chain_params, chain_back): arrays
        # for the compiled run, Python lists for the Python one (faster there).
        self._rows = (verts, dirs, lens, cum)
        self._v = verts.tolist()
        self._d = dirs.tolist()
        self._len = lens.tolist()
        self._cum = cum.tolist()

    # -- vectorized chain -------------------------------------------------------------
    def _step(self, m: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) \
            -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Return segment, s_next and x, y, z (F,) of the joints after the joints x, y, z.

        ``m`` (F,) int is the first vertex that may end the next joint's segment: beyond
        the current joint's segment and not beyond the first vertex at distance >= L (see
        :meth:`_start`); it is advanced in place. The segment is the one ending at the
        first vertex at distance >= L from ``m`` on (the sentinel always is), the joint the
        larger root of ``|a + t u - J|^2 = L^2`` on it. Only the rows that miss are tested
        again, one vertex further each time.
        """
        l2 = self.arm.link_length ** 2
        impl = kernels.compiled()
        if impl is not None:
            out = np.empty((4, len(m)))
            x, y, z = (kernels.c_array(v) for v in (x, y, z))   # the one signature
            impl.follow_step(m, x, y, z, self._verts, self._segs, l2, out)
            return m - 1, out[0], out[1], out[2], out[3]
        vx, vy, vz = self._vx, self._vy, self._vz
        miss = kernels.inside_ball(vx[m], vy[m], vz[m], x, y, z, l2).nonzero()[0]
        while miss.size:   # one or two vertex steps on a few rows (the sentinel is a hit)
            mm = m[miss] + 1
            m[miss] = mm
            miss = miss[kernels.inside_ball(vx[mm], vy[mm], vz[mm], x[miss], y[miss],
                                            z[miss], l2)]
        seg = m - 1
        ax, ay, az = self._sx[seg], self._sy[seg], self._sz[seg]
        ux, uy, uz = self._ux[seg], self._uy[seg], self._uz[seg]
        t = kernels.chord_root(ax, ay, az, ux, uy, uz, self._slen[seg], x, y, z, l2)
        return seg, self._scum[seg] + t, ax + t * ux, ay + t * uy, az + t * uz

    def _start(self, s: np.ndarray) -> np.ndarray:
        """
        Return the first vertex (F,) int at least ``_skip`` of arc beyond s (F,).

        For joints on the path at the parameters s: the vertices before it are inside the
        ball (chord <= arc), and it lies beyond the joint's segment.
        """
        return kernels.search_left(self._cum_ext, s + self._skip)

    def next_joint(self, s: np.ndarray, joint: np.ndarray) \
            -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (segment (F,), s_next (F,), joint_next (F, 3)) of the next joint.

        ``joint`` (F, 3) lies on the path at the parameters ``s`` (F,); the next joint is
        where the L-sphere about it first meets the path beyond: on the segment ending at
        the first vertex beyond the joint's segment at distance >= L (the vertices less
        than L of arc length beyond it are skipped: chord <= arc). Beyond the goal the path
        is continued straight along its last segment.
        """
        seg, s1, x, y, z = self._step(self._start(s), joint[:, 0], joint[:, 1], joint[:, 2])
        out = np.empty((len(s1), 3))
        out[:, 0], out[:, 1], out[:, 2] = x, y, z
        return seg, s1, out

    def chain(self, feeds: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return path parameters (F, N+1) and joint positions (F, N+1, 3) at the feeds.

        Beyond the goal the path is continued straight along its last segment.
        """
        n, nl = self.arm.num_links, self.arm.arm_length
        nf = len(feeds)
        joints = np.empty((nf, n + 1, 3))
        params = np.empty((nf, n + 1))
        x = feeds - nl
        x += self.start[0]
        y, z = np.full(nf, self.start[1]), np.full(nf, self.start[2])
        s = np.minimum(feeds, nl + self.straight_run)
        m = self._start(s)
        off = feeds > nl + self.straight_run
        if off.any():   # joint 0 has left the path: no arc-length skip for it
            m[off] = np.searchsorted(self.cum[1:-1], s[off], side='right') + 1
        params[:, 0], joints[:, 0, 0], joints[:, 0, 1], joints[:, 0, 2] = s, x, y, z
        impl = kernels.compiled()
        if impl is not None:    # the same steps, every link in one call
            impl.follow_chain(m, x, y, z, self._verts, self._segs, self._cum_ext, self._skip,
                              self.arm.link_length ** 2, params, joints, np.empty((4, nf)))
            return params, joints
        for i in range(1, n + 1):   # loop over the N links only
            _, s, x, y, z = self._step(m, x, y, z)
            params[:, i], joints[:, i, 0], joints[:, i, 1], joints[:, i, 2] = s, x, y, z
            m = self._start(s)
        return params, joints

    # -- scalar chain (fast for the root finder) ---------------------------------------
    def tip_param(self, feed: float) -> float:
        """
        Return the tip's path parameter at one feed (the scalar chain of :meth:`params_at`).

        Same construction as :meth:`chain`, for the root finder of ``feed_end``.
        """
        return self.params_at(feed)[-1]

    def params_at(self, feed: float) -> List[float]:
        """
        Return the path parameters of joints 0..N at one feed (:func:`kernels.chain_params`).

        Same construction as :meth:`chain` (one feed, no numpy overhead).
        """
        arm = self.arm
        impl = kernels.compiled()
        if impl is not None:
            out = np.empty(arm.num_links + 1)
            impl.chain_params(float(feed), arm.arm_length, arm.link_length ** 2,
                              self.straight_run, self._skip, *self._rows, out)
            return out.tolist()
        params = [0.0] * (arm.num_links + 1)
        kernels.chain_params(float(feed), arm.arm_length, arm.link_length ** 2,
                             self.straight_run, self._skip, self._v, self._d, self._len,
                             self._cum, params)
        return params

    def rail_feed_at_goal(self) -> Optional[float]:
        """
        Return the feed at which the tip reaches the goal, by the chain run backward.

        While joint 0 rides its rail (the straight run behind and beyond the start, where
        its path parameter is the feed), joint i is ``n(s_{i-1})`` and the tip ``n^N(feed)``
        (see :mod:`mpemda_ros.sweep`). Backward from the goal, each joint's parameter is
        the last crossing of the sphere of radius L about the next joint before it: the
        first vertex behind at distance >= L, then the smaller root of the quadratic on
        the segment from it (:func:`kernels.chain_back`). N such steps give the feed in
        closed form; it is returned only when joint 0 lands on its rail and the forward
        chain from it (:meth:`params_at`) reaches the goal to 1e-12 (a hairpin, where the
        crossing behind is not the joint whose sphere is met first, fails that test). None
        otherwise: the caller then uses the root finder.
        """
        arm = self.arm
        impl = kernels.compiled()
        verts, dirs, _, cum = self._rows if impl is not None else (self._v, self._d, None,
                                                                   self._cum)
        feed = (impl or kernels).chain_back(self.total, arm.num_links, arm.link_length ** 2,
                                            verts, dirs, cum)
        if not 0.0 <= feed <= arm.arm_length + self.straight_run:
            return None         # (-1: the chain does not fit behind the goal)
        if abs(self.params_at(feed)[-1] - self.total) > 1e-12 * max(1.0, self.total):
            return None
        return float(feed)


def _as_feeds(feeds: Any) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(feeds, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f'feeds must have shape (F,), got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError('feeds contain non-finite values')
    if np.any(arr < 0):
        raise ValueError('feeds must be >= 0 (feed 0 is the arm straight behind the start)')
    return arr


def joint_positions(path: Any, feeds: Any, arm: ArmModel = ArmModel()) -> np.ndarray:
    """
    Return the joint positions of the follow-the-leader arm at the given feeds.

    Parameters
    ----------
    path : array_like, shape (K, 3)
        Polyline from the start point to the goal (the straight run behind the start along
        -X is prepended internally).
    feeds : array_like, shape (F,)
        Platform travel from the initial pose (arm straight along +X behind the start);
        joint 0 is at ``start + (feed - N*L) e_x``. Feeds beyond ``feed_end`` (tip past the
        goal) are accepted as long as the chain still meets the path.
    arm : ArmModel
        Number and length of the links.

    Returns
    -------
    ndarray, shape (F, N+1, 3)
        Joint 0 (platform) to joint N (tip).

    """
    ext = _ExtendedPath(path, arm)
    return ext.chain(_as_feeds(feeds))[1]


def _as_joints(joints: Any) -> np.ndarray:
    arr = np.asarray(joints, dtype=float)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[1] < 2:
        raise ValueError(f'joints must have shape (F, N+1, 3) with N >= 1, got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError('joints contain non-finite values')
    return arr


def _link_axes(joints: np.ndarray) -> np.ndarray:
    d = np.diff(joints, axis=1)
    n = np.linalg.norm(d, axis=2, keepdims=True)
    if np.any(n <= 0):
        raise ValueError('two consecutive joints coincide: link axis undefined')
    return d / n


def joint_rotation(alpha: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Return Rz(alpha) Ry(theta), shape alpha.shape + (3, 3) (rotation part of Eq. 1)."""
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    z = np.zeros_like(ca)
    return np.stack([np.stack([ca * ct, -sa, ca * st], -1),
                     np.stack([sa * ct, ca, sa * st], -1),
                     np.stack([-st, z, ct], -1)], -2)


def _frames(joints: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Return alpha, theta, psi (F, N) by Eq. 1, carrying the frame axes as columns.

    With ``u = R_{i-1}^T d_i``: ``cos a = u_x / rho``, ``sin a = u_y / rho``,
    ``cos t = rho``, ``sin t = -u_z`` (``rho = hypot(u_x, u_y)``), and the columns of
    ``R_i = R_{i-1} Rz(a) Ry(t)`` are ``x_i = d_i``, ``y_i = -sin a x + cos a y``,
    ``z_i = sin t (cos a x + sin a y) + cos t z`` (no trigonometric calls in the loop; the
    angles are taken from all the ``u`` at once afterwards). The rules are
    :func:`mpemda_ros.kernels.frame_cos_sin` and :func:`~mpemda_ros.kernels.frame_axes`:
    compiled, :func:`~mpemda_ros.kernels.motion_frames` runs them for every sample and
    link in one call; else here, one link at a time on all samples.
    """
    impl = kernels.compiled()
    if impl is not None:
        u = np.empty((4, joints.shape[0], joints.shape[1] - 1))     # u_x, u_y, u_z, rho
        if not impl.motion_frames(kernels.c_array(joints), u):
            raise ValueError('two consecutive joints coincide: link axis undefined')
        return _angles(*u)
    ux, uy, uz, rho = _frame_axes(joints)
    return tuple(np.ascontiguousarray(a.T) for a in _angles(ux, uy, uz, rho))


def _frame_axes(joints: np.ndarray) -> Tuple[np.ndarray, ...]:
    """
    Return u_x, u_y, u_z and rho (N, F) of joints (F, N+1, 3): the numpy run of the frames.

    ``u_x = d_{i-1} . d_i`` is taken for all links at once; the loop carries y and z as
    (3, F) arrays (components first: contiguous rows, several times faster than (F, 3)).
    """
    jt = np.ascontiguousarray(joints.transpose(2, 1, 0))          # (3, N+1, F)
    d = jt[:, 1:] - jt[:, :-1]                                    # (3, N, F)
    norm = np.sqrt(kernels.dot3(d[0], d[1], d[2], d[0], d[1], d[2]))   # (N, F)
    if np.any(norm <= 0):
        raise ValueError('two consecutive joints coincide: link axis undefined')
    d /= norm
    n, nf = norm.shape
    u = np.empty((3, n, nf))
    u[0, 0] = d[0, 0]                                             # x_0 = e_x
    u[0, 1:] = kernels.dot3(d[0, 1:], d[1, 1:], d[2, 1:], d[0, :-1], d[1, :-1], d[2, :-1])
    rho = np.empty((n, nf))
    x = np.zeros((3, nf))
    y = np.zeros((3, nf))
    z = np.zeros((3, nf))
    x[0], y[1], z[2] = 1.0, 1.0, 1.0                              # R_0 = I
    for i in range(n):   # loop over the links only
        di = d[:, i]
        ux = u[0, i]
        uy = u[1, i] = kernels.dot3(y[0], y[1], y[2], di[0], di[1], di[2])
        uz = u[2, i] = kernels.dot3(z[0], z[1], z[2], di[0], di[1], di[2])
        r = rho[i] = kernels.unit_hypot(ux, uy)
        with np.errstate(divide='ignore', invalid='ignore'):   # rho = 0: alpha = 0
            ca, sa = kernels.frame_cos_sin(ux, uy, r)
        for k in range(3):
            y[k], z[k] = kernels.frame_axes(x[k], y[k], z[k], ca, sa, r, uz)
        x = di
    return u[0], u[1], u[2], rho


def _angles(ux: np.ndarray, uy: np.ndarray, uz: np.ndarray, rho: np.ndarray
            ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return alpha, theta, psi of the link axes u in their frames i-1 (rho = |u_x, u_y|)."""
    theta = np.arctan2(-uz, rho)
    alpha = np.arctan2(uy, ux)
    # cos psi = cos a cos t = u_x; the sine without the underflow guard (error < 1e-140).
    psi = np.arctan2(np.sqrt(uy * uy + uz * uz), ux)
    return alpha, theta, psi


def yaw_pitch(joints: Any) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the yaw and pitch angles of every link by Eq. 1.

    ``R_0 = I``, ``R_i = R_{i-1} Rz(alpha_i) Ry(theta_i)``, ``R_i e_x`` = unit axis of
    link i (joint i-1 to joint i). The angles of link i are read from its axis in frame
    i-1, ``u = (cos a cos t, sin a cos t, -sin t)``.

    Parameters
    ----------
    joints : array_like, shape (F, N+1, 3)
        Joint positions, joint 0 (platform) to joint N (tip), of F poses.

    Returns
    -------
    alpha, theta : ndarray, shape (F, N)
        Radians; theta in [-pi/2, pi/2], alpha in (-pi, pi] (0 where theta = +-pi/2).

    """
    alpha, theta, _ = _frames(_as_joints(joints))
    return alpha, theta


def deflection_angles(joints: Any) -> np.ndarray:
    """
    Return psi_i, the angle between link i and link i-1 (link 0 = +X), radians.

    Parameters
    ----------
    joints : array_like, shape (F, N+1, 3)
        Joint positions, joint 0 (platform) to joint N (tip), of F poses.

    Returns
    -------
    ndarray, shape (F, N)

    """
    axes = _link_axes(_as_joints(joints))
    prev = np.concatenate([np.broadcast_to(_E_X, axes[:, :1].shape), axes[:, :-1]], axis=1)
    cross = np.linalg.norm(np.cross(prev, axes), axis=2)
    return np.arctan2(cross, np.einsum('fij,fij->fi', prev, axes))   # accurate at 0 and pi


def forward_kinematics(base_x: Any, alpha: Any, theta: Any, link_length: float = 2.0,
                       start: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """
    Return the joint positions from the platform position and the joint angles (Eq. 1).

    Parameters
    ----------
    base_x : array_like, shape (F,)
        x coordinate of joint 0 (the platform rides the rail through ``start`` along +X).
    alpha, theta : array_like, shape (F, N)
        Yaw and pitch of every link, radians.
    link_length : float
        L, the length of every link.
    start : array_like, shape (3,)
        The start point: joint 0 takes its y and z (and ``base_x`` as x).

    Returns
    -------
    ndarray, shape (F, N+1, 3)

    """
    bx = np.atleast_1d(np.asarray(base_x, dtype=float))
    a = np.atleast_2d(np.asarray(alpha, dtype=float))
    t = np.atleast_2d(np.asarray(theta, dtype=float))
    st = np.asarray(start, dtype=float)
    if bx.ndim != 1 or a.shape != t.shape or a.shape[0] != bx.shape[0] or st.shape != (3,):
        raise ValueError(f'shapes: base_x (F,), alpha and theta (F, N), start (3,); got '
                         f'{bx.shape}, {a.shape}, {t.shape}, {st.shape}')
    if not (np.all(np.isfinite(bx)) and np.all(np.isfinite(a)) and np.all(np.isfinite(t))
            and np.all(np.isfinite(st)) and math.isfinite(link_length) and link_length > 0):
        raise ValueError('non-finite input or link_length <= 0')
    nf, n = a.shape
    out = np.empty((nf, n + 1, 3))
    out[:, 0] = st
    out[:, 0, 0] = bx
    rot = np.broadcast_to(np.eye(3), (nf, 3, 3))
    for i in range(n):
        rot = rot @ joint_rotation(a[:, i], t[:, i])
        out[:, i + 1] = out[:, i] + link_length * rot[:, :, 0]
    return out


def joint_names(num_links: int) -> List[str]:
    """Return ``['base_feed', 'link1_yaw', 'link1_pitch', ..., 'linkN_pitch']``."""
    names = ['base_feed']
    for i in range(1, num_links + 1):
        names += [f'link{i}_yaw', f'link{i}_pitch']
    return names


@dataclasses.dataclass
class Motion:
    """
    The sampled follow-the-leader motion from the straight arm to the tip on the goal.

    Attributes
    ----------
    feeds : ndarray (F,)
        Platform travel from the initial pose, sorted, from 0 to ``feed_end``.
    base_x : ndarray (F,)
        x coordinate of joint 0.
    joints : ndarray (F, N+1, 3)
    params : ndarray (F, N+1)
        Path parameter (arc length on the extended path, 0 at ``start - N*L e_x``) of every
        joint (joint 0: where the search for joint 1 starts).
    alpha, theta : ndarray (F, N)
        Eq. 1 yaw and pitch, radians.
    psi : ndarray (F, N)
        Deflection angles, radians (column i is link i+1; column 0 is link 1 against +X).
    max_psi_deg : float
    max_psi_index : tuple of int
        (feed index, column of psi) of the maximum.
    max_psi_feed : float
    max_psi_joint : ndarray (3,)
        Position of the joint where the maximum occurs (joint ``column``, between links
        column and column+1, link 0 being the platform).
    platform_ok : bool
        The platform stays within its straight feed (see module docstring).
    min_body_clearance : float
        Guaranteed lower bound of the link-to-obstacle distance (nan without a scene).
    feed_end : float
    straight_run : float
        Length of the path's own straight run along +X from the start.
    platform_travel : float
        ``feed_end - N*L``: how far joint 0 moves beyond the start point.
    tip_error : float
        Distance of the tip from the goal at ``feed_end`` (0 up to rounding, unless the
        motion jumps there).
    continuous : bool
        False when the follow-the-leader motion jumps: where the path comes back to within
        L of a joint (a hairpin), the first meeting of the sphere can leap forward along
        the path. Detected as ``tip_error >`` :data:`TIP_TOLERANCE` or a joint travelling more than
        ``5 * feed_step`` along the path between two consecutive samples.

    """

    feeds: np.ndarray
    base_x: np.ndarray
    joints: np.ndarray
    params: np.ndarray
    alpha: np.ndarray
    theta: np.ndarray
    psi: np.ndarray
    max_psi_deg: float
    max_psi_index: Tuple[int, int]
    max_psi_feed: float
    max_psi_joint: np.ndarray
    platform_ok: bool
    min_body_clearance: float
    feed_end: float
    straight_run: float
    platform_travel: float
    tip_error: float = 0.0
    continuous: bool = True

    @property
    def num_links(self) -> int:
        """Return N."""
        return self.psi.shape[1]

    @property
    def joint_names(self) -> List[str]:
        """Return the trajectory joint names (``base_feed``, ``link1_yaw``, ...)."""
        return joint_names(self.num_links)

    @property
    def positions(self) -> np.ndarray:
        """Return the setpoints (F, 1+2N) in the order of :attr:`joint_names`."""
        out = np.empty((len(self.feeds), 1 + 2 * self.num_links))
        out[:, 0] = self.base_x
        out[:, 1::2] = self.alpha
        out[:, 2::2] = self.theta
        return out

    @property
    def max_psi_time_fraction(self) -> float:
        """Return ``max_psi_feed / feed_end`` (when in the motion the maximum occurs)."""
        return self.max_psi_feed / self.feed_end if self.feed_end > 0 else 0.0

    def time_from_start(self, feed_speed: float) -> np.ndarray:
        """Return the time of every setpoint, ``feeds / feed_speed`` (F,), seconds."""
        if not (math.isfinite(feed_speed) and feed_speed > 0):
            raise ValueError(f'feed_speed must be finite and > 0, got {feed_speed!r}')
        return self.feeds / feed_speed


def _merge(parts: List[Tuple[np.ndarray, ...]], feed_end: float) -> Tuple[np.ndarray, ...]:
    """
    Return the samples of all parts sorted by feed, in [0, feed_end], finite, distinct.

    Every part is ``(feeds (S,), params (S, N+1), *rows)``, the rows holding one entry per
    sample (joints (S, N+1, 3), peak keys (S,)); returns ``(feeds, params, *rows)``. Of
    equal feeds (within 1e-12) the first, in the order of the parts, is kept.
    """
    feeds = np.concatenate([p[0] for p in parts])
    order = np.argsort(feeds, kind='stable')
    feeds = feeds[order]
    keep = np.concatenate([np.isfinite(p[1]).all(axis=1) for p in parts])[order]
    keep[1:] &= np.diff(feeds) > 1e-12     # strictly increasing setpoint times
    keep &= (feeds >= 0) & (feeds <= feed_end)
    order = order[keep]
    return (feeds[keep],) + tuple(np.concatenate([p[c] for p in parts])[order]
                                  for c in range(1, len(parts[0])))


class _Events:
    """
    Feeds at which a joint passes an interior path vertex (where psi has its kinks).

    Bracketed on the sampled path parameters (monotone in the feed), located by linear
    interpolation and improved by one vectorized regula-falsi step.
    """

    def __init__(self, ext: _ExtendedPath, feeds: np.ndarray, params: np.ndarray) -> None:
        marks = ext.cum[1:-1]
        parts = []
        for i in range(1, params.shape[1]):   # loop over the joints only
            s = params[:, i]
            idx = np.searchsorted(s, marks, side='left')
            ok = (idx > 0) & (idx < len(s))
            idx = idx[ok]
            parts.append((feeds[idx - 1], feeds[idx], s[idx - 1], s[idx],
                          np.full(idx.size, i), marks[ok]))
        cols = [np.concatenate([p[c] for p in parts]) for c in range(6)]
        self.lo_f, self.hi_f, self.lo_s, self.hi_s, self.joint, self.target = cols

    def guess(self) -> np.ndarray:
        """Return the interpolated event feeds (E,)."""
        den = self.hi_s - self.lo_s
        frac = np.where(den > 0, (self.target - self.lo_s) / np.where(den > 0, den, 1.0), 0.5)
        return self.lo_f + np.clip(frac, 0.0, 1.0) * (self.hi_f - self.lo_f)

    def update(self, feeds: np.ndarray, params: np.ndarray) -> None:
        """Narrow the brackets with the path parameters (E, N+1) sampled at ``feeds``."""
        s = params[np.arange(feeds.size), self.joint]
        below = s < self.target
        self.lo_f = np.where(below, feeds, self.lo_f)
        self.lo_s = np.where(below, s, self.lo_s)
        self.hi_f = np.where(below, self.hi_f, feeds)
        self.hi_s = np.where(below, self.hi_s, s)


def _refine_peaks(feeds: np.ndarray, peak: np.ndarray, count: int, points: int) -> np.ndarray:
    """Return new feeds densely filling the neighbourhoods of the largest local maxima."""
    if len(feeds) < 3:
        return np.empty(0)
    is_max = np.zeros(len(peak), dtype=bool)
    is_max[1:-1] = (peak[1:-1] >= peak[:-2]) & (peak[1:-1] >= peak[2:])
    is_max[0], is_max[-1] = peak[0] >= peak[1], peak[-1] >= peak[-2]
    cand = np.flatnonzero(is_max)
    cand = cand[np.argsort(-peak[cand], kind='stable')[:count]]
    lo = feeds[np.maximum(cand - 1, 0)]
    hi = feeds[np.minimum(cand + 1, len(feeds) - 1)]
    frac = np.linspace(0.0, 1.0, points + 2)[1:-1]
    return (lo[:, None] + frac[None, :] * (hi - lo)[:, None]).ravel()


def _peak_key(joints: np.ndarray) -> np.ndarray:
    """
    Return a key increasing with max_i psi_i (F,): minus the smallest cos psi_i.

    Cheap stand-in for ``deflection_angles(joints).max(axis=1)`` to place the refinement
    (compiled: :func:`mpemda_ros.kernels.peak_key`, the same sums).
    """
    impl = kernels.compiled()
    if impl is not None:
        out = np.empty(len(joints))
        impl.peak_key(kernels.c_array(joints), out)
        return out
    d = np.diff(joints, axis=1)
    d /= np.sqrt(np.einsum('fij,fij->fi', d, d))[:, :, None]
    cos = np.empty(d.shape[:2])
    cos[:, 0] = d[:, 0, 0]
    cos[:, 1:] = np.einsum('fij,fij->fi', d[:, 1:], d[:, :-1])
    return -cos.min(axis=1)


#: A motion ends on the goal when its tip is within this of it (m) at ``feed_end``; more
#: means the chord construction jumped over the goal (a hairpin): no motion ends there.
TIP_TOLERANCE = 1e-9


def _feed_end(ext: _ExtendedPath, lo: float, hi: float, f_lo: float, f_hi: float) -> float:
    """
    Return the feed in [lo, hi] at which the tip parameter reaches the goal.

    Illinois (regula falsi with halving of the retained end) on the scalar chain, started
    from the bracket values ``f_lo < 0 <= f_hi`` already known on the grid, to 1e-13 (the
    tip parameter is continuous and increasing in the feed, with kinks at the events).
    """
    side = 0
    for _ in range(100):
        if hi - lo <= 1e-13 + 4e-16 * abs(hi):
            break
        mid = hi - f_hi * (hi - lo) / (f_hi - f_lo) if f_hi != f_lo else 0.5 * (lo + hi)
        if not lo < mid < hi:
            mid = 0.5 * (lo + hi)
        f_mid = ext.tip_param(mid) - ext.total
        if f_mid < 0.0:
            lo, f_lo = mid, f_mid
            if side == -1:
                f_hi *= 0.5
            side = -1
        else:
            hi, f_hi = mid, f_mid
            if side == 1:
                f_lo *= 0.5
            side = 1
        if f_mid == 0.0:
            return mid
    return hi


def _reach_goal(ext: _ExtendedPath, feed_step: float) \
        -> Tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """
    Sample the chain on a uniform feed grid up to the goal and find ``feed_end``.

    Returns the grid (G,), its params (G, N+1) and joints (G, N+1, 3), the index j of the
    first sample whose tip is at or beyond the goal, and ``feed_end`` (in closed form,
    :meth:`_ExtendedPath.rail_feed_at_goal`, when it lies in that grid step, else Illinois
    to 1e-13).
    Raises ValueError when the tip never reaches the goal.
    """
    grid = np.linspace(0.0, ext.path_length,
                       max(int(math.ceil(ext.path_length / feed_step)), 1) + 1)
    params, joints = ext.chain(grid)
    # Beyond P_long the tip is past the goal (arc >= chord), unless joint 0 left the path.
    for _ in range(100):
        last = params[-1, -1]
        if not last < ext.total:     # also nan: chain ran off the end of the path
            break
        more = grid[-1] + feed_step * np.arange(1, 1 + max(
            int(math.ceil((ext.total - last) / feed_step)), 1))
        p_more, j_more = ext.chain(more)
        grid = np.concatenate([grid, more])
        params = np.concatenate([params, p_more])
        joints = np.concatenate([joints, j_more])
    else:
        raise ValueError('the tip never reaches the goal (platform far beyond the path)')
    reached = np.flatnonzero(~(params[:, -1] < ext.total))
    j = int(reached[0])
    if j == 0:
        return grid, params, joints, j, 0.0
    lo, hi = float(grid[j - 1]), float(grid[j])
    feed_end = ext.rail_feed_at_goal()       # closed form while joint 0 rides its rail
    if feed_end is None or not lo <= feed_end <= hi:
        feed_end = _feed_end(ext, lo, hi, float(params[j - 1, -1] - ext.total),
                             float(params[j, -1] - ext.total))
    return grid, params, joints, j, feed_end


def compute_motion(path: Any, arm: ArmModel = ArmModel(), straight_length: float = 7.0,
                   scene: Optional[Any] = None, feed_step: float = 0.05, *,
                   spacing: float = 0.02, refine: bool = True,
                   clearance_threshold: Optional[float] = None) -> Motion:
    """
    Sample the whole follow-the-leader motion and evaluate max psi and clearance.

    Parameters
    ----------
    path : array_like, shape (K, 3)
        From the start point (through the straight feed) to the goal.
    arm : ArmModel
        Number and length of the links.
    straight_length : float
        Length of the platform's straight feed beyond the start (7 in the paper).
    scene : object with ``distance(points (M, 3)) -> (M,)``, optional
        When given, :attr:`Motion.min_body_clearance` is computed (else nan).
    feed_step : float
        Spacing of the uniform feed grid. Vertex events and a local refinement around the
        peaks are added (module docstring), so that max psi changes by far less than
        0.05 deg when the step is halved (see the tests).
    spacing : float
        Resolution of the clearance bound along the links (see :func:`body_clearance`);
        the motion between the samples is refined adaptively with the exact chain near the
        minimum (the extra samples are not added to the returned motion).
    refine : bool
        Add the vertex events and the local peak refinement (default).
    clearance_threshold : float, optional
        Passed to :func:`body_clearance` as ``threshold``.

    Returns
    -------
    Motion

    """
    if not (math.isfinite(feed_step) and feed_step > 0):
        raise ValueError(f'feed_step must be finite and > 0, got {feed_step!r}')
    if not (math.isfinite(straight_length) and straight_length >= 0):
        raise ValueError(f'straight_length must be finite and >= 0, got {straight_length!r}')
    ext = _ExtendedPath(path, arm)
    nl = arm.arm_length
    grid, params, joints, j, feed_end = _reach_goal(ext, feed_step)
    parts = [(grid[:j], params[:j], joints[:j])]
    if refine and j > 0:
        # Call 2: the end pose and the interpolated vertex events (bracketed on the grid up
        # to the first sample past the goal).
        events = _Events(ext, grid[:j + 1], params[:j + 1])
        ev = np.append(events.guess(), feed_end)
        ev_p, ev_j = ext.chain(ev)
        events.update(ev[:-1], ev_p[:-1])
        parts.append((ev, ev_p, ev_j))
        # The peaks are placed on the samples so far: their keys are merged, not the joints.
        feeds, _, key = _merge([p[:2] + (_peak_key(p[2]),) for p in parts], feed_end)
        # Call 3: the regula-falsi events and a dense fill around the largest peaks.
        extra = np.concatenate([events.guess(), _refine_peaks(feeds, key, 4, 24)])
        parts.append((extra,) + ext.chain(extra))
    else:
        end_p, end_j = ext.chain(np.array([feed_end]))
        parts.append((np.array([feed_end]), end_p, end_j))
    feeds, params, joints = _merge(parts, feed_end)
    alpha, theta, psi = _frames(joints)
    fi, li = np.unravel_index(int(np.argmax(psi)), psi.shape)
    travel = feed_end - nl
    platform_ok = bool(travel <= min(straight_length, ext.straight_run) + 1e-9)
    tip_error = float(np.linalg.norm(joints[-1, -1] - ext.goal))
    steps = np.diff(params[:, 1:], axis=0)
    continuous = bool(tip_error <= TIP_TOLERANCE and
                      (steps.size == 0 or steps.max() <= 5 * feed_step))
    clearance = math.nan
    if scene is not None:
        clearance = _clearance(scene, joints, _travel_coord(feeds, params), spacing,
                               clearance_threshold, sampler=(feeds, params, ext.chain))
    return Motion(feeds=feeds, base_x=joints[:, 0, 0].copy(), joints=joints, params=params,
                  alpha=alpha, theta=theta, psi=psi,
                  max_psi_deg=float(np.degrees(psi[fi, li])),
                  max_psi_index=(int(fi), int(li)), max_psi_feed=float(feeds[fi]),
                  max_psi_joint=joints[fi, li].copy(), platform_ok=platform_ok,
                  min_body_clearance=clearance, feed_end=float(feed_end),
                  straight_run=ext.straight_run, platform_travel=float(travel),
                  tip_error=tip_error, continuous=continuous)


def _travel_coord(feeds: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Return the travel coordinate of every joint (F, N+1): the feed, then the params."""
    coord = params.copy()
    coord[:, 0] = feeds          # joint 0 rides the rail
    return coord


_BLOCK = 8           # samples per initial time block of the clearance search (motion)
_MAX_LEVELS = 200    # cap of the refinement levels (never reached in practice)


def _clearance(scene: Any, joints: np.ndarray, coord: np.ndarray, spacing: float,
               threshold: Optional[float] = None,
               sampler: Optional[Tuple[np.ndarray, np.ndarray, Any]] = None,
               set_distance: bool = True, block: int = _BLOCK,
               pieces: int = 1) -> float:
    """
    Branch and bound of the link-to-obstacle distance over the sampled motion.

    A *cell* is a time block ``[a, b]`` of samples times a piece ``[l0, l1]`` of one link
    (fractions of the link from joint i-1). With the scene distance d (1-Lipschitz) at its
    four corners, the piece keeps ``m_a >= (d00 + d10 - l_a) / 2`` (better:
    :func:`mpemda_ros.kernels.piece_bound`) at sample a (likewise
    at b), and every point of it travels at most ``delta`` (the larger travel of the two
    end joints over the block: a point of a link is a fixed convex combination of them)
    between a and b, so that over the block the distance of the piece is at least
    ``max(max(m_a, m_b) - delta, (m_a + m_b - delta) / 2)`` (pointwise
    ``d(t) >= (d(a) + d(b) - delta) / 2``). Cells whose bound lies below the pruning level
    ``P = min(U - tol, threshold)`` (U: smallest evaluated distance, an upper bound of the
    true minimum) are split, all at once per level, in time (at the middle sample of the
    block, or by ``sampler`` at the middle feed between two samples) when ``delta`` is
    larger than the piece, else in space (at the middle of the piece), until the piece is
    shorter than ``tol = spacing / 2`` and the time can no longer be split. The result is
    the minimum of the bounds of all final cells (at most ``U - tol`` when some evaluated
    point touches an obstacle, so that contact reads negative).

    ``coord`` (S, N+1) holds for every joint a travel coordinate: the difference between
    two samples bounds the path length the joint travels between them (cumulative sums of
    the travel bounds; with a sampler, the feed and the path parameters, whose differences
    bound the travel inside one interval of the given samples). ``sampler`` is
    ``(feeds (S,), params (S, N+1), chain)`` with ``chain(feeds) -> (params, joints)``.
    """
    nf, nj = joints.shape[:2]
    tol = spacing / 2.0
    # Cumulative travel (valid over blocks of several samples) and the raw coordinate.
    cum = np.zeros((nf, nj))
    if nf > 1:
        np.cumsum(np.abs(np.diff(coord, axis=0)), axis=0, out=cum[1:])
    raw = coord
    pts = joints
    feeds = None if sampler is None else np.asarray(sampler[0], dtype=float)
    base = pts[:, :-1]
    vec = pts[:, 1:] - base                                       # (S, N, 3)
    length = np.sqrt(np.einsum('sij,sij->si', vec, vec))          # (S, N)

    def dist(p: np.ndarray) -> np.ndarray:
        out = np.asarray(scene.distance(p), dtype=float)
        if out.shape != (len(p),):
            raise ValueError(f'scene.distance returned shape {out.shape}')
        return out

    # Initial cells: `pieces` equal pieces of every link over blocks of `block` samples
    # (more initial cells, fewer refinement levels, each level costing about the same).
    bnd = np.unique(np.append(np.arange(0, nf, block), nf - 1))
    lam = np.linspace(0.0, 1.0, pieces + 1)
    grid = base[bnd][:, :, None, :] + lam[None, None, :, None] * vec[bnd][:, :, None, :]
    dg = dist(grid.reshape(-1, 3)).reshape(len(bnd), nj - 1, pieces + 1)   # (B, N, P+1)
    upper = float(dg.min())
    if upper == math.inf:
        return math.inf    # nothing to hit (a scene without obstacles or walls)
    if len(bnd) == 1:
        pa = pb = np.zeros(1, dtype=np.intp)
    else:
        pa, pb = np.arange(len(bnd) - 1), np.arange(1, len(bnd))
    nl = nj - 1
    per = nl * pieces                   # cells per block: (link, piece) pairs
    lk = np.tile(np.repeat(np.arange(nl), pieces), len(pa))
    pc = np.tile(np.arange(pieces), nl * len(pa))
    pa, pb = np.repeat(pa, per), np.repeat(pb, per)
    ia, ib = bnd[pa], bnd[pb]
    span = ib - ia                     # samples spanned (>= 1), -1: between samples
    l0, l1 = lam[pc], lam[pc + 1]
    d00, d10, d01, d11 = dg[pa, lk, pc], dg[pa, lk, pc + 1], dg[pb, lk, pc], dg[pb, lk, pc + 1]
    impl = kernels.compiled()
    if impl is not None:
        result, upper = _levels_compiled(
            impl, dist, np.array([ia, ib, lk, span], dtype=np.int64),
            np.array([d00, d10, d01, d11, l0, l1]), (feeds, raw, cum, base, vec, length),
            upper, tol, threshold, set_distance, sampler)
    else:
        result, upper = _levels(dist, (ia, ib, lk, span, l0, l1, d00, d10, d01, d11),
                                (feeds, raw, cum, base, vec, length), upper, tol, threshold,
                                set_distance, sampler)
    if upper <= 0.0:      # contact or penetration: reported negative (still a lower bound)
        result = min(result, upper - tol)
    return result


def _levels(dist, cell, tables, upper: float, tol: float, threshold: Optional[float],
            set_distance: bool, sampler) -> Tuple[float, float]:
    """
    Refine the cells of :func:`_clearance` level by level; return (result, upper).

    The numpy form: all cells of a level at once, each bounded by
    :func:`mpemda_ros.kernels.cell_bound`.
    """
    ia, ib, lk, span, l0, l1, d00, d10, d01, d11 = cell
    feeds, raw, cum, base, vec, length = tables
    result = math.inf
    for _ in range(_MAX_LEVELS):   # loop over refinement levels, all cells at once
        level = upper - tol if threshold is None else min(upper - tol, threshold)
        with np.errstate(divide='ignore', invalid='ignore'):
            bound, split, in_time = kernels.cell_bound(
                d00, d10, d01, d11, l1 - l0, length[ia, lk], length[ib, lk], cum[ia, lk],
                cum[ib, lk], cum[ia, lk + 1], cum[ib, lk + 1], raw[ia, lk], raw[ib, lk],
                raw[ia, lk + 1], raw[ib, lk + 1], span,
                0.0 if sampler is None else feeds[ib] - feeds[ia], level, tol, set_distance,
                sampler is not None)
        if not split.all():
            result = min(result, float(bound[~split].min()))
        if not split.any():
            break
        sel = np.flatnonzero(split)
        ia, ib, lk, l0, l1, span = ia[sel], ib[sel], lk[sel], l0[sel], l1[sel], span[sel]
        d00, d10, d01, d11 = d00[sel], d10[sel], d01[sel], d11[sel]
        in_time = in_time[sel]
        # Middle samples of the time splits: existing ones, or new ones from the sampler.
        mid = ia + span // 2
        new = in_time & (span <= 1)
        if new.any():
            tables, mid[new] = _sampled(sampler, tables, ia[new], ib[new])
            feeds, raw, cum, base, vec, length = tables
        # Two new corner points per split cell: (l0, l1) at mid, or lm at a and b.
        lm = 0.5 * (l0 + l1)
        t_idx, s_idx = np.flatnonzero(in_time), np.flatnonzero(~in_time)
        rows = np.concatenate([mid[t_idx], mid[t_idx], ia[s_idx], ib[s_idx]])
        lam = np.concatenate([l0[t_idx], l1[t_idx], lm[s_idx], lm[s_idx]])
        link = np.concatenate([lk[t_idx], lk[t_idx], lk[s_idx], lk[s_idx]])
        e = dist(base[rows, link] + lam[:, None] * vec[rows, link])
        upper = min(upper, float(e.min()))
        nt, ns = len(t_idx), len(s_idx)
        e0, e1 = e[:nt], e[nt:2 * nt]
        ea, eb = e[2 * nt:2 * nt + ns], e[2 * nt + ns:]
        half = np.where(span[t_idx] >= 2, span[t_idx] // 2, -1)
        rest = np.where(span[t_idx] >= 2, span[t_idx] - span[t_idx] // 2, -1)
        ti, si = t_idx, s_idx
        ia = np.concatenate([ia[ti], mid[ti], ia[si], ia[si]])
        ib = np.concatenate([mid[ti], ib[ti], ib[si], ib[si]])
        lk = np.concatenate([lk[ti], lk[ti], lk[si], lk[si]])
        span = np.concatenate([half, rest, span[si], span[si]])
        l0n = np.concatenate([l0[ti], l0[ti], l0[si], lm[si]])
        l1 = np.concatenate([l1[ti], l1[ti], lm[si], l1[si]])
        l0 = l0n
        d00n = np.concatenate([d00[ti], e0, d00[si], ea])
        d10n = np.concatenate([d10[ti], e1, ea, d10[si]])
        d01n = np.concatenate([e0, d01[ti], d01[si], eb])
        d11 = np.concatenate([e1, d11[ti], eb, d11[si]])
        d00, d10, d01 = d00n, d10n, d01n
    else:
        result = min(result, float(bound.min()))
    return result, upper


def _levels_compiled(impl: Any, dist, cells: np.ndarray, dists: np.ndarray, tables,
                     upper: float, tol: float, threshold: Optional[float],
                     set_distance: bool, sampler) -> Tuple[float, float]:
    """
    :func:`_levels` by the compiled loops: the same cells in the same order, the same bits.

    ``cells`` (4, C) holds ia, ib, link, span, ``dists`` (6, C) d00, d10, d01, d11, l0,
    l1 (:func:`mpemda_ros.kernels.clearance_cells`); per level one call bounds the cells,
    one writes the new corner points, one builds the children.
    """
    tables = _contiguous(tables)
    sampled = sampler is not None
    result = math.inf
    for _ in range(_MAX_LEVELS):
        feeds, raw, cum, base, vec, length = tables
        level = upper - tol if threshold is None else min(upper - tol, threshold)
        count = cells.shape[1]
        mid, code = np.empty(count, np.int64), np.empty(count, np.int64)
        least, least_all, n_time, n_space = impl.clearance_cells(
            cells, dists, length, cum, raw, feeds, level, tol, set_distance, sampled, mid,
            code)
        n_split = n_time + n_space
        if n_split < count:
            result = min(result, float(least))
        if not n_split:
            break
        if sampled:
            new = np.flatnonzero((code == 1) & (cells[3] <= 1))
            if len(new):
                tables, mid[new] = _sampled(sampler, tables, cells[0, new], cells[1, new])
                tables = _contiguous(tables)
                feeds, raw, cum, base, vec, length = tables
        points = np.empty((2 * n_split, 3))
        impl.clearance_queries(cells, dists, code, mid, base, vec, n_time, points)
        e = dist(points)
        upper = min(upper, float(e.min()))
        children = np.empty((4, 2 * n_split), np.int64), np.empty((6, 2 * n_split))
        impl.clearance_children(cells, dists, code, mid, e, n_time, *children)
        cells, dists = children
    else:
        result = min(result, float(least_all))
    return result, upper


def _contiguous(tables):
    """Return the tables of the levels C-contiguous float64 (the compiled loops' type)."""
    feeds = np.zeros(1) if tables[0] is None else tables[0]
    return tuple(np.ascontiguousarray(t, dtype=np.float64) for t in (feeds,) + tables[1:])


def _sampled(sampler, tables, ia: np.ndarray, ib: np.ndarray):
    """
    Add the samples at the middle feeds of the blocks ia -> ib (between two samples).

    Returns the extended tables (feeds, raw, cum, base, vec, length) and the sample of
    each block's middle (the new feeds, sorted and unique, follow the old ones).
    """
    feeds, raw, cum, base, vec, length = tables
    fnew, inv = np.unique(0.5 * (feeds[ia] + feeds[ib]), return_inverse=True)
    p_new, j_new = sampler[2](fnew)
    mid = len(feeds) + inv.ravel()
    vnew = j_new[:, 1:] - j_new[:, :-1]
    tables = (np.concatenate([feeds, fnew]),
              np.concatenate([raw, _travel_coord(fnew, p_new)]),
              np.concatenate([cum, np.full((len(fnew), cum.shape[1]), np.nan)]),
              np.concatenate([base, j_new[:, :-1]]),
              np.concatenate([vec, vnew]),
              np.concatenate([length, np.sqrt(np.einsum('sij,sij->si', vnew, vnew))]))
    return tables, mid


def body_clearance(scene: Any, joints: Any, spacing: float = 0.02,
                   joint_travel: Optional[Any] = None, *,
                   threshold: Optional[float] = None, set_distance: bool = True) -> float:
    """
    Return a guaranteed lower bound of the link-to-obstacle distance over the motion.

    On a piece of length l of a link with end distances d_a, d_b the distance is at least
    ``(d_a + d_b - l) / 2`` (1-Lipschitz) and, for the distance to a closed set, at least
    the minimum of ``sqrt((1 - t) d_a^2 + t d_b^2 - l^2 t (1 - t))`` (second order; see
    ``kernels.piece_bound``). Between two samples a and b every point of link i moves at most
    ``delta = max(travel of joint i-1, travel of joint i)`` (a point of a segment is a
    fixed convex combination of its end joints), so that over the interval a point keeps
    at least ``(d(a) + d(b) - delta) / 2`` and at least ``max(d(a), d(b)) - delta``. A
    vectorized branch and bound over (time block, link piece) cells (``_clearance``)
    bisects the blocks of samples and the pieces whose bound is below the smallest
    evaluated distance minus ``spacing / 2``, down to pieces of ``spacing / 2``; far from
    the minimum the links and the blocks stay coarse. The result is the minimum of the
    bounds of all cells; it is within ``spacing / 2`` of the true minimum, plus about half
    the joint travel between two samples (the given samples are not refined in time;
    :func:`compute_motion` refines them with the exact chain).

    Parameters
    ----------
    scene : object with ``distance(points (M, 3)) -> (M,)``
        1-Lipschitz; with ``set_distance`` (default) the Euclidean distance to a closed
        set, 0 inside, as :meth:`mpemda_ros.scene.Scene.distance` is (obstacles, walls,
        meshes and clouds are closed sets).
    joints : array_like, shape (F, N+1, 3)
        The sampled motion: joint positions, joint 0 (platform) to joint N (tip), of F
        consecutive poses.
    spacing : float
        Resolution along the links: the pieces are bisected down to ``spacing / 2`` where
        needed, and the pruning tolerance is ``spacing / 2``.
    joint_travel : array_like, shape (F-1, N+1), optional
        Upper bounds of the path length every joint travels between consecutive samples.
        Default: the chord lengths, which is exact when every joint moves along a straight
        segment between samples (true when the samples include the vertex events, as those
        of :func:`compute_motion` do; it passes the exact arc lengths).
    threshold : float, optional
        Stop refining once the bound is certain to be >= ``threshold``: the result is then
        a valid lower bound >= ``threshold``, possibly far below the true minimum. Below
        the threshold the result is as without it.
    set_distance : bool
        Use the second-order bound of distances to closed sets (default). False: only
        1-Lipschitz is assumed (slower near flat minima).

    Returns
    -------
    float
        The bound (may be negative: the arm penetrates an obstacle or grazes it).

    """
    pts = _as_joints(joints)
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f'spacing must be finite and > 0, got {spacing!r}')
    if threshold is not None:
        threshold = float(threshold)
        if math.isnan(threshold):
            raise ValueError('threshold must not be nan')
    nf, nj = pts.shape[:2]
    coord = np.zeros((nf, nj))
    if nf > 1:
        if joint_travel is None:
            trav = np.linalg.norm(np.diff(pts, axis=0), axis=2)
        else:
            trav = np.asarray(joint_travel, dtype=float)
            if trav.shape != (nf - 1, nj) or not np.all(np.isfinite(trav)):
                raise ValueError(f'joint_travel must be finite with shape {(nf - 1, nj)}')
            trav = np.abs(trav)
        np.cumsum(trav, axis=0, out=coord[1:])
    return _clearance(scene, pts, coord, spacing, threshold, set_distance=set_distance)

"""
Cable routing model of the cable-driven arm: cable lengths and slider displacements.

Model (docs/interface.md, "The cable model"; paper Section II.A)
--------------------------------------------------------
* Link i (1..N) is pulled by ``per_link`` cables (C) anchored on its proximal disc at
  radius r = ``radius``, at the angles ``phi_ik = 2 pi k / C + (i - 1) * stagger``
  (k = 0..C-1; ``stagger`` defaults to ``2 pi / (C N)`` so that the N*C holes of a disc
  are evenly spread and no two cables share a hole). The angle is measured in the link's
  y-z plane: the hole is at ``(r cos phi, r sin phi)`` along the frame's (y, z) axes.
* Universal joint j (1..N) sits at joint position j-1 and carries (alpha_j, theta_j), the
  rotation ``Q_j = Rz(alpha_j) Ry(theta_j) = R_{j-1}^T R_j`` (Eq. 1) between link j-1 (link 0
  is the platform) and link j. A cable of link i crosses joints 1..i. At joint j it runs
  straight from the hole of the disc ``disc_offset`` (d) before the joint centre,
  ``(-d, r cos phi, r sin phi)`` in frame j-1, to the hole at the same angle on the disc d
  after it, ``Q_j (d, r cos phi, r sin phi)`` in frame j-1 coordinates. Straight: 2d.
* Slider displacement of a cable = sum over the joints it crosses of ``2 d - |bent
  segment|`` (positive = pulled in). To first order, with the rotation vector w of Q_j,
  the contribution is ``-r w . (h x e_x)`` for the hole direction ``h = (0, cos phi,
  sin phi)``, i.e. ``r (alpha cos phi - theta sin phi)``: -r times the bend about the axis
  normal to the hole direction.
* Absolute cable length: the routing from the platform's disc (d before joint 1) to the
  anchor on link i's proximal disc (d after joint i). In the straight pose it crosses i
  joints (2d each) and runs along i-1 links between their discs (L - 2d each), so
  ``length = (i - 1) L + 2 d - displacement`` (the in-link runs are rigid).
"""

import dataclasses
import math
from typing import Any, Dict, Optional, Tuple

from mpemda_ros.follow import joint_rotation, Motion
import numpy as np


@dataclasses.dataclass(frozen=True)
class CableModel:
    """
    Geometry of the cable drive (per_link cables per link, disc radius and offset).

    Attributes
    ----------
    per_link : int
        Cables per link (C >= 1; the inverse needs C >= 3).
    radius : float
        Radius of the cable holes on the discs.
    disc_offset : float
        Distance of the discs from the joint centre along the link axis (2d < L).
    stagger : float or None
        Angular offset between the hole patterns of consecutive links, radians; None:
        ``2 pi / (per_link * num_links)``.

    """

    per_link: int = 3
    radius: float = 0.15
    disc_offset: float = 0.1
    stagger: Optional[float] = None

    def __post_init__(self) -> None:
        if isinstance(self.per_link, bool) or int(self.per_link) != self.per_link \
                or self.per_link < 1:
            raise ValueError(f'per_link must be an integer >= 1, got {self.per_link!r}')
        for name in ('radius', 'disc_offset'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')
        if self.stagger is not None and not math.isfinite(self.stagger):
            raise ValueError(f'stagger must be finite, got {self.stagger!r}')

    def angles(self, num_links: int) -> np.ndarray:
        """Return the hole angles phi (N, C) of the cables of every link, radians."""
        stagger = (2.0 * math.pi / (self.per_link * num_links) if self.stagger is None
                   else self.stagger)
        k = np.arange(self.per_link)
        i = np.arange(num_links)
        return 2.0 * math.pi * k[None, :] / self.per_link + i[:, None] * stagger


def _angles_in(alpha: Any, theta: Any) -> Tuple[np.ndarray, np.ndarray, bool]:
    a = np.asarray(alpha, dtype=float)
    t = np.asarray(theta, dtype=float)
    if a.shape != t.shape or a.ndim not in (1, 2) or a.shape[-1] < 1:
        raise ValueError(f'alpha and theta must have the same shape (F, N) or (N,), got '
                         f'{a.shape} and {t.shape}')
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(t))):
        raise ValueError('alpha/theta contain non-finite values')
    single = a.ndim == 1
    return np.atleast_2d(a), np.atleast_2d(t), single


def joint_contributions(alpha: np.ndarray, theta: np.ndarray, phi: np.ndarray,
                        model: CableModel) -> np.ndarray:
    """
    Return ``2 d - |bent segment|`` of holes at angles phi across joints (alpha, theta).

    Parameters
    ----------
    alpha, theta : ndarray, shape (...)
        Joint angles (any common shape S).
    phi : ndarray, shape (M,)
        Hole angles.
    model : CableModel
        Cable count, hole radius and disc offset of the drive.

    Returns
    -------
    ndarray, shape S + (M,)

    """
    r, d = model.radius, model.disc_offset
    phi = np.asarray(phi, dtype=float)
    # Holes as columns (3, M): one matmul per joint rotation (faster than einsum here).
    after = np.stack([np.full(phi.shape, d), r * np.cos(phi), r * np.sin(phi)], 0)
    before = after * np.array([[-1.0], [1.0], [1.0]])
    bent = np.matmul(joint_rotation(np.asarray(alpha, float), np.asarray(theta, float)),
                     after) - before                               # S + (3, M)
    return 2.0 * d - np.sqrt(np.einsum('...km,...km->...m', bent, bent))


def slider_displacements(alpha: Any, theta: Any, model: CableModel = CableModel()) \
        -> np.ndarray:
    """
    Return the slider displacement of every cable (positive = pulled in).

    Parameters
    ----------
    alpha, theta : array_like, shape (F, N) or (N,)
        Eq. 1 yaw and pitch of every link (= the angles of universal joint j = link j).
    model : CableModel
        Cable count, hole radius and disc offset of the drive.

    Returns
    -------
    ndarray, shape (F, N, C) (or (N, C) for a single setpoint)
        Row i-1 holds the cables of link i; the sum over joints 1..i of
        ``2 d - |bent segment|``.

    """
    a, t, single = _angles_in(alpha, theta)
    n = a.shape[1]
    c = model.per_link
    phi = model.angles(n).ravel()                                 # (N*C,) link-major
    dot = _hole_products(a, t, phi, model)                        # (F, N_joint, N*C)
    # |bent segment| of the cables of link i at the joints 1..i they cross, summed.
    r, d = model.radius, model.disc_offset
    square = 2.0 * (d * d + r * r)
    disp = np.empty((a.shape[0], n, c))
    for i in range(n):
        lengths = np.sqrt(np.maximum(square - 2.0 * dot[:, :i + 1, i * c:(i + 1) * c], 0.0))
        disp[:, i, :] = 2.0 * d * (i + 1) - lengths.sum(axis=1)
    return disp[0] if single else disp


def _hole_products(alpha: np.ndarray, theta: np.ndarray, phi: np.ndarray,
                   model: CableModel) -> np.ndarray:
    """
    Return ``b . Q a`` of (F, N) joints and M holes (for the bent segment lengths).

    With the hole after the joint ``a = (d, r cos phi, r sin phi)``, the hole before it
    ``b = (-d, r cos phi, r sin phi)`` and ``Q = Rz(alpha) Ry(theta)``:
    ``|Q a - b|^2 = 2 (d^2 + r^2) - 2 b . Q a``, and ``b . Q a`` is a quadratic form in
    ``(1, cos phi, sin phi)`` whose six coefficients depend on the joint only: one
    (F N, 6) x (6, M) product instead of F N rotations of 3 x M holes.

    Parameters
    ----------
    alpha, theta : ndarray, shape (F, N)
        Yaw and pitch of every joint, radians.
    phi : ndarray, shape (M,)
        Angles of the holes around the disc, radians.
    model : CableModel
        Cable count, hole radius and disc offset of the drive.

    Returns
    -------
    ndarray, shape (F, N, M)

    """
    r, d = model.radius, model.disc_offset
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    coefficients = np.stack([-d * d * ca * ct, d * r * sa * (1.0 + ct),
                             -d * r * st * (1.0 + ca), r * r * ca, r * r * sa * st,
                             r * r * ct], -1)                                # (F, N, 6)
    cp, sp = np.cos(phi), np.sin(phi)
    basis = np.stack([np.ones_like(cp), cp, sp, cp * cp, sp * cp, sp * sp])    # (6, M)
    return coefficients @ basis


def cable_lengths(alpha: Any, theta: Any, model: CableModel = CableModel(),
                  link_length: float = 2.0) -> np.ndarray:
    """
    Return the absolute length of every cable (platform disc to its anchor).

    ``length = (i - 1) L + 2 d - displacement`` for the cables of link i (module docstring).

    Parameters
    ----------
    alpha, theta : array_like, shape (F, N) or (N,)
        Eq. 1 yaw and pitch of every link, radians.
    model : CableModel
        Cable count, hole radius and disc offset of the drive.
    link_length : float
        L; must exceed ``2 * disc_offset``.

    Returns
    -------
    ndarray, shape (F, N, C) (or (N, C))

    """
    if not (math.isfinite(link_length) and link_length > 2.0 * model.disc_offset):
        raise ValueError(f'link_length must be finite and > 2 * disc_offset, got '
                         f'{link_length!r}')
    disp = slider_displacements(alpha, theta, model)
    n = disp.shape[-2]
    straight = np.arange(n) * link_length + 2.0 * model.disc_offset        # (N,)
    return straight[:, None] - disp


def joint_angles_from_displacements(disp: Any, model: CableModel = CableModel()) \
        -> Tuple[np.ndarray, np.ndarray]:
    """
    Recover (alpha_j, theta_j) joint by joint from the slider displacements (inverse).

    Link 1's cables cross joint 1 only: solve its C equations for (alpha_1, theta_1)
    (linearized start, then Levenberg-Marquardt to machine precision); for link j
    subtract the now known contributions of joints 1..j-1 from its cables and solve
    for joint j.

    Parameters
    ----------
    disp : array_like, shape (N, C)
        Displacements of one setpoint (as from :func:`slider_displacements`).
    model : CableModel
        Needs ``per_link >= 3`` (two opposite cables see only one bend direction).

    Returns
    -------
    alpha, theta : ndarray, shape (N,)

    Raises
    ------
    ValueError
        Bad shape, non-finite values, or displacements no joint angles reproduce.

    """
    dd = np.asarray(disp, dtype=float)
    if dd.ndim != 2 or dd.shape[1] != model.per_link or dd.shape[0] < 1:
        raise ValueError(f'disp must have shape (N, {model.per_link}), got {dd.shape}')
    if not np.all(np.isfinite(dd)):
        raise ValueError('disp contains non-finite values')
    if model.per_link < 3:
        raise ValueError('the inverse needs per_link >= 3')
    # Imported here for start-up time: scipy.optimize takes ~0.7 s to import, and only this
    # inverse (tests, tools) needs it; the node's forward model does not.
    from scipy.optimize import least_squares
    n = dd.shape[0]
    phi = model.angles(n)
    r = model.radius
    alpha = np.zeros(n)
    theta = np.zeros(n)
    for j in range(n):   # joint by joint, link 1 first
        known = joint_contributions(alpha[:j], theta[:j], phi[j], model).sum(axis=0) \
            if j else np.zeros(model.per_link)
        target = dd[j] - known
        lin = r * np.stack([np.cos(phi[j]), -np.sin(phi[j])], -1)      # linearized model
        x0 = np.linalg.lstsq(lin, target, rcond=None)[0]

        def residual(x: np.ndarray, phi_j: np.ndarray = phi[j],
                     target: np.ndarray = target) -> np.ndarray:
            return joint_contributions(x[0], x[1], phi_j, model) - target

        sol = least_squares(residual, x0, method='lm', xtol=1e-15, ftol=1e-15, gtol=1e-15)
        if np.max(np.abs(sol.fun)) > 1e-9 * max(1.0, r):
            raise ValueError(f'no joint angles reproduce the displacements of link {j + 1} '
                             f'(residual {np.max(np.abs(sol.fun)):.3g})')
        alpha[j], theta[j] = sol.x
    return alpha, theta


def _json_float(value: float) -> Optional[float]:
    return float(value) if math.isfinite(value) else None


def motion_to_dict(motion: Motion, cable_model: CableModel = CableModel(),
                   feed_speed: float = 0.1) -> Dict[str, Any]:
    """
    Return the motion as plain JSON-ready data (the ``motion`` object of the CLI).

    Parameters
    ----------
    motion : Motion
        The sampled follow-the-leader motion (:func:`mpemda_ros.follow.compute_motion`).
    cable_model : CableModel
        The cable drive whose slider displacements are reported.
    feed_speed : float
        Platform speed, m/s (times = feed / feed_speed).

    Returns
    -------
    dict
        ``joint_names`` (1+2N), ``positions`` (F rows of 1+2N: metres, radians),
        ``time_from_start`` (F, s), ``joint_points`` (F x (N+1) x 3), ``cable_displacements``
        (F x N x C, metres), ``max_psi_deg``, ``min_body_clearance`` (None when not
        computed, JSON has no nan).

    """
    disp = slider_displacements(motion.alpha, motion.theta, cable_model)
    return {
        'joint_names': list(motion.joint_names),
        'positions': motion.positions.tolist(),
        'time_from_start': motion.time_from_start(feed_speed).tolist(),
        'joint_points': motion.joints.tolist(),
        'cable_displacements': disp.tolist(),
        'max_psi_deg': _json_float(motion.max_psi_deg),
        'min_body_clearance': _json_float(motion.min_body_clearance),
    }

"""
The potential field E = f(d_aim) - f(d_obs) (Eq. 5-8) over candidate points.

:mod:`mpemda_ros.potential` holds the distance -> potential map f of Eq. 7 and d_aim;
here they are applied to candidate sets: one target for all points, one per point, or one
per row of a (R, M, 3) stack (a batch of walks, each with its own attraction point).

Once the compiled path is loaded, d_obs and E of a candidate set come out of one compiled
call per chunk (:func:`mpemda_ros.kernels.field_energy`, through
:meth:`mpemda_ros.scene.Scene.field`), and E of points whose d_obs is known out of one
(:func:`mpemda_ros.kernels.energies`); both are the element functions of the numpy path
(:func:`mpemda_ros.kernels.potential`, :func:`mpemda_ros.kernels.aim`), the same bits.
"""

from typing import Any, Optional, Tuple

from mpemda_ros import kernels
from mpemda_ros.potential import aim_distance, distance_potential, form_flag, join_flag
import numpy as np

#: Distances above this count as this far in the potential (an empty scene gives inf).
D_OBS_CAP = 1e3


class PotentialField:
    """E = f(d_aim) - f(d_obs) of Eq. 7 for a scene and an attraction point."""

    def __init__(self, scene, target: np.ndarray, aim_form: str = 'squared',
                 join: str = 'paper') -> None:
        self.scene = scene
        self.target = np.asarray(target, dtype=float)
        self.aim_form = aim_form
        self.join = join

    def evaluate(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return (E, d_obs) of points (..., 3), each of shape points.shape[:-1]."""
        energy, d_obs = energy_at(self.scene, points.reshape(-1, 3), self.target,
                                  self.aim_form, self.join)
        return energy.reshape(points.shape[:-1]), d_obs.reshape(points.shape[:-1])

    def compiled_tables(self, points: int) -> Optional[Tuple[Any, tuple]]:
        """
        Return (compiled functions, tables) to answer :meth:`evaluate` inside them, or None.

        The tables are the arguments of :func:`mpemda_ros.kernels.scene_field` after the
        points, for requests of up to ``points`` points (one chunk of the scene's product:
        the bits of :meth:`evaluate`). None while the compiled path is not loaded, or when
        the scene's field is not one chunk of its primitives and walls
        (:meth:`mpemda_ros.scene.Scene.field_tables`).
        """
        impl = kernels.compiled()
        found = None if impl is None else self.scene.field_tables()
        if found is None or found[3] < points:
            return None
        return impl, found[:3] + (_targets(self.target), form_flag(self.aim_form),
                                  join_flag(self.join), D_OBS_CAP)


def _targets(targets: np.ndarray) -> np.ndarray:
    """Return the targets as the compiled calls take them: (1, 3) or (M, 3), C float64."""
    return kernels.c_array(np.reshape(targets, (-1, 3)))


def energy_at(scene, points: np.ndarray, targets: np.ndarray, aim_form: str,
              join: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return (E (M,), d_obs (M,)) of points (M, 3), one target (3,) or one per point."""
    flags = (form_flag(aim_form), join_flag(join))
    if kernels.compiled() is not None:
        fused = scene.field(points, _targets(targets), *flags, D_OBS_CAP)
        if fused is not None:
            return fused
    return energy_of(points, scene.distance(points), targets, aim_form, join)


def energy_rows(scene, points: np.ndarray, row_targets: np.ndarray, aim_form: str,
                join: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return (E, d_obs), shape (R, M), of points (R, M, 3) with one target (R, 3) per row."""
    count = points.shape[1]
    # One row: its target broadcasts (the same values as repeating it per point).
    targets = row_targets[0] if len(row_targets) == 1 else \
        np.repeat(row_targets, count, axis=0)
    energy, d_obs = energy_at(scene, points.reshape(-1, 3), targets, aim_form, join)
    return energy.reshape(-1, count), d_obs.reshape(-1, count)


def energy_of(points: np.ndarray, d_obs: np.ndarray, targets: np.ndarray, aim_form: str,
              join: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return :func:`energy_at` of points (M, 3) whose distances d_obs (M,) are known."""
    impl = kernels.compiled()
    if impl is not None:
        energy = np.empty(len(points))
        impl.energies(kernels.c_array(points), _targets(targets), kernels.c_array(d_obs),
                      form_flag(aim_form), join_flag(join), D_OBS_CAP, energy)
        return energy, d_obs
    d_aim = aim_distance(points, targets, aim_form)
    # A scene without obstacles or walls gives d_obs = inf: cap it so that E stays finite
    # (f(d) = d there, so the cap only shifts E by a constant).
    energy = distance_potential(d_aim, join) - \
        distance_potential(np.minimum(d_obs, D_OBS_CAP), join)
    return energy, d_obs

"""
Families of random planning scenes, as YAML scene mappings (docs/scene_format.md).

``generate(family, seed)`` returns the mapping that :func:`mpemda_ros.scene.scene_from_dict`
reads, drawn deterministically from ``numpy.random.default_rng(seed)``. Every family keeps the
paper's set-up (Table 1, Fig. 2): start (0, 0, 0), a straight feed of 7 along +X to the knee
K = (7, 0, 0), the four walls of the paper (free space -4 < y < 6, -3 < z < 4) and a goal
drawn in the box x in [16, 23], y in [-2.5, 3.5], z in [-2, 2.5].

Families:

- ``paper``: 3-8 primitives of the paper's five types (sphere, cuboid, cylinder, cone,
  incomplete cylinder), each 0.5-1.5 times the size of the paper's obstacle of that type,
  uniformly randomly rotated (Eq. 2), centred around the line K -> goal with a random spread.
- ``clutter``: the same with 10-20 primitives.
- ``sensor``: ``paper`` plus 1-3 point-cloud blobs (inline points, 100-2000 each) near the
  planned corridor K -> goal.
- ``narrow``: two large plates (cuboids) across the line K -> goal, side by side, that fill
  the walls' cross-section but for the slot between their parallel faces, ``2 * clearance
  + 0.4 .. 1.5`` wide; the slot lies off the line (the line runs 0.5-1.5 inside one plate),
  so that every path must turn aside and thread it.

Constructed scenes (``constructed(name)``, :data:`CONSTRUCTED`; no walls, the same start and
feed, the goal at (19, 0, 0) unless said): scenes where every MPE-MDA walk fails, greedy as
it is (docs/paper_notes.md, point 5), and the resolution-complete search does not:

- ``pocket``: a square tube around the line K -> goal, closed in its middle (a cup open
  toward the knee, another toward the goal); the way around the tube is free.
- ``gap``: a plate across the line K -> goal with one square hole (side 2) off the line.
- ``behind``: the goal 3.5 behind a 3 x 6 x 6 block centred on the line K -> goal.
- ``enclosed``: the goal (18, 0, 0) inside a closed shell of six plates: no path exists.

No obstacle (nor cloud) of a family comes within :data:`EXCLUSION` of the straight run (the
segment start -> K) or of the goal: measured with the scene's own exact distance d_obs (Section
II.C; the segment by its guaranteed lower bound :meth:`Scene.segment_distance`), and a draw
that violates it is rejected and drawn again.
"""

import math
from typing import Any, Callable, Dict, List, Optional, Tuple
import warnings

from mpemda_ros.scene import Pose, Scene, scene_from_dict
import numpy as np

__all__ = ['CONSTRUCTED', 'FAMILIES', 'constructed', 'generate', 'EXCLUSION', 'GOAL_BOX',
           'PAPER_WALLS', 'PAPER_SIZES', 'PRIMITIVE_TYPES', 'NARROW_CLEARANCE', 'NARROW_EXTRA',
           'NARROW_DEPTH']

#: The paper's start, straight feed length and knee K = start + straight_length * X.
START = (0.0, 0.0, 0.0)
STRAIGHT_LENGTH = 7.0
KNEE = (START[0] + STRAIGHT_LENGTH, START[1], START[2])

#: The four walls of config/paper_scene.yaml (the tests check they are the same).
PAPER_WALLS = (
    {'name': 'wall_y_min', 'point': [0.0, -4.0, 0.0], 'normal': [0.0, 1.0, 0.0]},
    {'name': 'wall_y_max', 'point': [0.0, 6.0, 0.0], 'normal': [0.0, -1.0, 0.0]},
    {'name': 'wall_z_min', 'point': [0.0, 0.0, -3.0], 'normal': [0.0, 0.0, 1.0]},
    {'name': 'wall_z_max', 'point': [0.0, 0.0, 4.0], 'normal': [0.0, 0.0, -1.0]},
)

#: The sizes of the paper's obstacles Obs1-Obs5 (Table 1), one per type (the tests check
#: them against config/paper_scene.yaml).
PAPER_SIZES = {
    'sphere': {'radius': 1.5},
    'cuboid': {'size': [2.0, 2.0, 2.0]},
    'cylinder': {'radius': 1.0, 'height': 5.0},
    'cone': {'radius': 1.5, 'height': 4.0},
    'incomplete_cylinder': {'radius': 2.0, 'height': 3.0, 'cut': 1.0},
}
PRIMITIVE_TYPES = tuple(PAPER_SIZES)

#: Goal box: (low, high) of x, y and z.
GOAL_BOX = ((16.0, 23.0), (-2.5, 3.5), (-2.0, 2.5))

#: No obstacle within this distance of the straight run or of the goal.
EXCLUSION = 1.2

#: Size factor of a primitive relative to the paper's of its type.
SCALE = (0.5, 1.5)

#: Number of primitives of ``paper`` (and ``sensor``) and of ``clutter`` (both included).
COUNT_PAPER = (3, 8)
COUNT_CLUTTER = (10, 20)

#: Spread (standard deviation of the offset across the line K -> goal) of the primitives'
#: centres, drawn once per scene, and the range of the centres' position along the line.
SPREAD = (1.0, 2.5)
ALONG = (0.05, 1.0)

#: Point-cloud blobs of ``sensor``: their number, points per blob, the spread of their
#: centres across the corridor, the standard deviations of a blob's points and the
#: inflation of its points (the node's default ``cloud.inflation``).
BLOBS = (1, 3)
BLOB_POINTS = (100, 2000)
BLOB_SPREAD = (0.3, 1.5)
BLOB_SIGMA = (0.1, 0.4)
BLOB_INFLATION = 0.1

#: ``narrow``: the clearance the gap is made for (PlannerConfig's default clearance, the
#: paper's 0.6; the tests check they agree), the extra width of the gap beyond twice it,
#: where the gap lies along K -> goal, how deep the line K -> goal runs inside the plate it
#: crosses (from the gap's edge), and the plates' sizes: length along the line, width from
#: the gap outward and extent along the gap. Width and extent reach past the walls from any
#: point of the goal box's corridor (the walls' cross-section is 10 x 7, its diagonal 12.2),
#: so that the gap is the only way through (test_scene_families checks it).
NARROW_CLEARANCE = 0.6
NARROW_EXTRA = (0.4, 1.5)
NARROW_ALONG = (0.35, 0.65)
NARROW_DEPTH = (0.5, 1.5)
NARROW_LENGTH = (1.5, 3.0)
NARROW_WIDTH = 16.0
NARROW_EXTENT = 30.0

#: Sampling spacing of the lower bound of the distance along the straight run.
SEGMENT_SPACING = 0.02

#: Draws of one obstacle before giving up (a family that needs more is a bug).
MAX_DRAWS = 10000


def _uniform(rng: np.random.Generator, bounds: Tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _count(rng: np.random.Generator, bounds: Tuple[int, int]) -> int:
    return int(rng.integers(bounds[0], bounds[1] + 1))


def random_rpy(rng: np.random.Generator) -> List[float]:
    """
    Return ``[phi_x, phi_y, phi_z]`` of a uniformly random rotation (Haar measure).

    In the Z-Y-X angles of Eq. 2 the Haar measure has density ``cos(phi_y)``: phi_x and
    phi_z are uniform on [-pi, pi) and ``sin(phi_y)`` is uniform on [-1, 1].
    """
    phi_x = float(rng.uniform(-math.pi, math.pi))
    phi_y = float(math.asin(rng.uniform(-1.0, 1.0)))
    phi_z = float(rng.uniform(-math.pi, math.pi))
    return [phi_x, phi_y, phi_z]


def _axes(direction: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the unit direction and two unit vectors across it (a right-handed frame)."""
    d = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, d)
    u /= np.linalg.norm(u)
    return d, u, np.cross(d, u)


def _body_centre(kind: str, sizes: Dict[str, Any]) -> np.ndarray:
    """Return a central point of a primitive in its body frame (docs/scene_format.md)."""
    if kind in ('sphere', 'cuboid'):
        return np.zeros(3)
    return np.array([0.0, 0.0, 0.5 * sizes['height']])


def _pose(centre: np.ndarray, rpy: List[float], body_centre: np.ndarray) -> Dict[str, Any]:
    """Return the pose mapping that puts ``body_centre`` at the world point ``centre``."""
    rotation = Pose.from_xyz_rpy([0.0, 0.0, 0.0], rpy).rotation
    xyz = centre - rotation @ body_centre
    return {'xyz': [float(v) for v in xyz], 'rpy': [float(v) for v in rpy]}


def _base(goal: np.ndarray) -> Dict[str, Any]:
    return {
        'frame_id': 'world',
        'start': list(START),
        'straight_length': STRAIGHT_LENGTH,
        'goal': [float(v) for v in goal],
        'walls': [dict(w, point=list(w['point']), normal=list(w['normal']))
                  for w in PAPER_WALLS],
        'obstacles': [],
    }


def _probe(obstacle: Dict[str, Any]) -> Scene:
    """Return a scene holding only ``obstacle`` (read by the scene loader itself)."""
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')       # a goal inside it is what the check rejects
        return scene_from_dict({'start': list(START), 'straight_length': STRAIGHT_LENGTH,
                                'goal': list(KNEE), 'obstacles': [obstacle]},
                               source='<scene_families>')


def clear_of_start_and_goal(obstacle: Dict[str, Any], goal: np.ndarray) -> bool:
    """
    Return True when ``obstacle`` keeps :data:`EXCLUSION` from the straight run and goal.

    The straight run start -> K is measured by the guaranteed lower bound of d_obs along it
    (:meth:`Scene.segment_distance`), the goal by its exact d_obs.
    """
    scene = _probe(obstacle)
    run = scene.segment_distance(np.array([START]), np.array([KNEE]), SEGMENT_SPACING)[0]
    return bool(run >= EXCLUSION and scene.distance(goal[None, :])[0] >= EXCLUSION)


def _inside_walls(point: np.ndarray) -> bool:
    """Return True when ``point`` lies in the free space of the paper's walls."""
    return bool(_WALLS.distance(point[None, :])[0] > 0.0)


#: The paper's walls alone (for the test that a centre lies between them).
_WALLS = scene_from_dict({'start': list(START), 'straight_length': STRAIGHT_LENGTH,
                          'goal': list(KNEE), 'walls': [dict(w) for w in PAPER_WALLS]},
                         source='<scene_families walls>')


def _draw_goal(rng: np.random.Generator) -> np.ndarray:
    return np.array([_uniform(rng, bounds) for bounds in GOAL_BOX])


def _draw_clear(rng: np.random.Generator, goal: np.ndarray,
                draw: Callable[[np.random.Generator], Optional[Dict[str, Any]]]
                ) -> Dict[str, Any]:
    """Draw obstacles with ``draw`` until one is clear of the straight run and the goal."""
    for _ in range(MAX_DRAWS):
        obstacle = draw(rng)
        if obstacle is not None and clear_of_start_and_goal(obstacle, goal):
            return obstacle
    raise RuntimeError('no clear obstacle in %d draws' % MAX_DRAWS)


def _primitives(rng: np.random.Generator, goal: np.ndarray,
                count: Tuple[int, int]) -> List[Dict[str, Any]]:
    """Draw the primitives of ``paper`` and ``clutter`` around the line K -> goal."""
    knee = np.array(KNEE)
    line = goal - knee
    _, u, v = _axes(line)
    spread = _uniform(rng, SPREAD)

    def draw(rng: np.random.Generator) -> Optional[Dict[str, Any]]:
        kind = PRIMITIVE_TYPES[int(rng.integers(len(PRIMITIVE_TYPES)))]
        scale = _uniform(rng, SCALE)
        sizes = {key: ([scale * e for e in value] if isinstance(value, list)
                       else scale * value) for key, value in PAPER_SIZES[kind].items()}
        rpy = random_rpy(rng)
        offset = rng.normal(0.0, spread, size=2)
        centre = knee + _uniform(rng, ALONG) * line + offset[0] * u + offset[1] * v
        if not _inside_walls(centre):
            return None
        return dict({'type': kind}, **sizes, pose=_pose(centre, rpy, _body_centre(kind, sizes)))

    out = []
    for i in range(_count(rng, count)):
        out.append(dict({'name': 'Obs%d' % (i + 1)}, **_draw_clear(rng, goal, draw)))
    return out


def _blobs(rng: np.random.Generator, goal: np.ndarray) -> List[Dict[str, Any]]:
    """Draw the point-cloud blobs of ``sensor`` near the corridor K -> goal."""
    knee = np.array(KNEE)
    line = goal - knee
    _, u, v = _axes(line)

    def draw(rng: np.random.Generator) -> Dict[str, Any]:
        points = _count(rng, BLOB_POINTS)
        offset = rng.normal(0.0, _uniform(rng, BLOB_SPREAD), size=2)
        centre = knee + _uniform(rng, ALONG) * line + offset[0] * u + offset[1] * v
        sigma = rng.uniform(BLOB_SIGMA[0], BLOB_SIGMA[1], size=3)
        cloud = centre + rng.normal(0.0, 1.0, size=(points, 3)) * sigma
        return {'type': 'cloud', 'points': cloud.tolist(), 'inflation': BLOB_INFLATION,
                'voxel_size': 0.0, 'pose': {'xyz': [0.0, 0.0, 0.0], 'rpy': [0.0, 0.0, 0.0]}}

    out = []
    for i in range(_count(rng, BLOBS)):
        out.append(dict({'name': 'cloud%d' % (i + 1)}, **_draw_clear(rng, goal, draw)))
    return out


def _narrow(rng: np.random.Generator, goal: np.ndarray) -> List[Dict[str, Any]]:
    """
    Draw the two plates of ``narrow``: parallel inner faces ``gap`` apart, off the line.

    Each plate's body axes are (along the line, across the gap, along the gap), so its inner
    face is the plane at ``gap / 2`` from the gap's middle on its side: the distance between
    the plates is exactly the gap. The gap's middle is ``gap / 2 + depth`` from the line
    K -> goal across it, so the line runs ``depth`` inside one plate.
    """
    knee = np.array(KNEE)
    line = goal - knee
    d, u0, v0 = _axes(line)

    def draw(rng: np.random.Generator) -> Tuple[Dict[str, Any], Dict[str, Any]]:
        gap = 2.0 * NARROW_CLEARANCE + _uniform(rng, NARROW_EXTRA)
        turn = float(rng.uniform(-math.pi, math.pi))
        u = math.cos(turn) * u0 + math.sin(turn) * v0
        w = np.cross(d, u)
        middle = knee + _uniform(rng, NARROW_ALONG) * line + \
            (0.5 * gap + _uniform(rng, NARROW_DEPTH)) * u
        size = [_uniform(rng, NARROW_LENGTH), NARROW_WIDTH, NARROW_EXTENT]
        rotation = np.eye(4)
        rotation[:3, :3] = np.stack([d, u, w], axis=1)
        rpy = [float(a) for a in Pose(rotation).to_rpy()]
        pair = []
        for side in (-1.0, 1.0):
            centre = middle + side * (0.5 * gap + 0.5 * size[1]) * u
            pair.append({'type': 'cuboid', 'size': list(size),
                         'pose': _pose(centre, rpy, np.zeros(3))})
        return tuple(pair)

    for _ in range(MAX_DRAWS):
        pair = draw(rng)
        if all(clear_of_start_and_goal(o, goal) for o in pair):
            return [dict({'name': 'Side%d' % (i + 1)}, **o) for i, o in enumerate(pair)]
    raise RuntimeError('no clear pair of cuboids in %d draws' % MAX_DRAWS)


def _family_paper(rng: np.random.Generator) -> Dict[str, Any]:
    goal = _draw_goal(rng)
    data = _base(goal)
    data['obstacles'] = _primitives(rng, goal, COUNT_PAPER)
    return data


def _family_clutter(rng: np.random.Generator) -> Dict[str, Any]:
    goal = _draw_goal(rng)
    data = _base(goal)
    data['obstacles'] = _primitives(rng, goal, COUNT_CLUTTER)
    return data


def _family_sensor(rng: np.random.Generator) -> Dict[str, Any]:
    data = _family_paper(rng)
    data['obstacles'] += _blobs(rng, np.array(data['goal']))
    return data


def _family_narrow(rng: np.random.Generator) -> Dict[str, Any]:
    goal = _draw_goal(rng)
    data = _base(goal)
    data['obstacles'] = _narrow(rng, goal)
    return data


_FAMILIES = {
    'paper': _family_paper,
    'clutter': _family_clutter,
    'sensor': _family_sensor,
    'narrow': _family_narrow,
}
#: The names of the families, in the order of the module docstring.
FAMILIES = tuple(_FAMILIES)


def generate(family: str, seed: int) -> Dict[str, Any]:
    """
    Return a random scene of ``family`` as a YAML scene mapping (docs/scene_format.md).

    Parameters
    ----------
    family : str
        One of :data:`FAMILIES`.
    seed : int
        Seed (>= 0) of the ``numpy.random.Generator`` that draws the scene: the same seed
        gives the same mapping.

    Returns
    -------
    dict
        Reads with :func:`mpemda_ros.scene.scene_from_dict`; plain lists and floats, so that
        ``yaml.safe_dump`` writes it as a scene file.

    Raises
    ------
    ValueError
        For an unknown family or a seed that is not a non-negative integer.

    """
    if family not in _FAMILIES:
        raise ValueError('unknown scene family %r (known: %s)' % (family, ', '.join(FAMILIES)))
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError('the seed must be a non-negative integer, got %r' % (seed,))
    return _FAMILIES[family](np.random.default_rng(int(seed)))


def _box(centre, size) -> Dict[str, Any]:
    """Return the mapping of an axis-aligned cuboid centred at ``centre``."""
    return {'type': 'cuboid', 'size': [float(v) for v in size],
            'pose': {'xyz': [float(v) for v in centre], 'rpy': [0.0, 0.0, 0.0]}}


def _constructed_scene(boxes, goal) -> Dict[str, Any]:
    """Return a scene mapping of cuboids ``(centre, size)``, without walls."""
    return {'frame_id': 'world', 'start': list(START), 'straight_length': STRAIGHT_LENGTH,
            'goal': [float(v) for v in goal], 'walls': [],
            'obstacles': [dict({'name': 'Box%d' % (i + 1)}, **_box(*b))
                          for i, b in enumerate(boxes)]}


def _pocket() -> Dict[str, Any]:
    half, thick, x0, x1 = 2.0, 0.5, 11.0, 15.0
    middle, length, span = 0.5 * (x0 + x1), x1 - x0, 2.0 * half + thick
    return _constructed_scene([((middle, 0, 0), (thick, span, span)),
                               ((middle, half, 0), (length, thick, span)),
                               ((middle, -half, 0), (length, thick, span)),
                               ((middle, 0, half), (length, span, thick)),
                               ((middle, 0, -half), (length, span, thick))], (19.0, 0.0, 0.0))


def _gap() -> Dict[str, Any]:
    x, thick, extent, hole_y, side = 13.0, 0.5, 6.0, 2.0, 2.0
    s = side / 2.0
    below, above = hole_y - s + extent, extent - hole_y - s       # the plate's two sides
    return _constructed_scene(
        [((x, (hole_y - s - extent) / 2, 0), (thick, below, 2 * extent)),
         ((x, (hole_y + s + extent) / 2, 0), (thick, above, 2 * extent)),
         ((x, hole_y, (s + extent) / 2), (thick, side, extent - s)),
         ((x, hole_y, -(s + extent) / 2), (thick, side, extent - s))], (19.0, 0.0, 0.0))


def _behind() -> Dict[str, Any]:
    return _constructed_scene([((14.0, 0, 0), (3.0, 6.0, 6.0))], (19.0, 0.0, 0.0))


def _enclosed() -> Dict[str, Any]:
    c, r, t = np.array([18.0, 0.0, 0.0]), 1.5, 0.3
    plates = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            centre = c.copy()
            centre[axis] += sign * r
            size = [2 * r + t] * 3
            size[axis] = t
            plates.append((centre, size))
    return _constructed_scene(plates, c)


_CONSTRUCTED = {'pocket': _pocket, 'gap': _gap, 'behind': _behind, 'enclosed': _enclosed}
#: The names of the constructed scenes, in the order of the module docstring.
CONSTRUCTED = tuple(_CONSTRUCTED)


def constructed(name: str) -> Dict[str, Any]:
    """
    Return a constructed scene (module docstring) as a YAML scene mapping.

    Raises
    ------
    ValueError
        For an unknown name.

    """
    if name not in _CONSTRUCTED:
        raise ValueError('unknown constructed scene %r (known: %s)' % (
            name, ', '.join(CONSTRUCTED)))
    return _CONSTRUCTED[name]()

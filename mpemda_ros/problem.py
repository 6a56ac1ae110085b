"""
The problem types: configuration, problem, path metrics, result and status.

They depend only on the scene. Every planner is a function
``plan(problem, cancel) -> PlanResult``. Failure is a value: a planner returns a result
whose ``status`` says what happened and whose ``reason`` says why; it never raises for a
bad problem and never hangs (step cap, cancel callback checked at every step).
"""

import dataclasses
import enum
import math
from typing import Any, Callable, Dict, Optional, Tuple

from mpemda_ros.scene import Scene
import numpy as np

#: A callable that returns True when the caller wants the planner to stop.
CancelCallback = Callable[[], bool]

AIM_DISTANCES = ('squared', 'euclidean')


class PlanStatus(enum.Enum):
    """Outcome of a planning request."""

    SUCCEEDED = 'SUCCEEDED'          # path found and all constraints of Eq. 8 hold
    NO_PATH = 'NO_PATH'              # no candidate left (all inside the clearance, ...)
    LOCAL_MINIMUM = 'LOCAL_MINIMUM'  # stalled: no progress toward the goal
    ORBITING = 'ORBITING'            # circling the goal without reaching it
    COLLISION = 'COLLISION'          # the path crosses an obstacle
    LIMIT_VIOLATED = 'LIMIT_VIOLATED'  # path found but a constraint of Eq. 8 fails
    CANCELLED = 'CANCELLED'          # the cancel callback asked to stop
    INVALID_INPUT = 'INVALID_INPUT'  # the problem or the configuration is invalid


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """
    The arm and the constraints of the problem (Eq. 8, 9; the paper's values).

    Attributes
    ----------
    psi_max_deg : float
        psi_max of Eq. 9-17 in degrees: the design angle of the selection ranges.
    psi_limit_deg : float
        The hard limit on every joint deflection psi_i (42.5 in the paper), degrees.
    link_length : float
        L, the length of one link.
    num_links : int
        N, the number of links.
    clearance : float
        The required minimum distance to the obstacles (0.6 in the paper).

    """

    psi_max_deg: float = 40.0
    psi_limit_deg: float = 42.5
    link_length: float = 2.0
    num_links: int = 8
    clearance: float = 0.6

    def validate(self) -> Optional[str]:
        """Return None when the values are valid, else the reason they are not."""
        numbers = {'psi_max_deg': self.psi_max_deg, 'psi_limit_deg': self.psi_limit_deg,
                   'link_length': self.link_length, 'clearance': self.clearance}
        for name, value in numbers.items():
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                return '%s must be a finite number, got %r' % (name, value)
        if not 0.0 < self.psi_max_deg < 90.0:
            return 'psi_max_deg must be in (0, 90), got %g' % self.psi_max_deg
        if self.psi_max_deg >= self.psi_limit_deg:
            return 'psi_max_deg (%g) must be below psi_limit_deg (%g)' % (
                self.psi_max_deg, self.psi_limit_deg)
        if self.psi_limit_deg >= 180.0:
            return 'psi_limit_deg must be below 180, got %g' % self.psi_limit_deg
        if self.link_length <= 0.0:
            return 'link_length must be positive, got %g' % self.link_length
        if not isinstance(self.num_links, int) or self.num_links < 1:
            return 'num_links must be an integer >= 1, got %r' % (self.num_links,)
        if self.clearance < 0.0:
            return 'clearance must be >= 0, got %g' % self.clearance
        return None


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """
    How much the planners search: the n grids, step caps, candidate counts and the budget.

    Attributes
    ----------
    n_sweep : tuple of float
        ``(start, stop, step)`` of the n grid that AUTO and ``--sweep`` run (stop included).
    vs_n_set : tuple of float
        The values of n_{w+1} that the variable-step planners choose from (Eq. 15-17).
    max_steps : int
        Step cap of the point-by-point planners.
    candidates : int
        Candidates spread evenly over one selection surface before the refinement.
    time_budget : float
        Seconds from the request to its result (> 0): AUTO, COMPLETE and the fallback
        return the best feasible path found within it, or a failure within it plus 10 %
        (:func:`mpemda_ros.pipeline.plan`).
    fallback : bool
        When the configured single variant finds no feasible path, go on with AUTO's
        staged search within the same budget (False: the variant's result as it is).
    complete_stage : bool
        AUTO runs the COMPLETE planner (:mod:`mpemda_ros.planners.complete`) while no
        MPE-MDA candidate is feasible (False: the MPE-MDA grid only).
    complete_improve : bool
        AUTO also runs COMPLETE after a feasible MPE-MDA candidate, until the deadline, and
        keeps its path when its J is higher (off by default: it spends the whole budget).

    """

    n_sweep: Tuple[float, float, float] = (1.0, 3.0, 0.1)
    vs_n_set: Tuple[float, ...] = (1.0, 2.0, 3.0)
    max_steps: int = 400
    candidates: int = 240
    time_budget: float = 1.0
    fallback: bool = True
    complete_stage: bool = True
    complete_improve: bool = False

    def validate(self) -> Optional[str]:
        """Return None when the values are valid, else the reason they are not."""
        if len(self.n_sweep) != 3 or not all(math.isfinite(v) for v in self.n_sweep):
            return 'n_sweep must be [start, stop, step] with finite values'
        start, stop, step = self.n_sweep
        if start < 1.0 or stop < start or step <= 0.0:
            return 'n_sweep needs 1 <= start <= stop and step > 0, got %s' % (self.n_sweep,)
        if (stop - start) / step > 1000:
            return 'n_sweep has more than 1000 values'
        if not self.vs_n_set or min(self.vs_n_set) < 1.0:
            return 'vs_n_set must hold values >= 1'
        if self.max_steps < 1:
            return 'max_steps must be >= 1'
        if not isinstance(self.candidates, int) or not 8 <= self.candidates <= 100000:
            return 'candidates must be an integer in [8, 100000]'
        if isinstance(self.time_budget, bool) or \
                not isinstance(self.time_budget, (int, float)) or \
                not math.isfinite(self.time_budget) or self.time_budget <= 0.0:
            return 'time_budget must be a finite number of seconds > 0, got %r' % (
                self.time_budget,)
        for name in ('fallback', 'complete_stage', 'complete_improve'):
            if not isinstance(getattr(self, name), bool):
                return '%s must be a bool, got %r' % (name, getattr(self, name))
        return None

    def n_grid(self) -> np.ndarray:
        """Return the n values of ``n_sweep``, stop included, shape (K,)."""
        start, stop, step = self.n_sweep
        count = int(math.floor((stop - start) / step + 1e-9)) + 1
        return np.round(start + step * np.arange(count), 10)


@dataclasses.dataclass(frozen=True)
class PaperReadings:
    """
    How the package reads the parts of the paper that are ambiguous (docs/paper_notes.md).

    Attributes
    ----------
    aim_distance : str
        ``'squared'`` (d_aim as printed in Section II.C) or ``'euclidean'`` (point 1).
    potential_join : str
        ``'paper'`` keeps the jump of Eq. 7 at d = 0.8, ``'continuous'`` removes it
        (point 3, :mod:`mpemda_ros.potential`).
    vs_rule : str
        How VS picks n_{w+1} (point 6): ``'greedy'`` (minimum E over the union of the caps:
        collapses to n = 1), ``'rate'`` (largest potential decrease per unit step length)
        or ``'lookahead'`` (the same over two steps).
    first_direction : tuple of float
        The fixed first direction of ES2/VS2 (the paper's (0, 0, 1); point 7).
    first_direction_mode : str
        ``'cap'``: the first selection cap is centred on ``first_direction``;
        ``'exact'``: the first step is taken exactly along it (point 7).
    backward_target : str
        Where the backward planners (ES2, ES3, VS2, VS3) are attracted to: ``'knee'``
        (the end of the straight feed, (7, 0, 0) in the paper) or ``'start'`` (point 7).
    final_connection : str
        ``'paper'``: stop when the target is within one step and join it straight
        (Section III); ``'in_range'``: join only when that closing segment lies inside the
        selection range (and, for backward plans, meets the straight feed within the
        first point's range), else keep stepping (point 5); ``'endgame'``: near the
        target, prefer the candidates from which that in-range closing is possible at the
        next step, then join as ``'paper'`` does.

    """

    aim_distance: str = 'squared'
    potential_join: str = 'paper'
    vs_rule: str = 'lookahead'
    first_direction: Tuple[float, float, float] = (0.0, 0.0, 1.0)
    first_direction_mode: str = 'cap'
    backward_target: str = 'knee'
    final_connection: str = 'paper'

    def validate(self) -> Optional[str]:
        """Return None when the values are valid, else the reason they are not."""
        if self.aim_distance not in AIM_DISTANCES:
            return 'aim_distance must be squared or euclidean, got %r' % (self.aim_distance,)
        direction = np.asarray(self.first_direction, dtype=float)
        if direction.shape != (3,) or not np.all(np.isfinite(direction)) or \
                np.linalg.norm(direction) < 1e-9:
            return 'first_direction must be a non-zero finite 3-vector'
        if self.first_direction_mode not in ('cap', 'exact'):
            return 'first_direction_mode must be cap or exact'
        if self.backward_target not in ('knee', 'start'):
            return 'backward_target must be knee or start'
        if self.potential_join not in ('paper', 'continuous'):
            return 'potential_join must be paper or continuous'
        if self.vs_rule not in ('greedy', 'rate', 'lookahead'):
            return 'vs_rule must be greedy, rate or lookahead'
        if self.final_connection not in ('paper', 'in_range', 'endgame'):
            return 'final_connection must be paper, in_range or endgame'
        return None


#: The groups of :class:`PlannerConfig`: attribute name -> type.
CONFIG_GROUPS = {'robot': RobotConfig, 'search': SearchConfig, 'readings': PaperReadings}


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """
    Parameters of every planner (defaults: the paper's values), in three groups.

    Build one from flat names with :meth:`from_flat` (``PlannerConfig.from_flat(
    variant='AUTO', clearance=0.8)``) and change one with :meth:`replace`; the node's
    parameters and the CLI's options use the same flat names (:meth:`flat`).

    Attributes
    ----------
    variant : str
        The name of a registered planner (:func:`mpemda_ros.pipeline.variants`; the
        pipeline checks it, this type does not know the registry).
    n : float
        Number of virtual small links per link (real, >= 1), Eq. 10-14.
    refine : bool
        Apply the J-optimal refinement to the planned path.
    body_clearance : bool
        Compute the whole-body clearance in the evaluation of the pipeline's ``plan``
        (``PathMetrics.min_body_clearance``, beyond Eq. 8; nan when False). The node plans
        without it and computes it once the path is published.
    robot : RobotConfig
        The arm and the constraints of the problem.
    search : SearchConfig
        How much the planners search.
    readings : PaperReadings
        The readings of the ambiguous parts of the paper.

    """

    variant: str = 'ES3'
    n: float = 1.5
    refine: bool = False
    body_clearance: bool = True
    robot: RobotConfig = RobotConfig()
    search: SearchConfig = SearchConfig()
    readings: PaperReadings = PaperReadings()

    @classmethod
    def from_flat(cls, **values: Any) -> 'PlannerConfig':
        """Return the default configuration with fields changed by their flat names."""
        return cls().replace(**values)

    def replace(self, **values: Any) -> 'PlannerConfig':
        """
        Return a copy with fields changed by their flat names (``clearance=0.8``).

        A group may also be given whole (``robot=RobotConfig(...)``).

        Raises
        ------
        TypeError
            For a name that is no field of the configuration or of its groups.

        """
        top: Dict[str, Any] = {}
        groups: Dict[str, Dict[str, Any]] = {}
        for name, value in values.items():
            group = _GROUP_OF.get(name)
            if group is None:
                raise TypeError('PlannerConfig has no field %r' % name)
            if group:
                groups.setdefault(group, {})[name] = value
            else:
                top[name] = value
        for group, changes in groups.items():
            top[group] = dataclasses.replace(top.get(group, getattr(self, group)), **changes)
        return dataclasses.replace(self, **top)

    def flat(self) -> Dict[str, Any]:
        """Return every field by its flat name (the groups' fields in place of the groups)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in CONFIG_GROUPS}
        for group in CONFIG_GROUPS:
            part = getattr(self, group)
            values.update({f.name: getattr(part, f.name) for f in dataclasses.fields(part)})
        return values

    def validate(self) -> Optional[str]:
        """
        Return None when the configuration is valid, else the reason it is not.

        Whether a planner is registered as ``variant`` is the registry's question
        (:func:`mpemda_ros.pipeline.unknown_variant`), asked by the pipeline and the shells.
        """
        if not isinstance(self.variant, str):
            return 'variant must be a string, got %r' % (self.variant,)
        if not isinstance(self.n, (int, float)) or not math.isfinite(self.n):
            return 'n must be a finite number, got %r' % (self.n,)
        if self.n < 1.0:
            return 'n must be >= 1, got %g' % self.n
        for group, kind in CONFIG_GROUPS.items():
            part = getattr(self, group)
            if not isinstance(part, kind):
                return '%s must be a %s, got %r' % (group, kind.__name__, part)
            reason = part.validate()
            if reason:
                return reason
        return None


def _group_of_fields() -> Dict[str, str]:
    """Return flat field name -> its group ('' for PlannerConfig's own fields)."""
    names = {f.name: '' for f in dataclasses.fields(PlannerConfig)}
    for group, kind in CONFIG_GROUPS.items():
        names.update({f.name: group for f in dataclasses.fields(kind)})
    return names


_GROUP_OF = _group_of_fields()


@dataclasses.dataclass(frozen=True)
class PlanningProblem:
    """
    One planning request.

    Attributes
    ----------
    scene : Scene
        Obstacles and walls; ``scene.distance`` is d_obs.
    start : ndarray, shape (3,)
        The start point: the tip's position with the arm straight along +X behind it.
    goal : ndarray, shape (3,)
        The target point of the tip.
    straight_length : float
        Length of the straight feed along +X from ``start`` before the planned part.
    config : PlannerConfig
        Planner parameters.
    goal_direction : ndarray, shape (3,), optional
        Approach direction at the goal (the goal pose's x axis) for ES2/VS2; None uses
        ``config.readings.first_direction``.
    committed : ndarray, shape (M, 3), optional
        The committed prefix beyond the straight feed (online replanning on a moving arm):
        the points of the current path after the knee, in path order, M >= 1. Its last row
        is the junction where the newly planned part begins, entered along the direction of
        the last prefix segment (:attr:`junction`, :attr:`junction_direction`). None is the
        paper's problem: the junction is the knee, entered along +X. Build it with
        :func:`cut_path` or :meth:`continuing`.

    """

    scene: Scene
    start: np.ndarray
    goal: np.ndarray
    straight_length: float
    config: PlannerConfig = PlannerConfig()
    goal_direction: Optional[np.ndarray] = None
    committed: Optional[np.ndarray] = None

    @classmethod
    def from_scene(cls, scene: Scene, config: Optional[PlannerConfig] = None,
                   **changes) -> 'PlanningProblem':
        """
        Return the problem of a scene: its start, goal and straight feed.

        Parameters
        ----------
        scene : Scene
            The scene (its ``start``, ``goal`` and ``straight_length`` are used).
        config : PlannerConfig, optional
            Base configuration (default ``PlannerConfig()``).
        **changes
            PlannerConfig fields to override by their flat names, e.g. ``variant='AUTO'``.

        """
        config = (config or PlannerConfig()).replace(**changes)
        return cls(scene=scene, start=np.asarray(scene.start, float),
                   goal=np.asarray(scene.goal, float),
                   straight_length=float(scene.straight_length), config=config)

    @property
    def knee(self) -> np.ndarray:
        """End of the straight feed, where the planned part begins, shape (3,)."""
        return np.asarray(self.start, float) + np.array([self.straight_length, 0.0, 0.0])

    @property
    def junction(self) -> np.ndarray:
        """
        Return where the planned part begins, shape (3,).

        The knee, or with a committed prefix its last row.
        """
        if self.committed is None:
            return self.knee
        return np.array(np.asarray(self.committed, float)[-1], float)

    @property
    def junction_direction(self) -> np.ndarray:
        """
        Return the unit incoming direction at the junction, shape (3,).

        +X (the straight feed) without a committed prefix, else the direction of the last
        prefix segment: the axis of the first planned point's selection range
        (2 psi_max / (n + 1) about it, :func:`mpemda_ros.selection.first_point_angle`).
        """
        if self.committed is None:
            return np.array([1.0, 0.0, 0.0])
        prefix = self.prefix
        delta = prefix[-1] - prefix[-2]
        return delta / float(np.linalg.norm(delta))

    @property
    def prefix(self) -> np.ndarray:
        """
        Return the fixed part of every path: start, knee and the committed rows, (K, 3).

        A row equal to its predecessor (the knee of a zero straight feed) is left out, as
        :func:`assemble_path` leaves it out, so a planned path begins with these rows.
        """
        return _distinct_rows(self._prefix_parts())

    @property
    def prefix_length(self) -> float:
        """
        Return the arc length of the prefix from the start point.

        ``straight_length`` plus the length of the committed polyline from the knee; it is
        part of P_long (Eq. 8) of every path of the problem.
        """
        return float(self.straight_length) + self.committed_length

    @property
    def committed_length(self) -> float:
        """Return the arc length of the committed polyline from the knee (0 without one)."""
        if self.committed is None:
            return 0.0
        rows = np.vstack([self.knee[None, :], np.asarray(self.committed, float)])
        return _polyline_length(rows)

    def continuing(self, path: np.ndarray, arc_length: float) -> 'PlanningProblem':
        """
        Return this problem with the prefix of ``path`` up to ``arc_length`` committed.

        ``path`` is a whole path of this problem's start and straight feed (as
        ``PlanResult.path``); the committed rows are :func:`cut_path`'s (None, the whole
        planned part free, while the tip is on the straight feed).
        """
        return dataclasses.replace(
            self, committed=cut_path(path, arc_length, self.straight_length))

    def _prefix_parts(self) -> list:
        """Return [start, knee(, committed)] as (k, 3) arrays."""
        parts = [np.asarray(self.start, float)[None, :], self.knee[None, :]]
        if self.committed is not None:
            parts.append(np.asarray(self.committed, float).reshape(-1, 3))
        return parts

    @property
    def length_bounds(self) -> Tuple[float, float]:
        """
        Bounds of P_long in Eq. 8: the straight distance start-goal and the feed reach.

        In the paper these are 20 and 23 = straight_length + N L: a longer path pushes the
        platform past its straight feed before the tip reaches the goal.
        """
        lower = float(np.linalg.norm(np.asarray(self.goal, float) - np.asarray(self.start, float)))
        upper = self.straight_length + self.config.robot.num_links * self.config.robot.link_length
        return lower, upper

    def validate(self) -> Optional[str]:
        """Return None when the problem is valid, else the reason it is not."""
        reason = self.config.validate()
        if reason:
            return reason
        for name in ('start', 'goal'):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                return '%s must be a finite 3-vector, got %r' % (name, getattr(self, name))
        if not math.isfinite(self.straight_length) or self.straight_length < 0.0:
            return 'straight_length must be finite and >= 0, got %r' % (self.straight_length,)
        if self.goal_direction is not None:
            direction = np.asarray(self.goal_direction, dtype=float)
            if direction.shape != (3,) or not np.all(np.isfinite(direction)) or \
                    np.linalg.norm(direction) < 1e-9:
                return 'goal_direction must be a non-zero finite 3-vector'
        if self.committed is not None:
            reason = self._committed_reason()
            if reason:
                return reason
            if np.linalg.norm(np.asarray(self.goal, float) - self.junction) < 1e-9:
                return 'the goal coincides with the end of the committed prefix'
        if np.linalg.norm(np.asarray(self.goal, float) - self.knee) < 1e-9:
            return 'the goal coincides with the end of the straight feed'
        return None

    def _committed_reason(self) -> Optional[str]:
        """Return None when ``committed`` is a valid prefix, else the reason it is not."""
        rows = np.asarray(self.committed, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != 3 or len(rows) < 1:
            return 'committed must be an (M, 3) array with M >= 1, got shape %s' % (
                rows.shape,)
        if not np.all(np.isfinite(rows)):
            return 'committed must hold finite points'
        steps = np.linalg.norm(np.diff(np.vstack([self.knee[None, :], rows]), axis=0), axis=1)
        if np.any(steps <= PREFIX_TOLERANCE):
            return 'committed has a segment shorter than %g (repeated point %d)' % (
                PREFIX_TOLERANCE, int(np.argmax(steps <= PREFIX_TOLERANCE)))
        return None


@dataclasses.dataclass(frozen=True)
class PathMetrics:
    """
    The honest evaluation of a path (see :mod:`mpemda_ros.evaluation`).

    Attributes
    ----------
    P_long : float
        Path length from the start point through the straight feed to the goal.
    max_psi_deg : float
        Largest joint deflection over the whole follow-the-leader motion, degrees.
    min_d_obs : float
        Smallest obstacle distance along the whole path (all segments, not only vertices).
    J : float
        Eq. 8 (0 when a constraint fails); ``J100`` = 100 J as Table 4 prints it.
    psi_ok, clearance_ok, length_ok : bool
        The three constraints of Eq. 8.
    feasible : bool
        All three constraints hold.
    min_body_clearance : float
        Smallest distance from any link to the obstacles over the motion (beyond the paper).
    platform_ok : bool
        The platform stays on its straight feed for the whole motion.

    """

    P_long: float
    max_psi_deg: float
    min_d_obs: float
    J: float
    J100: float
    psi_ok: bool
    clearance_ok: bool
    length_ok: bool
    feasible: bool
    min_body_clearance: float = float('nan')
    platform_ok: bool = True

    def as_dict(self) -> dict:
        """Return the metrics as a JSON-ready dict."""
        return {key: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                for key, v in dataclasses.asdict(self).items()}


@dataclasses.dataclass
class PlanResult:
    """
    Result of one planning request.

    Attributes
    ----------
    status : PlanStatus
        What happened.
    reason : str
        Why, in words (empty on plain success).
    variant : str
        The planner that produced ``path`` (for AUTO: the winning variant).
    n : float or None
        The n of that planner (None for VS and APF, whose step varies).
    path : ndarray, shape (K, 3)
        The whole path from the start point through the straight feed to the goal (may be
        partial on failure; empty (0, 3) when nothing was planned).
    metrics : PathMetrics or None
        The honest evaluation of ``path`` (None when there is no path to evaluate).
    planning_ms : float
        Wall time from the request to the evaluated result.
    sweep : tuple of PlanResult
        Every candidate that AUTO or a sweep evaluated (as in Fig. 10).
    steps : int
        Planner steps taken.
    info : dict
        Planner-specific extras (e.g. J before refinement).

    """

    status: PlanStatus
    reason: str = ''
    variant: str = ''
    n: Optional[float] = None
    path: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    metrics: Optional[PathMetrics] = None
    planning_ms: float = 0.0
    sweep: Tuple['PlanResult', ...] = ()
    steps: int = 0
    info: dict = dataclasses.field(default_factory=dict)

    @property
    def succeeded(self) -> bool:
        """Return True when the status is SUCCEEDED."""
        return self.status is PlanStatus.SUCCEEDED

    def as_dict(self) -> dict:
        """Return the result as a JSON-ready dict (the CLI's ``--json`` object)."""
        return {
            'status': self.status.value,
            'reason': self.reason,
            'variant': self.variant,
            'n': None if self.n is None else float(self.n),
            'path': np.asarray(self.path, float).tolist(),
            'metrics': None if self.metrics is None else self.metrics.as_dict(),
            'planning_ms': float(self.planning_ms),
            'steps': int(self.steps),
        }


def assemble_path(problem: PlanningProblem, planned: np.ndarray, forward: bool) -> np.ndarray:
    """
    Return the whole path start -> knee -> committed rows -> planned points, shape (K, 3).

    The planned points end on the goal (or, on failure, where the planner stopped).

    Parameters
    ----------
    problem : PlanningProblem
        Gives start, knee and the committed prefix.
    planned : ndarray, shape (P, 3)
        The discrete points in planning order (forward: the junction first; backward: the
        goal first).
    forward : bool
        Planning direction; backward points are reversed.

    """
    pts = np.asarray(planned, float)
    if not forward:
        pts = pts[::-1]
    return _distinct_rows(problem._prefix_parts() + [pts])


#: Committed rows closer than this to their predecessor are rejected, and a cut within it
#: of a vertex ends on that vertex (the junction direction needs a segment of some length).
PREFIX_TOLERANCE = 1e-9


def cut_path(path: np.ndarray, arc_length: float,
             straight_length: Optional[float] = None) -> Optional[np.ndarray]:
    """
    Return the committed rows of a whole path up to an arc length, shape (M, 3), or None.

    The rows are the vertices of ``path`` after the knee that lie before ``arc_length``
    (measured from ``path[0]`` along the path), then the point at ``arc_length``,
    interpolated on its segment (a vertex within :data:`PREFIX_TOLERANCE` of it ends the
    rows instead). An arc length beyond the path's end cuts at its last point.

    Parameters
    ----------
    path : ndarray, shape (K, 3)
        A whole path as ``PlanResult.path``: start, knee, then the rest.
    arc_length : float
        s, the arc length from ``path[0]`` (the tip's arc position, say).
    straight_length : float, optional
        The straight feed's length; None takes the length of the first segment (start to
        knee), which is the feed when it is not zero.

    Returns
    -------
    ndarray or None
        None when s is within the straight feed (s <= straight_length +
        :data:`PREFIX_TOLERANCE`): nothing beyond the knee is committed.

    """
    pts = np.asarray(path, float).reshape(-1, 3)
    if len(pts) < 2:
        return None
    arcs = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    feed = float(arcs[1]) if straight_length is None else float(straight_length)
    s = min(float(arc_length), float(arcs[-1]))
    if not s > feed + PREFIX_TOLERANCE:
        return None
    # The vertices after the knee: the knee is the vertex at arc length ``feed``.
    first = int(np.searchsorted(arcs, feed + PREFIX_TOLERANCE, side='right'))
    last = int(np.searchsorted(arcs, s - PREFIX_TOLERANCE, side='left'))
    rows = pts[first:last]
    segment = min(max(int(np.searchsorted(arcs, s, side='left')), 1), len(pts) - 1)
    span = float(arcs[segment] - arcs[segment - 1])
    t = (s - float(arcs[segment - 1])) / span if span > 0.0 else 1.0
    point = pts[segment - 1] + min(max(t, 0.0), 1.0) * (pts[segment] - pts[segment - 1])
    if last < len(pts) and abs(float(arcs[last]) - s) <= PREFIX_TOLERANCE:
        point = pts[last]
    return np.vstack([rows, point[None, :]])


def _distinct_rows(parts: list) -> np.ndarray:
    """Return the stacked parts without rows within 1e-12 of their predecessor."""
    path = np.vstack(parts)
    keep = np.ones(len(path), bool)
    keep[1:] = np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-12
    return path[keep]


def _polyline_length(rows: np.ndarray) -> float:
    """Return the length of a polyline (K, 3)."""
    return float(np.sum(np.linalg.norm(np.diff(rows, axis=0), axis=1)))

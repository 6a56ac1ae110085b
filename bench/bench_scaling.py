"""
How planning cost grows: with the number of obstacles and with the path length.

Run: ``python bench/bench_scaling.py [--quick] [--repeats R]``.

1. Obstacles: K = 1..400 random spheres and cuboids (half-size 0.15-0.35, fixed seed) in the
   paper's free box (x 8.5-18.5), at least 1.5 m plus their size from the end of the
   straight feed (7, 0, 0) and the goal (20, 0, 0); the paper's walls.
2. Path length: goal (D, 0, 0) for D = 10..80 with the same straight feed (7) and walls, the
   random obstacles spread along x at the paper's density (5 per 13 m) and
   N = round(8 (D - 7) / 13) links (>= 2), so that the arm reaches the goal as in the paper.

Each case is planned with ES3, n = 1.5 (R timed runs after one warm-up) and once more under
cProfile, whose aggregates split the time into distance (mpemda_ros/scene.py, with the numpy
it calls), motion (mpemda_ros/follow.py and sweep.py without their distance calls) and
planner (the rest: planner, selection, potential, evaluation bookkeeping). cProfile
inflates Python-heavy code, so the split is a proportion, not a time. Writes
``bench/results/scaling.json``.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)

import numpy as np  # noqa: E402

COUNTS = (1, 2, 5, 10, 20, 50, 100, 200, 400)
LENGTHS = (10, 20, 30, 40, 60, 80)
KNEE = np.array([7.0, 0.0, 0.0])


def random_obstacles(count: int, x_range, keep_clear, seed: int = 0) -> tuple:
    """
    Return ``count`` random spheres and cuboids in x_range x [-3.5, 5.5] x [-2.5, 3.5].

    Obstacles closer than 1.5 m (plus their size) to a point of ``keep_clear`` are redrawn.
    """
    from mpemda_ros.scene import Cuboid, Pose, Sphere
    rng = np.random.default_rng(seed)
    low = np.array([x_range[0], -3.5, -2.5])
    high = np.array([x_range[1], 5.5, 3.5])
    out = []
    while len(out) < count:
        c = rng.uniform(low, high)
        size = rng.uniform(0.15, 0.35)
        if any(np.linalg.norm(c - np.asarray(p)) < 1.5 + size * 1.8 for p in keep_clear):
            continue
        name = 'rand%d' % len(out)
        if rng.uniform() < 0.5:
            out.append(Sphere(radius=size, pose=Pose.from_xyz_rpy(c, [0, 0, 0]), name=name))
        else:
            rpy = rng.uniform(-np.pi, np.pi, 3)
            out.append(Cuboid(size=(2 * size,) * 3, pose=Pose.from_xyz_rpy(c, rpy), name=name))
    return tuple(out)


def time_case(problem, repeats: int) -> dict:
    """Plan ``repeats`` times and once under cProfile; return times, status and split."""
    from mpemda_ros.pipeline import plan
    result = plan(problem)
    times = []
    for _ in range(repeats):
        result = plan(problem)
        times.append(result.planning_ms)
    _r, st = common.profile_call(lambda: plan(problem))
    split = common.term_split(st)
    m = result.metrics
    return {'planning_ms': common.stats(times), 'status': result.status.value,
            'J100': None if m is None else m.J100,
            'feasible': bool(m is not None and m.feasible), 'split': split}


def run(repeats: int, quick: bool) -> dict:
    """Run both sweeps; return {'obstacles': [...], 'length': [...]}."""
    scene = common.paper_scene()
    goal = np.asarray(scene.goal, float)
    rows_k = []
    for k in (COUNTS[:5] if quick else COUNTS):
        obstacles = random_obstacles(k, (8.5, 18.5), [KNEE, goal])
        problem = common.problem_for(scene.replace(obstacles=obstacles), variant='ES3', n=1.5)
        row = dict(time_case(problem, repeats), obstacles=k)
        rows_k.append(row)
        print('K=%3d  median %.1f ms  %s' % (k, row['planning_ms']['median'], row['status']),
              flush=True)
    rows_d = []
    for d in (LENGTHS[:4] if quick else LENGTHS):
        count = max(1, int(round(5 * (d - 7) / 13.0)))
        links = max(2, int(round(8 * (d - 7) / 13.0)))
        g = np.array([float(d), 0.0, 0.0])
        obstacles = random_obstacles(count, (8.5, d - 1.5), [KNEE, g], seed=d)
        sc = scene.replace(obstacles=obstacles, goal=g)
        problem = common.problem_for(sc, variant='ES3', n=1.5, num_links=links)
        row = dict(time_case(problem, repeats), distance=d, obstacles=count, links=links)
        rows_d.append(row)
        print('D=%3d  median %.1f ms  %s' % (d, row['planning_ms']['median'], row['status']),
              flush=True)
    return {'obstacles': rows_k, 'length': rows_d}


def _j(value) -> str:
    # J of Eq. 8 explodes for nearly straight paths ((P_long - P_min)^3 in the denominator).
    return '-' if value is None else '%.3g' % value


def _split_cells(split: dict) -> list:
    total = max(split['total_ms'], 1e-9)
    dom = max(('distance', 'motion', 'planner'), key=lambda k: split[k + '_ms'])
    return ['%.0f%%' % (100 * split['distance_ms'] / total),
            '%.0f%%' % (100 * split['motion_ms'] / total),
            '%.0f%%' % (100 * split['planner_ms'] / total), dom]


def markdown(data: dict) -> str:
    """Return the two scaling tables."""
    headers = ['obstacles', 'median ms', 'p95 ms', 'status', 'J x 100', 'distance',
               'motion', 'planner', 'dominant']
    rows = [[r['obstacles'], common.fmt(r['planning_ms']['median'], 1),
             common.fmt(r['planning_ms']['p95'], 1), r['status'], _j(r['J100'])] +
            _split_cells(r['split']) for r in data['obstacles']]
    first = common.table(headers, rows, align='rrrlrrrrl')
    headers = ['goal distance', 'links N', 'obstacles', 'median ms', 'p95 ms', 'status',
               'J x 100', 'distance', 'motion', 'planner', 'dominant']
    rows = [[r['distance'], r['links'], r['obstacles'], common.fmt(r['planning_ms']['median'], 1),
             common.fmt(r['planning_ms']['p95'], 1), r['status'], _j(r['J100'])] +
            _split_cells(r['split']) for r in data['length']]
    second = common.table(headers, rows, align='rrrrrlrrrrl')
    return first + '\n\n' + second


def slope(xs, ys) -> float:
    """Return the log-log slope of ys against xs (the growth exponent)."""
    x, y = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    return float(np.polyfit(x, y, 1)[0]) if len(x) > 1 else float('nan')


def main() -> None:
    """Run the benchmark, print the tables and write the JSON."""
    args = common.base_parser(__doc__).parse_args()
    repeats = common.repeats_of(args)
    data = run(repeats, args.quick)
    text = markdown(data)
    k = data['obstacles']
    d = data['length']
    notes = (
        'ES3, n = 1.5, %d timed runs per case after one warm-up; planning_ms as plan() '
        'reports it. The distance / motion / planner shares come from one cProfile run of '
        'each case (see the module docstring).\n\n'
        '- Obstacles 1 -> %d: median %.1f -> %.1f ms (log-log slope %.2f); the distance '
        'share goes %.0f%% -> %.0f%%.\n'
        '- Goal distance %d -> %d: median %.1f -> %.1f ms (log-log slope %.2f); the motion '
        'share goes %.0f%% -> %.0f%%.' % (
            repeats, k[-1]['obstacles'], k[0]['planning_ms']['median'],
            k[-1]['planning_ms']['median'],
            slope([r['obstacles'] for r in k], [r['planning_ms']['median'] for r in k]),
            100 * k[0]['split']['distance_ms'] / k[0]['split']['total_ms'],
            100 * k[-1]['split']['distance_ms'] / k[-1]['split']['total_ms'],
            d[0]['distance'], d[-1]['distance'], d[0]['planning_ms']['median'],
            d[-1]['planning_ms']['median'],
            slope([r['distance'] for r in d], [r['planning_ms']['median'] for r in d]),
            100 * d[0]['split']['motion_ms'] / d[0]['split']['total_ms'],
            100 * d[-1]['split']['motion_ms'] / d[-1]['split']['total_ms']))
    common.report('scaling', '5. Scaling: obstacles and path length (ES3)', text,
                  dict(data, repeats=repeats), notes)


if __name__ == '__main__':
    main()

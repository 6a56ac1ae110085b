"""
Offline planning from the command line: ``mpemda-plan``.

Examples
--------
``mpemda-plan``                       plan the installed paper scene with ES3, n = 1.5
``mpemda-plan --variant AUTO --json`` all six variants over the n grid, best J, as JSON
``mpemda-plan --variant ES1 --sweep`` ES1 over its n grid, keep the best feasible path
``mpemda-plan --report``              a Table-4 style table of all ten algorithms
``mpemda-plan --plot paths.png``      the paths in 3D and d_obs against x_end (Fig. 10-12)
``mpemda-plan --json --motion``       adds the follow-the-leader motion and cable commands
``mpemda-plan --generate clutter --seed 3 --out scene.yaml``  writes a random scene file
``mpemda-plan --json > old.json; mpemda-plan --prefix old.json --prefix-arc 12``  plans a
continuation of the old path beyond its first 12 m (docs/scene_format.md, prefix files)

"""

import argparse
import json
import sys
import time
from typing import List, Optional, Sequence

from mpemda_ros import cables, follow, pipeline, plotting, scene_families
from mpemda_ros.problem import (
    cut_path, PlannerConfig, PlanningProblem, PlanResult, PlanStatus)
from mpemda_ros.resources import default_scene_path
from mpemda_ros.scene import load_scene, SceneError
import numpy as np
import yaml

#: Table 4 of the paper: P_long, max psi (deg), min d_obs, 100 J (None where not printed).
PAPER_TABLE4 = {
    'APF1': (16.71, 57.35, 0.17, None, None),
    'APF2': (23.62, 69.93, 0.60, None, None),
    'APF3': (25.06, 50.11, 1.16, None, None),
    'APF4': (20.82, 50.88, 0.27, None, None),
    'ES1': (22.5, 35.21, 1.03, 3.71, 1.9),
    'VS1': (22.17, 38.78, 0.9, 0.98, None),
    'ES2': (22.88, 37.88, 0.78, 0.11, 2.9),
    'VS2': (22.91, 39.21, 0.7, 0.01, None),
    'ES3': (20.73, 35.71, 0.95, 74.84, 1.5),
    'VS3': (20.74, 30.1, 0.84, 42.30, None),
}
REPORT_ORDER = ('APF1', 'APF2', 'APF3', 'APF4', 'ES1', 'VS1', 'ES2', 'VS2', 'ES3', 'VS3')


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``mpemda-plan``."""
    parser = argparse.ArgumentParser(
        prog='mpemda-plan', description='Plan MPE-MDA paths offline (no ROS needed).')
    parser.add_argument('--scene', default=None,
                        help='scene YAML file (default: the installed paper scene)')
    parser.add_argument('--variant', default='ES3', choices=pipeline.variants(),
                        help='planner (default ES3)')
    parser.add_argument('--n', type=float, default=1.5, help='small links per link (>= 1)')
    parser.add_argument('--n-sweep', type=float, nargs=3, metavar=('START', 'STOP', 'STEP'),
                        default=None, help='n grid for --sweep and AUTO')
    parser.add_argument('--aim-distance', choices=('squared', 'euclidean'), default='squared',
                        help='reading of d_aim (Section II.C)')
    parser.add_argument('--join', choices=('paper', 'continuous'), default='paper',
                        help='treatment of the jump of Eq. 7 at 0.8')
    parser.add_argument('--clearance', type=float, default=0.6)
    parser.add_argument('--sweep', action='store_true',
                        help='run the variant over its n grid and keep the best feasible path')
    parser.add_argument('--refine', action='store_true',
                        help='apply the J-optimal refinement to the result')
    parser.add_argument('--budget', type=float, metavar='S',
                        default=PlannerConfig().search.time_budget,
                        help='time budget of the request in seconds (AUTO, COMPLETE and the '
                        'fallback keep it; default %(default)g)')
    parser.add_argument('--fallback', action='store_true',
                        help='when the variant finds no feasible path, go on with the staged '
                        'search of AUTO within the budget (off: the variant as in the paper)')
    parser.add_argument('--json', action='store_true', help='print the result as JSON')
    parser.add_argument('--motion', action='store_true',
                        help='with --json: add the follow-the-leader motion')
    parser.add_argument('--feed-speed', type=float, default=0.5,
                        help='feed speed for the motion timing (m/s)')
    parser.add_argument('--report', action='store_true',
                        help='print a Table-4 style report of all ten algorithms')
    parser.add_argument('--plot', metavar='FILE', default=None,
                        help='draw the paths in 3D and d_obs against x_end')
    parser.add_argument('--generate', metavar='FAMILY', default=None,
                        help='write a random scene of FAMILY (%s) and exit' %
                        ', '.join(scene_families.FAMILIES))
    parser.add_argument('--seed', default=None, help='with --generate: the seed (>= 0)')
    parser.add_argument('--out', metavar='FILE', default=None,
                        help='with --generate: the scene file (default: standard output)')
    parser.add_argument('--prefix', metavar='FILE', default=None,
                        help='plan a continuation beyond a committed prefix: a YAML or JSON '
                        'file with the committed points after the knee (committed: [...]) '
                        'or a whole path (path: [...], as --json prints) with --prefix-arc')
    parser.add_argument('--prefix-arc', metavar='S', type=float, default=None,
                        help='with --prefix: commit the whole path of the file up to arc '
                        'length S from its start point (the output of a previous plan)')
    return parser


#: The keys of a prefix file with committed points (a whole path may come with the other
#: keys of the --json output, which are ignored).
PREFIX_KEYS = ('frame_id', 'committed')


def load_prefix(filename: str, arc_length: Optional[float],
                straight_length: float) -> Optional[np.ndarray]:
    """
    Return the committed rows (M, 3) of a prefix file (docs/scene_format.md), or None.

    ``committed: [[x, y, z], ...]``: the points after the knee, the junction last (no
    ``arc_length``). ``path: [[x, y, z], ...]``: a whole path from the start point (as the
    ``--json`` output holds it), cut at ``arc_length`` (required) by
    :func:`mpemda_ros.problem.cut_path`; None when that arc lies on the straight feed.

    Raises
    ------
    ValueError
        For a file that holds neither, a malformed array or a missing ``--prefix-arc``.
    OSError
        When the file cannot be read.

    """
    with open(filename, encoding='utf-8') as fh:
        try:
            data = yaml.safe_load(fh)
        except yaml.YAMLError as error:
            raise ValueError('%s: not YAML or JSON: %s' % (filename, error))
    if not isinstance(data, dict) or ('path' in data) == ('committed' in data):
        raise ValueError('%s: a prefix file holds either committed: [[x, y, z], ...] or '
                         'path: [[x, y, z], ...]' % filename)
    key = 'path' if 'path' in data else 'committed'
    if key == 'committed':
        unknown = sorted(set(data) - set(PREFIX_KEYS))
        if unknown:
            raise ValueError('%s: unknown keys %s' % (filename, ', '.join(unknown)))
    try:
        rows = np.asarray(data[key], dtype=float)
    except (TypeError, ValueError):
        raise ValueError('%s: %s must be a list of [x, y, z] points' % (filename, key))
    if rows.ndim != 2 or rows.shape[1] != 3 or len(rows) < 1 or \
            not np.all(np.isfinite(rows)):
        raise ValueError('%s: %s must be a non-empty list of finite [x, y, z] points' % (
            filename, key))
    if key == 'committed':
        if arc_length is not None:
            raise ValueError('--prefix-arc cuts a whole path (path: ...), not committed points')
        return rows
    if arc_length is None:
        raise ValueError('%s holds a whole path: give --prefix-arc S, the arc length to keep'
                         % filename)
    return cut_path(rows, arc_length, straight_length)


def generate_scene_file(args: argparse.Namespace) -> int:
    """Write the scene of ``--generate FAMILY --seed S`` to ``--out``; return the exit code."""
    try:
        seed = int(args.seed)
    except (TypeError, ValueError):
        seed = None
    try:
        if seed is None:
            raise ValueError('--generate needs --seed S, a non-negative integer, got %r'
                             % (args.seed,))
        data = scene_families.generate(args.generate, seed)
        text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
        if args.out is None:
            sys.stdout.write(text)
        else:
            with open(args.out, 'w', encoding='utf-8') as fh:
                fh.write(text)
    except (OSError, ValueError) as error:
        print('mpemda-plan: %s' % error, file=sys.stderr)
        return 2
    return 0


def make_problem(scene, variant: str, n: float, args: argparse.Namespace,
                 committed: Optional[np.ndarray] = None) -> PlanningProblem:
    """Return the planning problem of a scene, the options and a committed prefix."""
    changes = {'variant': variant, 'n': n, 'aim_distance': args.aim_distance,
               'potential_join': args.join, 'clearance': args.clearance,
               'refine': args.refine, 'time_budget': args.budget, 'fallback': args.fallback}
    if args.n_sweep is not None:
        changes['n_sweep'] = tuple(args.n_sweep)
    config = PlannerConfig.from_flat(**changes)
    return PlanningProblem(scene=scene, start=np.asarray(scene.start, float),
                           goal=np.asarray(scene.goal, float),
                           straight_length=float(scene.straight_length), config=config,
                           committed=committed)


def run_variant(problem: PlanningProblem, sweep: bool) -> PlanResult:
    """Plan one variant, over its n grid when ``sweep`` (MPE-MDA variants only)."""
    variant = problem.config.variant
    if sweep and variant in pipeline.variants(pipeline.MPE_MDA):
        return pipeline.sweep(problem, variant)
    return pipeline.plan(problem)


def report_rows(scene, args: argparse.Namespace) -> List[dict]:
    """Plan every algorithm of Table 4 (MPE-MDA variants over their n grid)."""
    rows = []
    for variant in REPORT_ORDER:
        problem = make_problem(scene, variant, args.n, args)
        result = run_variant(problem, sweep=True)
        rows.append({'variant': variant, 'result': result, 'paper': PAPER_TABLE4[variant]})
    return rows


def format_report(rows: Sequence[dict]) -> str:
    """Return the report as a Markdown table with the paper's values beside ours."""
    lines = [
        '| algorithm | n | P_long | max psi (deg) | min d_obs | J x 100 | feasible | status '
        '| paper: n | P_long | max psi | min d_obs | J x 100 |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|---|',
    ]
    for row in rows:
        result, paper = row['result'], row['paper']
        m = result.metrics
        n = '-' if result.n is None else '%.1f' % result.n
        if m is None:
            ours = '| - | - | - | - | no |'
        else:
            ours = '| %.2f | %.2f | %.2f | %.2f | %s |' % (
                m.P_long, m.max_psi_deg, m.min_d_obs, m.J100, 'yes' if m.feasible else 'no')
        paper_n = '-' if paper[4] is None else '%.1f' % paper[4]
        paper_j = '-' if paper[3] is None else '%.2f' % paper[3]
        lines.append('| %s | %s %s %s | %s | %.2f | %.2f | %.2f | %s |' % (
            row['variant'], n, ours, result.status.value, paper_n, paper[0], paper[1],
            paper[2], paper_j))
    best = [r['result'] for r in rows if r['variant'] in pipeline.variants(pipeline.MPE_MDA) and
            r['result'].metrics is not None and r['result'].metrics.feasible]
    if best:
        top = max(best, key=lambda r: r.metrics.J)
        lines.append('')
        lines.append('best MPE-MDA: %s (n=%s) J x 100 = %.2f; paper: ES3 (n=1.5) 74.84' % (
            top.variant, '-' if top.n is None else '%.1f' % top.n, top.metrics.J100))
    return '\n'.join(lines)


def summary_line(result: PlanResult) -> str:
    """Return the one-line summary that the node logs too."""
    m = result.metrics
    n = '-' if result.n is None else '%.2f' % result.n
    if m is None:
        return '%s %s n=%s: %s (%.1f ms)' % (
            result.status.value, result.variant, n, result.reason, result.planning_ms)
    text = '%s %s n=%s: P_long=%.3f max_psi=%.2f deg min_d_obs=%.3f J100=%.2f (%.1f ms)' % (
        result.status.value, result.variant, n, m.P_long, m.max_psi_deg, m.min_d_obs, m.J100,
        result.planning_ms)
    if result.reason:
        text += ' - ' + result.reason
    return text


def result_json(result: PlanResult, problem: PlanningProblem, motion: bool,
                feed_speed: float) -> dict:
    """Return the ``--json`` object (with ``motion`` when asked)."""
    data = result.as_dict()
    if problem.committed is not None:
        # The path begins with this much fixed prefix (start, knee, committed points).
        data['prefix_length'] = problem.prefix_length
    if 'J_before' in result.info:
        # The refinement's effect: J x 100 before and after, and its own time.
        data['refine'] = {key: result.info.get(key) for key in (
            'J_before', 'J_after', 'refine_ms', 'refined', 'refine_reason')}
    if motion and len(result.path) >= 2:
        arm = follow.ArmModel(num_links=problem.config.robot.num_links,
                              link_length=problem.config.robot.link_length)
        full = follow.compute_motion(result.path, arm, problem.straight_length,
                                     scene=problem.scene)
        data['motion'] = cables.motion_to_dict(full, cables.CableModel(), feed_speed)
    return data


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``mpemda-plan``; return the process exit code (0 on success, 1 if infeasible)."""
    args = build_parser().parse_args(argv)
    if args.generate is not None:
        return generate_scene_file(args)
    path = args.scene or default_scene_path()
    try:
        scene = load_scene(path)
    except (OSError, SceneError) as error:
        print('mpemda-plan: %s' % error, file=sys.stderr)
        return 2
    if args.report:
        started = time.perf_counter()
        rows = report_rows(scene, args)
        print(format_report(rows))
        print('report time: %.0f ms' % ((time.perf_counter() - started) * 1e3))
        if args.plot:
            plotting.plot_paths(scene, [r['result'] for r in rows], args.plot)
        return 0
    committed = None
    if args.prefix is not None or args.prefix_arc is not None:
        try:
            if args.prefix is None:
                raise ValueError('--prefix-arc needs --prefix FILE')
            committed = load_prefix(args.prefix, args.prefix_arc, scene.straight_length)
        except (OSError, ValueError) as error:
            print('mpemda-plan: %s' % error, file=sys.stderr)
            return 2
    problem = make_problem(scene, args.variant, args.n, args, committed)
    result = run_variant(problem, args.sweep)
    if args.json:
        print(json.dumps(result_json(result, problem, args.motion, args.feed_speed)))
    else:
        print(summary_line(result))
    if args.plot:
        results = list(result.sweep) if result.sweep else [result]
        plotting.plot_paths(scene, results if args.sweep or args.variant == 'AUTO'
                            else [result], args.plot)
    return 0 if result.status is PlanStatus.SUCCEEDED else 1


if __name__ == '__main__':
    sys.exit(main())

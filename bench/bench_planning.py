"""
Planning time of every variant on the paper scene, with the path metrics beside it.

Run: ``python bench/bench_planning.py [--quick] [--repeats R]`` (one core for BLAS).
ES1..VS3 plan with n = 1.5 (VS: n_1 = 1.5), APF1..APF4 with their defaults, AUTO runs the
six MPE-MDA variants over the n grid (1.0..3.0 step 0.1) and keeps the feasible path of
highest J; AUTO+refine adds the J-optimal refinement when mpemda_ros.refine exists.
``planning_ms`` is what ``plan()`` reports (request to the evaluated result) with the node's
configuration, ``PlannerConfig(body_clearance=False)``: the planned path with the Eq. 8
metrics (P_long, max psi over the whole motion, min d_obs along the path, J, feasible),
which is what the node publishes. The node computes the whole-body clearance (beyond Eq. 8,
not part of feasibility) after the path is out: ``body ms`` is its cost, timed separately
(``evaluate_path(..., body=True)`` minus ``body=False`` on the returned path), and the
``body clearance`` column its value. For the single variants ``search ms`` is the part
before the evaluation (``info['search_ms']``); ``eval ms`` is ``evaluate_path(problem, path,
body=False)`` on the returned path alone. Writes ``bench/results/planning.json``.
"""

import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)

GOAL_SINGLE_MS = 5.0
GOAL_AUTO_MS = 100.0


def cases():
    """Return the (label, config dict) of every benchmarked planner."""
    from mpemda_ros.pipeline import variants
    # common.problem_for starts from the node's configuration (module docstring).
    out = [(v, {'variant': v, 'n': 1.5}) for v in variants()]
    if common.refine_available():
        out.append(('AUTO+refine', {'variant': 'AUTO', 'refine': True}))
    return out


#: Rounds of the timed runs: each round runs a block of every case in turn.
ROUNDS = 4


def time_cases(problems: dict, repeats: int) -> dict:
    """
    Plan every case ``repeats`` times in rounds; return {label: (results, walls)}.

    Each of :data:`ROUNDS` rounds plans every case ``repeats / ROUNDS`` times in a row
    (after one untimed plan, so that each block starts warm), so that the minutes-long slow
    and fast phases of this shared VM fall on every case alike (measured: the same AUTO took
    84 ms and 127 ms in two windows a minute apart when each case ran all its repeats at
    once).
    """
    from mpemda_ros.pipeline import plan
    out = {label: ([], []) for label in problems}
    rounds = max(1, min(ROUNDS, repeats))
    for index in range(rounds):
        block = repeats // rounds + (1 if index < repeats % rounds else 0)
        for label, problem in problems.items():
            plan(problem)  # warm-up (imports, caches)
            for _ in range(block):
                t0 = time.perf_counter()
                result = plan(problem)
                out[label][1].append((time.perf_counter() - t0) * 1e3)
                out[label][0].append(result)
    return out


def case_row(problem, config: dict, results: list, wall: list, repeats: int) -> dict:
    """Return the row of one case from its timed results (and time its evaluation)."""
    from mpemda_ros.evaluation import evaluate_path
    result = results[-1]
    planning = [r.planning_ms for r in results]
    search = [r.info.get('search_ms') for r in results]
    evals, bodies = [], []
    reached = result.status.value in ('SUCCEEDED', 'LIMIT_VIOLATED', 'COLLISION')
    if len(result.path) >= 2 and reached:
        evals = common.time_ms(lambda: evaluate_path(problem, result.path, body=False),
                               max(5, repeats // 2))
        bodies = common.time_ms(lambda: evaluate_path(problem, result.path, body=True),
                                max(5, repeats // 2))
    m = result.metrics
    if m is not None and len(result.path) >= 2 and reached:
        # The whole-body clearance the node adds after publishing the path.
        body_m = evaluate_path(problem, result.path, body=True)
        m = dataclasses.replace(m, min_body_clearance=body_m.min_body_clearance)
    # AUTO's winner carries its share of the batch, not a search time of the request.
    search = [v for v in search if v is not None] if config['variant'] != 'AUTO' else []
    body = common.stats(bodies)
    if evals and bodies:
        body = {k: body[k] - common.stats(evals)[k] for k in ('median', 'p95')}
    return {'status': result.status.value, 'variant': result.variant, 'n': result.n,
            'planning_ms': common.stats(planning), 'wall_ms': common.stats(wall),
            'search_ms': common.stats(search) if search else None,
            'eval_ms': common.stats(evals), 'body_ms': body,
            'metrics': None if m is None else m.as_dict(),
            'steps': result.steps, 'reason': result.reason,
            'candidates': len(result.sweep), 'samples_ms': planning}


def run(repeats: int) -> dict:
    """Run every case; return {label: row}."""
    scene = common.paper_scene()
    configs = dict(cases())
    problems = {label: common.problem_for(scene, **config) for label, config in configs.items()}
    timed = time_cases(problems, repeats)
    rows = {}
    for label, (results, wall) in timed.items():
        rows[label] = case_row(problems[label], configs[label], results, wall, repeats)
        r = rows[label]
        print('%-12s %-15s median %8.1f ms  p95 %8.1f ms' % (
            label, r['status'], r['planning_ms']['median'], r['planning_ms']['p95']),
            flush=True)
    return rows


def markdown(rows: dict, repeats: int) -> str:
    """Return the markdown table of the rows."""
    from mpemda_ros.problem import PathMetrics
    headers = ['planner', 'n', 'median ms', 'p95 ms', 'search ms', 'eval ms', 'body ms',
               'status', 'P_long', 'max psi (deg)', 'min d_obs', 'J x 100', 'feasible',
               'body clearance']
    out = []
    for label, r in rows.items():
        m = PathMetrics(**r['metrics']) if r['metrics'] else None
        n = '-' if r['n'] is None else '%.1f' % r['n']
        if label.startswith('AUTO') and r['variant']:
            n = '%s n=%s' % (r['variant'], n)
        search = r.get('search_ms')
        out.append([label, n, common.fmt(r['planning_ms']['median'], 1),
                    common.fmt(r['planning_ms']['p95'], 1),
                    common.fmt(search['median'] if search else None, 1),
                    common.fmt(r['eval_ms']['median'], 1),
                    common.fmt(r['body_ms']['median'], 1), r['status']] +
                   common.metrics_cells(m) +
                   [common.fmt(m.min_body_clearance if m else None, 3)])
    return common.table(headers, out, align='llrrrrrlrrrrlr')


def goals(rows: dict, refine: bool) -> str:
    """Return the goal lines (met or not) of the rows."""
    from mpemda_ros.pipeline import MPE_MDA, variants
    family = variants(MPE_MDA)
    singles = {k: r for k, r in rows.items() if k in family and
               r['metrics'] and r['metrics']['feasible']} or \
        {k: r for k, r in rows.items() if k in family}
    best = min(singles, key=lambda k: singles[k]['planning_ms']['median'])
    t_best = singles[best]['planning_ms']
    t_auto = rows['AUTO']['planning_ms']
    split = singles[best]
    lines = [
        '- Goal "one MPE-MDA variant <= %.0f ms": fastest feasible is %s, median %.1f ms, '
        'p95 %.1f ms: **%s** (search %.1f ms, Eq. 8 evaluation %.1f ms; the whole-body '
        'clearance the node adds after publishing the path: %.1f ms).' % (
            GOAL_SINGLE_MS, best, t_best['median'], t_best['p95'],
            'met' if t_best['median'] <= GOAL_SINGLE_MS else 'not met',
            split['search_ms']['median'] if split.get('search_ms') else float('nan'),
            split['eval_ms']['median'], split['body_ms']['median']),
        '- Goal "AUTO <= %.0f ms": median %.0f ms, p95 %.0f ms (%d candidates): **%s** '
        '(%.1fx the goal).' % (
            GOAL_AUTO_MS, t_auto['median'], t_auto['p95'], rows['AUTO']['candidates'],
            'met' if t_auto['median'] <= GOAL_AUTO_MS else 'not met',
            t_auto['median'] / GOAL_AUTO_MS)]
    if refine:
        r = rows['AUTO+refine']
        t = r['planning_ms']
        line = '- AUTO+refine: median %.0f ms, p95 %.0f ms.' % (t['median'], t['p95'])
        if r['metrics'] and rows['AUTO']['metrics'] and \
                r['metrics']['J'] == rows['AUTO']['metrics']['J']:
            line += (' Its path and J equal those of AUTO: plan() did not apply the refinement '
                     '(mpemda_ros.refine exists but PlannerConfig(refine=True) is not wired '
                     'into plan() at this commit).')
        lines.append(line)
    else:
        lines.append('- AUTO+refine: not available (mpemda_ros.refine does not exist yet).')
    return '\n'.join(lines)


def main() -> None:
    """Run the benchmark, print the table and write the JSON."""
    args = common.base_parser(__doc__).parse_args()
    repeats = common.repeats_of(args)
    refine = common.refine_available()
    if not refine:
        print('AUTO+refine: not available (mpemda_ros.refine does not exist)')
    rows = run(repeats)
    text = markdown(rows, repeats)
    notes = ('%d timed runs per planner in %d rounds (each round: every planner in turn, '
             'one warm-up then its block of runs); planning_ms as plan() reports it '
             'with the node configuration (request to the Eq. 8-evaluated path; the '
             'whole-body clearance, which the node computes after publishing the path, is '
             'the separate "body ms" column); paper scene, n = 1.5 for the single ES/VS '
             'variants.\n\n' % (repeats, min(ROUNDS, repeats))) + goals(rows, refine)
    common.report('planning', '1. Planning time per variant (paper scene)', text,
                  {'repeats': repeats, 'refine_available': refine, 'rows': rows}, notes)


if __name__ == '__main__':
    main()

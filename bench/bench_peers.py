"""
Peers on the paper problem: OMPL RRTConnect and BIT* against MPE-MDA AUTO, same metrics.

Run: ``python bench/bench_peers.py [--quick] [--repeats R]`` (needs ``pip install ompl``;
without it the benchmark says so and writes a result that records the skip).

The problem is the paper's: the planned part starts at the end of the straight feed
(7, 0, 0) and ends at the goal (20, 0, 0), in the free box x in [7, 21], y in [-4, 6],
z in [-3, 4] (the walls). The OMPL set-up is bench/ompl_peers.py's, which bench_scenes.py
shares: RealVectorStateSpace(3), a state is valid when our exact
``scene.distance(point) > c`` (c = 0.6, and 0.95 as in the earlier reference runs: a margin that
leaves room for J), a motion is valid when sphere tracing on that exact distance never
comes within ``ompl_peers.SPHERE_EPS`` of c (no sampling gap: d_obs >= c along the whole
segment). RRTConnect stops at its first solution, BIT* runs its full budget (1 s; and
shorter budgets to find the time BIT* needs to reach our J). Every solution goes through
OMPL's PathSimplifier (simplifyMax, then smoothBSpline); then the straight feed from the
start point (0, 0, 0) is prepended and the whole path is evaluated with OUR
follow-the-leader metrics (``common.evaluate``: P_long, max psi over the motion, min d_obs
along all segments, J of Eq. 8). The OMPL RNG is seeded once (``RNG.setSeed``) so that a
run of the whole benchmark repeats the same sample sequence (BIT* stops on a time budget,
so its iteration count still depends on the machine's load). Our time is ``plan()``'s with
the node's configuration (the path with its Eq. 8 metrics; ``common.NODE_CONFIG``), like
the peers' solve + simplify time without our evaluation; the whole-body clearance of every
path, ours included, is computed outside the timing. Writes ``bench/results/peers.json``.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)
import numpy as np  # noqa: E402
import ompl_peers  # noqa: E402,I100

#: The OMPL RNG seed (set once per process: OMPL seeds each planner's RNG from it).
SEED = 1
#: RRTConnect stops at its first solution; this caps its solve.
RRT_TIMEOUT_S = 10.0


def run_peer(mods, problem, planner: str, clearance: float, budget_s: float,
             repeats: int) -> dict:
    """Run one OMPL configuration ``repeats`` times; return times, metrics and counts."""
    runs = []
    for _ in range(repeats):
        r = ompl_peers.solve_once(mods, problem, planner, clearance, budget_s)
        m = common.evaluate(problem, r.pop('path'))
        r['metrics'] = None if m is None else m.as_dict()
        runs.append(r)
    solved = [r for r in runs if r['metrics'] is not None]
    feasible = [r for r in solved if r['metrics']['feasible']]

    def metric(key, subset):
        return common.stats([r['metrics'][key] for r in subset])

    total_checks = sum(r['checks'] for r in runs)
    return {
        'planner': planner, 'clearance': clearance, 'budget_s': budget_s, 'runs': repeats,
        'solved': len(solved), 'feasible': len(feasible),
        'solve_ms': common.stats([r['solve_ms'] for r in runs]),
        'simplify_ms': common.stats([r['simplify_ms'] for r in solved]),
        'total_ms': common.stats([r['total_ms'] for r in runs]),
        'checks': common.stats([r['checks'] for r in runs]),
        'ms_per_check': sum(r['total_ms'] for r in runs) / max(total_checks, 1),
        'P_long': metric('P_long', solved), 'max_psi_deg': metric('max_psi_deg', solved),
        'min_d_obs': metric('min_d_obs', solved), 'J100': metric('J100', solved),
        'J100_feasible': metric('J100', feasible),
        'body_clearance': metric('min_body_clearance', solved),
        'samples': runs}


def run_ours(scene, repeats: int) -> dict:
    """Time AUTO (and AUTO+refine when available) on the same scene."""
    cases = [('AUTO', {'variant': 'AUTO'})]
    if common.refine_available():
        cases.append(('AUTO+refine', {'variant': 'AUTO', 'refine': True}))
    out = {}
    for label, config in cases:
        problem = common.problem_for(scene, **config)
        result = common.plan(problem)
        times = []
        for _ in range(repeats):
            result = common.plan(problem)
            times.append(result.planning_ms)
        metrics = result.metrics
        if metrics is not None and len(result.path) >= 2:
            # The whole-body clearance, as for the peers' paths (not timed: the node
            # computes it after publishing the path).
            metrics = common.evaluate(problem, result.path)
        out[label] = {'planning_ms': common.stats(times), 'status': result.status.value,
                      'variant': result.variant, 'n': result.n,
                      'metrics': None if metrics is None else metrics.as_dict()}
        print('%-12s median %.0f ms J x 100 %.2f' % (
            label, out[label]['planning_ms']['median'],
            result.metrics.J100 if result.metrics else float('nan')), flush=True)
    return out


def peer_label(row: dict) -> str:
    """Return the table label of a peer row."""
    budget = 'first solution' if row['planner'] == 'RRTConnect' else '%g s' % row['budget_s']
    return '%s (%s), c = %.2f' % (row['planner'], budget, row['clearance'])


def markdown(peers: list, ours: dict) -> str:
    """Return the two tables: peers with our metrics, and the time ratios."""
    headers = ['planner', 'median ms', 'p95 ms', 'solve ms (median)', 'feasible / runs',
               'P_long', 'max psi (deg)', 'min d_obs', 'J x 100 (median)',
               'J x 100 (best)', 'body clearance']
    rows = []
    for label, r in ours.items():
        m = r['metrics'] or {}
        rows.append(['MPE-MDA %s (%s n=%s)' % (label, r['variant'], r['n']),
                     common.fmt(r['planning_ms']['median'], 0),
                     common.fmt(r['planning_ms']['p95'], 0), '-',
                     '%d / %d (deterministic)' % (int(bool(m.get('feasible'))), 1),
                     common.fmt(m.get('P_long')), common.fmt(m.get('max_psi_deg')),
                     common.fmt(m.get('min_d_obs'), 3), common.fmt(m.get('J100')),
                     common.fmt(m.get('J100')), common.fmt(m.get('min_body_clearance'), 3)])
    for r in peers:
        rows.append([peer_label(r), common.fmt(r['total_ms']['median'], 0),
                     common.fmt(r['total_ms']['p95'], 0),
                     common.fmt(r['solve_ms']['median'], 1),
                     '%d / %d' % (r['feasible'], r['runs']),
                     common.fmt(r['P_long']['median']), common.fmt(r['max_psi_deg']['median']),
                     common.fmt(r['min_d_obs']['median'], 3), common.fmt(r['J100']['median']),
                     common.fmt(r['J100']['max']), common.fmt(r['body_clearance']['median'], 3)])
    first = common.table(headers, rows, align='l' + 'r' * 3 + 'l' + 'r' * 6)
    headers = ['ours', 'peer', 'our J x 100', 'peer median J x 100', 'better J',
               'our median ms', 'peer median ms', 'time ratio ours / peer']
    rows = []
    for label, r in ours.items():
        j_ours = (r['metrics'] or {}).get('J100', 0.0)
        t_ours = r['planning_ms']['median']
        for p in peers:
            j_peer = p['J100']['median'] if p['solved'] else 0.0
            j_peer = 0.0 if not np.isfinite(j_peer) else j_peer
            better = 'ours' if j_ours >= j_peer else 'peer'
            rows.append([label, peer_label(p), common.fmt(j_ours), common.fmt(j_peer), better,
                         common.fmt(t_ours, 0), common.fmt(p['total_ms']['median'], 0),
                         common.fmt(t_ours / p['total_ms']['median'], 3)])
    second = common.table(headers, rows, align='llrrlrrr')
    return first + '\n\n' + second


def time_to_match(peers: list, ours: dict) -> str:
    """Return the lines: the smallest BIT* budget whose median J reaches ours."""
    lines = []
    for label, r in ours.items():
        j_ours = (r['metrics'] or {}).get('J100', 0.0)
        for clearance in sorted({p['clearance'] for p in peers}):
            bit = sorted([p for p in peers if p['planner'] == 'BITstar' and
                          p['clearance'] == clearance], key=lambda p: p['budget_s'])
            if not bit:
                continue
            hit = [p for p in bit if p['solved'] and np.isfinite(p['J100']['median']) and
                   p['J100']['median'] >= j_ours]
            if hit:
                p = hit[0]
                lines.append(
                    '- %s (J x 100 = %.2f, %.0f ms) vs BIT* at c = %.2f: the smallest budget '
                    'tried whose median J reaches ours is %g s (median %.0f ms with '
                    'simplification, J x 100 = %.2f): ours takes %.2fx its time.' % (
                        label, j_ours, r['planning_ms']['median'], clearance, p['budget_s'],
                        p['total_ms']['median'], p['J100']['median'],
                        r['planning_ms']['median'] / p['total_ms']['median']))
            else:
                lines.append('- %s (J x 100 = %.2f) vs BIT* at c = %.2f: no budget tried (up '
                             'to %g s) reaches our J in the median.' % (
                                 label, j_ours, clearance, bit[-1]['budget_s']))
    return '\n'.join(lines)


def run(repeats: int, quick: bool) -> dict:
    """Run ours and the peers; return the result data (None for peers without OMPL)."""
    scene = common.paper_scene()
    problem = common.problem_for(scene, variant='AUTO')
    ours = run_ours(scene, repeats)
    mods = ompl_peers.modules()
    if mods is None:
        return {'ours': ours, 'peers': None}
    ompl_peers.quiet(mods[2], SEED)
    configs = [('RRTConnect', 0.6, RRT_TIMEOUT_S), ('RRTConnect', 0.95, RRT_TIMEOUT_S),
               ('BITstar', 0.6, 1.0), ('BITstar', 0.95, 1.0)]
    if not quick:
        configs += [('BITstar', 0.95, 0.1), ('BITstar', 0.95, 0.25)]
    peers = []
    for planner, clearance, budget in configs:
        row = run_peer(mods, problem, planner, clearance, budget, repeats)
        peers.append(row)
        print('%-40s total median %7.0f ms feasible %d/%d J x 100 median %.2f' % (
            peer_label(row), row['total_ms']['median'], row['feasible'], row['runs'],
            row['J100']['median']), flush=True)
    return {'ours': ours, 'peers': peers}


def main() -> None:
    """Run the benchmark, print the tables and write the JSON."""
    args = common.base_parser(__doc__).parse_args()
    repeats = common.repeats_of(args)
    data = run(repeats, args.quick)
    ours, peers = data['ours'], data['peers']
    title = '2. Peers: OMPL RRTConnect and BIT* with our metrics (paper problem)'
    if peers is None:
        text = ('OMPL is not installed (`pip install ompl` failed or was not run): the peer '
                'comparison was skipped.')
        print(text)
        common.report('peers', title, text, {'ompl': None, 'ours': ours})
        return
    text = markdown(peers, ours)
    checks = [p['ms_per_check'] for p in peers]
    notes = (
        '%d runs per OMPL configuration; OMPL times are solve + simplifyMax + smoothBSpline '
        '(median ms); "feasible / runs" counts the runs whose whole path meets all three '
        'constraints of Eq. 8 (max psi < 42.5 deg, min d_obs > 0.6, 20 < P_long < 23) under '
        'our follow-the-leader evaluation; J x 100 (median) is over the solved runs (0 for '
        'an infeasible path). c is the clearance of the OMPL validity check; every path is '
        'evaluated against the paper clearance 0.6. Motions are checked by sphere tracing on '
        'the exact distance (a step of d - c, invalid when d - c < %g m). The OMPL time is '
        'dominated by our Python distance callback (scene.distance on one point per state '
        'check or trace step): OMPL spends %.3f-%.3f ms per distance evaluation in all, so '
        'a C++ collision checker would make OMPL many times faster; the evaluation counts '
        'are in the JSON.\n\n' % (
            repeats, ompl_peers.SPHERE_EPS, min(checks), max(checks))
    ) + time_to_match(peers, ours)
    common.report('peers', title, text, {'ompl': ompl_peers.version(),
                                         'motion_check': 'sphere tracing',
                                         'sphere_eps': ompl_peers.SPHERE_EPS, 'seed': SEED,
                                         'ours': ours, 'peers': peers}, notes)
    # OMPL's nanobind bindings report leaked instances at interpreter exit (harmless but
    # alarming in the bench log): leave without the interpreter teardown.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == '__main__':
    main()

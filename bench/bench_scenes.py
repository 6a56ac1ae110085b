"""
Scene families: the share of seeded scenes each method solves, how fast, and its J.

Run: ``python bench/bench_scenes.py [--quick] [--scenes N] [--jobs J]``.

For each family of ``mpemda_ros.scene_families`` (paper, clutter, sensor, narrow) and the
seeds 0 .. N - 1 (default 100; 10 with ``--quick``), every method of :data:`METHODS` plans
the scene. A scene counts as solved by a method when its path ends at the goal and meets
all three constraints of Eq. 8 under the honest follow-the-leader evaluation
(``common.evaluate``: ``evaluate_path(problem, path, body=True)``, feasible =
``metrics.feasible``, the paper's limits and clearance 0.6 for every method). The time of a
method is its wall time to its first feasible path; at a budget b a scene counts as solved
when that time is <= b (an anytime method, BIT*, reports the solution it had at each of
:data:`BIT_CHECKPOINTS_S`, simplified, at that budget plus its simplification time).

* ES3 n = 1.2 alone (no fallback) and AUTO as it was before the time budget
  (:data:`AUTO_BEFORE_CONFIG`: the MPE-MDA grid, no COMPLETE stage, no deadline):
  ``common.plan`` with the node's configuration (``common.NODE_CONFIG``).
* The pipeline (:data:`PIPELINE_CONFIG`): ES3 n = 1.2 with its fallback to the staged
  AUTO, ``complete_improve`` and the refinement in a 1 s budget; its time is that to its
  first feasible path, its J that of the path it returns.
* OMPL RRTConnect (first solution, capped at :data:`RRT_CAP_S`) and BIT*
  (:data:`BIT_BUDGET_S`) at the clearance margins :data:`OMPL_CLEARANCES`, set up, checked
  (sphere tracing on the exact distance), simplified and evaluated as in bench_peers
  (bench/ompl_peers.py); their time is solve + simplification.

Writes ``bench/results/scenes.json`` (summary), ``bench/results/scenes_rows.jsonl`` (every
scene and method, one scene a line), ``bench/results/scenes.md`` and the plot of the share
solved against the budget ``bench/results/scenes_budget.png``.

Every path a method has feasible (each BIT* checkpoint's too) also goes through the node's
last check before publication, :func:`mpemda_ros.invariants.check_plan`, with the motion the
node would publish (:func:`mpemda_ros.node.planning.plan_motion`) and the bench's metrics as
the claims; the table counts the paths it rejects, per method (the goal: none).
"""

import dataclasses
import functools
import importlib.util
import json
import multiprocessing
import os
import sys
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)
from mpemda_ros import invariants  # noqa: E402,I100
from mpemda_ros.node.planning import plan_motion  # noqa: E402
from mpemda_ros.problem import PlanResult, PlanStatus  # noqa: E402
import numpy as np  # noqa: E402
import ompl_peers  # noqa: E402,I100
# Imported once before the workers fork, as in a node that has refined before: the
# refinement imports it on first use (0.7-2 s), which would count in one scene's budget.
import scipy.optimize  # noqa: E402,F401,I100
from mpemda_ros import kernels  # noqa: E402,I100

# The compiled path loaded before the workers fork too, as in a node that has run for a
# second (its loading, 0.5-1 s from the cache, would fall in one scene's budget of every
# worker); MPEMDA_COMPILED=off benchmarks the numpy path.
if kernels.mode() != 'off':
    kernels.load()

FAMILIES = ('paper', 'clutter', 'sensor', 'narrow')
SCENES = 100
QUICK_SCENES = 10
#: The budgets of the share-solved plot (s).
BUDGETS_S = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0)
#: The clearance margins c of the OMPL validity and motion checks.
OMPL_CLEARANCES = (0.6, 0.8, 1.0)
#: RRTConnect stops at its first solution; this caps its solve (s).
RRT_CAP_S = 2.0
#: BIT*'s budget (s) and the budgets at which its best-so-far solution is taken.
BIT_BUDGET_S = 1.0
BIT_CHECKPOINTS_S = (0.1, 0.25, 1.0)
#: The OMPL RNG seed, set once in each worker process.
SEED = 1
#: A path ends at the goal when its last point is this close (m).
GOAL_TOLERANCE = 1e-6
#: The pipeline: ES3 n = 1.2 with its fallback to the staged AUTO (MPE-MDA grid, then
#: COMPLETE while nothing is feasible) in a 1 s budget, going on after a feasible path for a
#: higher J (``complete_improve``), with the J-optimal refinement and its share of the budget.
PIPELINE_CONFIG = {'variant': 'ES3', 'n': 1.2, 'fallback': True, 'time_budget': 1.0,
                   'complete_improve': True, 'refine': True}
#: AUTO as it was before the time budget and the COMPLETE stage: the MPE-MDA grid alone,
#: with no deadline.
AUTO_BEFORE_CONFIG = {'variant': 'AUTO', 'complete_stage': False, 'time_budget': 3600.0}
#: The metrics kept of each solution in the per-scene rows (rounded to 4 decimals).
METRIC_KEYS = ('P_long', 'max_psi_deg', 'min_d_obs', 'J100', 'min_body_clearance')


# ---------------------------------------------------------------------------------------
# Methods: problem -> (whole path or None, seconds to it), a list of them in time order
# (anytime), or None (not run)
# ---------------------------------------------------------------------------------------

def _timed(stage, problem) -> tuple:
    """Run ``stage(problem) -> PlanResult``; return (its path or None, wall seconds)."""
    t0 = time.perf_counter()
    result = stage(problem)
    seconds = time.perf_counter() - t0
    return (result.path if len(result.path) >= 2 else None), seconds


def plan_variant(problem, **config) -> tuple:
    """Plan with ``common.plan`` and the problem's configuration changed by ``config``."""
    changed = dataclasses.replace(problem, config=problem.config.replace(**config))
    return _timed(common.plan, changed)


def plan_pipeline(problem) -> tuple:
    """
    Plan with the pipeline (:data:`PIPELINE_CONFIG`): (path or None, seconds to it).

    The time is that of the first feasible path (``info['first_feasible_ms']``) when the
    result records it, else the whole request's.
    """
    changed = dataclasses.replace(problem, config=problem.config.replace(**PIPELINE_CONFIG))
    t0 = time.perf_counter()
    result = common.plan(changed)
    seconds = time.perf_counter() - t0
    first = result.info.get('first_feasible_ms')
    if first is not None:
        seconds = min(seconds, first / 1e3)
    return (result.path if len(result.path) >= 2 else None), seconds


_OMPL = []   # the OMPL modules of this process, once loaded


def _ompl():
    """Return OMPL's modules (None without OMPL), seeding its RNG on the first call."""
    if not _OMPL:
        mods = ompl_peers.modules()
        if mods is not None:
            ompl_peers.quiet(mods[2], SEED)
        _OMPL.append(mods)
    return _OMPL[0]


def ompl_rrt(problem, clearance: float):
    """Return the first solution of RRTConnect, simplified: (path or None, seconds)."""
    mods = _ompl()
    if mods is None:
        return None
    r = ompl_peers.solve_once(mods, problem, 'RRTConnect', clearance, RRT_CAP_S)
    return r['path'], r['total_ms'] / 1e3


def ompl_bit(problem, clearance: float):
    """Return the best-so-far solution of BIT* at each checkpoint, simplified, in order."""
    mods = _ompl()
    if mods is None:
        return None
    r = ompl_peers.solve_once(mods, problem, 'BITstar', clearance, BIT_BUDGET_S,
                              BIT_CHECKPOINTS_S)
    out = []
    for cp in r['checkpoints']:
        solve_s = r['solve_ms'] / 1e3 if cp['budget_s'] >= BIT_BUDGET_S else cp['budget_s']
        simplify_s = cp['simplify_ms'] / 1e3 if cp['path'] is not None else 0.0
        out.append((cp['path'], solve_s + simplify_s))
    return out


#: The methods, one line each: (label, function problem -> see the section's title).
METHODS = (
    ('ES3 n=1.2', functools.partial(plan_variant, variant='ES3', n=1.2, fallback=False)),
    ('AUTO', functools.partial(plan_variant, **AUTO_BEFORE_CONFIG)),
    ('pipeline', plan_pipeline),
) + tuple(('RRTConnect c=%.1f' % c, functools.partial(ompl_rrt, clearance=c))
          for c in OMPL_CLEARANCES) + tuple(
    ('BIT* c=%.1f' % c, functools.partial(ompl_bit, clearance=c)) for c in OMPL_CLEARANCES)
#: The method whose share of the union the report gives.
PIPELINE_LABEL = 'pipeline'


# ---------------------------------------------------------------------------------------
# One scene
# ---------------------------------------------------------------------------------------

def scene_of(family: str, seed: int):
    """Return the Scene of a family and seed (``mpemda_ros.scene_families.generate``)."""
    from mpemda_ros import scene_families
    from mpemda_ros.scene import scene_from_dict
    return scene_from_dict(scene_families.generate(family, seed),
                           source='%s seed %d' % (family, seed))


def invariant_violations(problem, path, metrics) -> list:
    """
    Return what :func:`mpemda_ros.invariants.check_plan` finds wrong with a feasible path.

    The motion is the one the node would publish (``plan_motion``), the claims checked are
    the bench's own honest ``metrics`` of the path; an empty list: the node would publish it.
    """
    result = PlanResult(status=PlanStatus.SUCCEEDED, path=np.asarray(path, float),
                        metrics=metrics)
    motion, _ = plan_motion(problem, result)
    return invariants.check_plan(problem, result, motion)


def judge(problem, solutions) -> dict:
    """
    Evaluate a method's solutions; return solved, time to first feasible, J and all.

    ``rejected`` counts the feasible solutions that the invariant check rejects
    (:func:`invariant_violations`, whose messages each solution keeps).
    """
    rows = []
    for path, seconds in solutions:
        reached = path is not None and float(np.linalg.norm(
            np.asarray(path, float)[-1] - problem.goal)) <= GOAL_TOLERANCE
        metrics = common.evaluate(problem, path) if reached else None
        feasible = bool(metrics is not None and metrics.feasible)
        rows.append({'time_s': float(seconds), 'reached': bool(reached), 'feasible': feasible,
                     'metrics': None if metrics is None else {
                         k: round(float(getattr(metrics, k)), 4) for k in METRIC_KEYS},
                     'violations': invariant_violations(problem, path, metrics)
                     if feasible else []})
    feasible = [r for r in rows if r['feasible']]
    return {'solved': bool(feasible),
            'rejected': sum(1 for r in feasible if r['violations']),
            'time_s': feasible[0]['time_s'] if feasible else None,
            'J100': feasible[-1]['metrics']['J100'] if feasible else 0.0,
            'total_s': rows[-1]['time_s'] if rows else 0.0, 'solutions': rows}


def run_scene(task: tuple) -> dict:
    """Plan one scene with every method; return its row (JSON-ready)."""
    family, seed = task
    row = {'family': family, 'seed': int(seed), 'methods': {}}
    try:
        problem = common.problem_for(scene_of(family, seed))
    except Exception as exc:  # noqa: B902  a generator failure is a result, not a crash
        row['error'] = '%s: %s' % (type(exc).__name__, exc)
        return row
    for label, method in METHODS:
        t0 = time.perf_counter()
        try:
            out = method(problem)
        except Exception:  # noqa: B902  one method's crash must not end the run
            row['methods'][label] = {'error': traceback.format_exc(limit=3), 'solved': False,
                                     'time_s': None, 'J100': 0.0}
            continue
        if out is None:
            row['methods'][label] = None   # not run (not connected, or no OMPL)
            continue
        cell = judge(problem, out if isinstance(out, list) else [out])
        cell['wall_s'] = time.perf_counter() - t0   # with the evaluation: the run's cost
        row['methods'][label] = cell
    return row


def run_all(tasks: list, jobs: int) -> list:
    """Run every scene task, ``jobs`` worker processes at a time; print progress."""
    rows = []
    started = time.perf_counter()
    if jobs > 1:
        with multiprocessing.get_context('fork').Pool(jobs, maxtasksperchild=50) as pool:
            for row in pool.imap(run_scene, tasks):
                rows.append(row)
                _progress(row, len(rows), len(tasks), started)
    else:
        for task in tasks:
            rows.append(run_scene(task))
            _progress(rows[-1], len(rows), len(tasks), started)
    return rows


def _progress(row: dict, done: int, total: int, started: float) -> None:
    cells = []
    for label, _ in METHODS:
        cell = row['methods'].get(label)
        if cell is not None:
            cells.append('%s %s %.1fs' % (label, 'ok' if cell['solved'] else '--',
                                          cell.get('wall_s', 0.0)))
    print('[%d/%d %.0fs] %s %d: %s%s' % (
        done, total, time.perf_counter() - started, row['family'], row['seed'],
        '; '.join(cells), (' ERROR ' + row['error']) if 'error' in row else ''), flush=True)


# ---------------------------------------------------------------------------------------
# Summary, table, plot
# ---------------------------------------------------------------------------------------

def summarize(rows: list, labels: list) -> dict:
    """Return per family: scenes, each method's solved share, times, J, union and budgets."""
    out = {}
    for family in FAMILIES:
        frows = [r for r in rows if r['family'] == family]
        if not frows:
            continue
        n = len(frows)
        ran = [lab for lab in labels if any(r['methods'].get(lab) for r in frows)]
        solved = {lab: {r['seed'] for r in frows if (r['methods'].get(lab) or {}).get('solved')}
                  for lab in ran}
        union = set().union(*solved.values()) if solved else set()
        common_set = set.intersection(*solved.values()) if solved else set()
        ref = reference_label(ran)
        by_seed = {lab: {r['seed']: r['methods'][lab] for r in frows if r['methods'].get(lab)}
                   for lab in ran}
        methods = {}
        for lab in ran:
            cells = by_seed[lab]
            times = [c['time_s'] for c in cells.values() if c['solved']]
            pair = sorted(solved[lab] & solved[ref]) if ref else []
            methods[lab] = {
                'pair_n': len(pair),
                'time_s_pair': common.stats([cells[s]['time_s'] for s in pair]),
                'time_s_reference_pair': common.stats([by_seed[ref][s]['time_s'] for s in pair]),
                'J100_pair': common.stats([cells[s]['J100'] for s in pair]),
                'J100_reference_pair': common.stats([by_seed[ref][s]['J100'] for s in pair]),
                'solved': len(solved[lab]), 'share': len(solved[lab]) / n,
                'share_of_union': len(solved[lab]) / len(union) if union else float('nan'),
                'time_s': common.stats(times),
                'J100_common': common.stats([cells[s]['J100'] for s in common_set]),
                'wall_s': sum(c.get('wall_s', 0.0) for c in cells.values()),
                'errors': sum(1 for c in cells.values() if 'error' in c),
                'rejected': sum(c.get('rejected', 0) for c in cells.values()),
                'checked': sum(sum(1 for sol in c.get('solutions', ()) if sol['feasible'])
                               for c in cells.values()),
                'by_budget': [sum(1 for c in cells.values() if c['solved'] and
                                  c['time_s'] <= b) / n for b in BUDGETS_S]}
        out[family] = {'scenes': n, 'union': len(union), 'common': len(common_set),
                       'reference': ref,
                       'methods': methods,
                       'errors': sum(1 for r in frows if 'error' in r)}
    return out


def reference_label(ran: list) -> str:
    """Return the method the J of the others is compared with: the pipeline, else AUTO."""
    for label in (PIPELINE_LABEL, 'AUTO'):
        if label in ran:
            return label
    return ran[0] if ran else ''


def markdown(summary: dict, labels: list) -> str:
    """Return the table: per family and method, solved, share of the union, times, J."""
    headers = ['family', 'method', 'solved', 'share of union', 'first feasible p50 (ms)',
               'p95 (ms)', 'J x 100 median, solved in common with the reference: method / '
               'reference (scenes)', 'J x 100 median, solved in common by all',
               'feasible paths rejected by check_plan']
    rows = []
    for family, fam in summary.items():
        for lab in labels:
            m = fam['methods'].get(lab)
            if m is None:
                rows.append([family, lab, 'not run'] + ['-'] * 6)
                continue
            pair = '-' if not m['pair_n'] else '%s / %s (%d)' % (
                common.fmt(m['J100_pair']['median']),
                common.fmt(m['J100_reference_pair']['median']), m['pair_n'])
            if lab == fam['reference']:
                pair = 'reference: %s (%d)' % (common.fmt(m['J100_pair']['median']),
                                               m['pair_n'])
            rows.append([family, lab, '%d / %d (%.0f%%)' % (m['solved'], fam['scenes'],
                                                            100 * m['share']),
                         '%.0f%%' % (100 * m['share_of_union']) if fam['union'] else '-',
                         common.fmt(m['time_s']['median'] * 1e3, 0),
                         common.fmt(m['time_s']['p95'] * 1e3, 0), pair,
                         common.fmt(m['J100_common']['median']),
                         '%d of %d' % (m['rejected'], m['checked'])])
        rows.append([family, '**union of all**', '%d / %d (%.0f%%)' % (
            fam['union'], fam['scenes'], 100 * fam['union'] / fam['scenes']), '100%', '-', '-',
            '-', 'n = %d' % fam['common'], '-'])
    first = common.table(headers, rows, align='llrrrrrrr')
    headers = ['family', 'method'] + ['%g s' % b for b in BUDGETS_S]
    rows = []
    for family, fam in summary.items():
        for lab in labels:
            m = fam['methods'].get(lab)
            if m is not None:
                rows.append([family, lab] + ['%.0f%%' % (100 * v) for v in m['by_budget']])
    second = common.table(headers, rows, align='ll' + 'r' * len(BUDGETS_S))
    return first + '\n\nShare solved within a budget:\n\n' + second


#: The issue's goals for the pipeline: its least share of the scenes any method solves, per
#: family; its median time to the first feasible path below BIT*'s (aim: a fifth), its median
#: J at least this many times BIT*'s, both on the scenes it and BIT* solve.
GOAL_SHARE = {'paper': 0.98, 'sensor': 0.98, 'clutter': 0.90, 'narrow': 0.90}
GOAL_TIME_RATIO = 1.0
AIM_TIME_RATIO = 0.2
GOAL_J_RATIO = 2.0


def goals(summary: dict) -> str:
    """
    Return the table of the goals, each figure as measured and whether it is met.

    Per family: the pipeline's share of the union (:data:`GOAL_SHARE`), the feasible paths
    that ``check_plan`` rejects (every method, the goal: none) and, against BIT* at each
    clearance margin on the scenes both solve, the median time to the first feasible path
    and the median J, with their ratios pipeline / BIT*.
    """
    headers = ['family', 'pipeline share of union (goal)', 'rejected by check_plan (all)',
               'vs', 'scenes both solve', 'first feasible p50 ms: pipeline / BIT* = ratio',
               'J x 100 median: pipeline / BIT* = ratio']
    rows = []

    def met(ok: bool) -> str:
        return 'met' if ok else 'NOT met'

    for family, fam in summary.items():
        pipe = fam['methods'].get(PIPELINE_LABEL)
        if pipe is None:
            continue
        want = GOAL_SHARE.get(family, 1.0)
        ratio = pipe['share_of_union']
        share = '%.1f%% (>= %.0f%%: %s)' % (100 * ratio, 100 * want, met(ratio >= want))
        rejected = sum(m['rejected'] for m in fam['methods'].values())
        checked = sum(m['checked'] for m in fam['methods'].values())
        reject = '%d of %d (%s)' % (rejected, checked, met(rejected == 0))
        bits = [lab for lab in fam['methods'] if lab.startswith('BIT*')]
        for lab in bits:
            m = fam['methods'][lab]
            if not m['pair_n']:
                rows.append([family, share, reject, lab, '0', '-', '-'])
                continue
            t_pipe, t_bit = m['time_s_reference_pair']['median'], m['time_s_pair']['median']
            j_pipe, j_bit = m['J100_reference_pair']['median'], m['J100_pair']['median']
            t_ratio = t_pipe / t_bit if t_bit > 0 else float('nan')
            j_ratio = j_pipe / j_bit if j_bit > 0 else float('inf')
            time_goal = met(t_ratio < GOAL_TIME_RATIO) + (
                ', aim 1/5 %s' % ('met' if t_ratio <= AIM_TIME_RATIO else 'not met'))
            rows.append([family, share, reject, lab, str(m['pair_n']),
                         '%.0f / %.0f = %.2f (%s)' % (1e3 * t_pipe, 1e3 * t_bit, t_ratio,
                                                      time_goal),
                         '%s / %s = %s (>= %g: %s)' % (
                             common.fmt(j_pipe), common.fmt(j_bit), common.fmt(j_ratio),
                             GOAL_J_RATIO, met(j_ratio >= GOAL_J_RATIO))])
    return common.table(headers, rows, align='llllrll')


def plot(summary: dict, labels: list, path: str) -> bool:
    """Draw the share solved against the budget, every method, one panel per family."""
    try:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
    except ImportError:
        print('matplotlib is not installed: no plot')
        return False
    families = list(summary)
    cols = 2 if len(families) > 1 else 1
    rows = (len(families) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4 * rows), squeeze=False,
                             sharey=True)
    for ax, family in zip(axes.flat, families):
        for lab in labels:
            m = summary[family]['methods'].get(lab)
            if m is not None:
                style = '-' if not lab.startswith(('RRT', 'BIT')) else '--'
                ax.plot(BUDGETS_S, [100 * v for v in m['by_budget']], style, marker='o',
                        label=lab)
        ax.set_xscale('log')
        ax.set_title('%s (%d scenes)' % (family, summary[family]['scenes']))
        ax.set_xlabel('budget (s)')
        ax.set_ylabel('share solved (%)')
        ax.set_ylim(-2, 102)
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[len(families):]:
        ax.axis('off')
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print('written %s' % os.path.relpath(path, common.ROOT))
    return True


def notes_text(summary: dict, rows: list, scenes: int, jobs: int, elapsed: float) -> str:
    """Return the notes: the pipeline's share, what the run cost, what a full run costs."""
    lines = []
    for family, fam in summary.items():
        m = fam['methods'].get(PIPELINE_LABEL)
        share = 'not connected' if m is None else '%.0f%% of it' % (100 * m['share_of_union'])
        lines.append('- %s: the methods together solve %d of %d scenes; the pipeline: %s.' % (
            family, fam['union'], fam['scenes'], share))
        rejected = ['%s %d of %d' % (lab, v['rejected'], v['checked'])
                    for lab, v in fam['methods'].items() if v['rejected']]
        lines.append('  Feasible paths that invariants.check_plan rejects: %s.' % (
            ', '.join(rejected) or 'none, of any method'))
    cost = {}
    for r in rows:
        for lab, cell in r['methods'].items():
            if cell:
                cost[lab] = cost.get(lab, 0.0) + cell.get('wall_s', 0.0)
    per_scene = sum(cost.values()) / max(len(rows), 1)
    full = per_scene * SCENES * len(FAMILIES) / max(jobs, 1)
    lines.append('')
    lines.append(
        'A scene is solved when the path ends at the goal and is feasible under Eq. 8 '
        '(follow-the-leader evaluation, clearance 0.6 for every method). Times: wall time '
        'to the first feasible path (OMPL: solve + simplifyMax + smoothBSpline; BIT* at the '
        'checkpoints %s s: its best-so-far solution, simplified, at that budget plus the '
        'simplification); p50/p95 over the scenes the method solved; J x 100: of the '
        "method's final feasible path, on the scenes it and the reference (the pipeline, "
        'AUTO while the pipeline is not connected) both solve, and on those every method '
        'that ran solves. OMPL: '
        'RRTConnect first solution capped at %g s, BIT* %g s, motions by sphere tracing '
        '(eps %g m), RNG seeded once per worker (%d), so OMPL samples depend on the order '
        'of the scenes in a worker.' % (
            ', '.join('%g' % b for b in BIT_CHECKPOINTS_S), RRT_CAP_S, BIT_BUDGET_S,
            ompl_peers.SPHERE_EPS, SEED))
    lines.append('')
    load = common.load_average()
    lines.append('This run: %d scenes per family, %d worker(s), %.0f s wall; %.1f s of method '
                 'time per scene (%s). A full run (%d scenes per family) takes about %.0f '
                 'min with %d worker(s) at this load (load average %s at the end).' % (
                     scenes, jobs, elapsed, per_scene,
                     ', '.join('%s %.1f s' % (lab, v / max(len(rows), 1))
                               for lab, v in cost.items()),
                     SCENES, full / 60.0, jobs, ' / '.join('%.1f' % v for v in load) or '-'))
    return '\n'.join(lines)


TITLE = '3. Scene families: share solved, time to first feasible, J'


def write(rows: list, families: list, scenes: int, jobs: int, elapsed: float, note: str,
          machine: dict, write_rows: bool = True) -> None:
    """Summarize the rows; print and write the JSON, the rows, the table and the plot."""
    labels = [lab for lab, _ in METHODS]
    summary = summarize(rows, labels)
    text = markdown(summary, labels) + '\n\nThe goals, measured:\n\n' + goals(summary)
    notes = notes_text(summary, rows, scenes, jobs, elapsed)
    if note:
        notes = note.strip() + '\n\n' + notes
    common.report('scenes', TITLE, text, {
        'families': families, 'scenes': scenes, 'jobs': jobs, 'elapsed_s': elapsed,
        'note': note, 'pipeline_config': PIPELINE_CONFIG,
        'budgets_s': BUDGETS_S, 'ompl': ompl_peers.version(), 'ompl_clearances':
        OMPL_CLEARANCES, 'rrt_cap_s': RRT_CAP_S, 'bit_budget_s': BIT_BUDGET_S,
        'bit_checkpoints_s': BIT_CHECKPOINTS_S, 'sphere_eps': ompl_peers.SPHERE_EPS,
        'seed': SEED, 'summary': summary,
        'rows': 'bench/results/scenes_rows.jsonl (one scene a line)'}, notes, machine)
    if write_rows:
        with open(os.path.join(common.RESULTS_DIR, 'scenes_rows.jsonl'), 'w') as fh:
            for row in rows:
                fh.write(json.dumps(row, separators=(',', ':'),
                                    default=common._json_default) + '\n')
    with open(os.path.join(common.RESULTS_DIR, 'scenes.md'), 'w') as fh:
        fh.write('# %s\n\nMachine: %s\n\n%s\n\n%s\n' % (
            TITLE, common.machine_line(machine), text, notes))
    plot(summary, labels, os.path.join(common.RESULTS_DIR, 'scenes_budget.png'))


def main() -> None:
    """Run the scene families, print the tables, write the JSON, the table and the plot."""
    parser = common.base_parser(__doc__)
    parser.add_argument('--scenes', type=int, default=None,
                        help='scenes per family (default %d, %d with --quick)' % (
                            SCENES, QUICK_SCENES))
    parser.add_argument('--jobs', type=int, default=2, help='worker processes (default 2)')
    parser.add_argument('--families', default=','.join(FAMILIES),
                        help='comma-separated families (default: all)')
    parser.add_argument('--note', default='',
                        help='a sentence the notes start with (e.g. where the scenes came from)')
    parser.add_argument('--from-rows', action='store_true',
                        help='run nothing: summarize bench/results/scenes_rows.jsonl again '
                        '(the run and machine of bench/results/scenes.json kept)')
    args = parser.parse_args()
    if args.from_rows:
        with open(os.path.join(common.RESULTS_DIR, 'scenes.json')) as fh:
            stored = json.load(fh)
        with open(os.path.join(common.RESULTS_DIR, 'scenes_rows.jsonl')) as fh:
            rows = [json.loads(line) for line in fh if line.strip()]
        run = stored['data']
        write(rows, run['families'], run['scenes'], run['jobs'], run['elapsed_s'],
              args.note or run.get('note', ''), stored['machine'], write_rows=False)
        return
    scenes = args.scenes or (QUICK_SCENES if args.quick else SCENES)
    families = [f for f in args.families.split(',') if f]
    tasks = [(f, s) for f in families for s in range(scenes)]
    labels = [lab for lab, _ in METHODS]
    if importlib.util.find_spec('mpemda_ros.scene_families') is None:
        text = ('mpemda_ros.scene_families is not in this tree: the scene-family benchmark '
                'was skipped.')
        print(text)
        common.report('scenes', TITLE, text, {'skipped': text})
        return
    print('Machine: %s' % common.machine_line(common.machine_info()))
    print('%d scenes x %d methods, %d worker(s)' % (len(tasks), len(labels), args.jobs),
          flush=True)
    started = time.perf_counter()
    rows = run_all(tasks, max(1, args.jobs))
    elapsed = time.perf_counter() - started
    write(rows, families, scenes, args.jobs, elapsed, args.note, common.machine_info())
    # OMPL's nanobind bindings report leaked instances at interpreter exit: leave without
    # the interpreter teardown (as bench_peers does).
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == '__main__':
    main()

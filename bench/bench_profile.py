"""
Profile the slowest planning cases and write the top entries to bench/results/profile.txt.

Run: ``python bench/bench_profile.py [--quick]``.

Cases: AUTO on the paper scene (the slowest planner of bench_planning, 72 candidates), and
ES3 on the 1e5-point cloud scene of bench_cloud (the cloud goal case). Each is profiled with
cProfile (deterministic: calls, tottime, cumtime; the distance / motion / planner split of
common.term_split) and, when installed, with pyinstrument (sampling, 0.5 ms: the call tree
with less overhead on Python-heavy code). The text goes to ``bench/results/profile.txt``,
the numbers to ``bench/results/profile.json``.
"""

import io
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)

PROFILE_TXT = os.path.join(common.RESULTS_DIR, 'profile.txt')


def cases(quick: bool) -> list:
    """Return (label, problem) of the profiled cases."""
    import bench_cloud
    scene = common.paper_scene()
    out = [('AUTO, paper scene', common.problem_for(scene, variant='AUTO'))]
    points = bench_cloud.surface_points(scene, 10000 if quick else 100000)
    cloud = bench_cloud.cloud_scene(scene, points, 0.0)
    out.append(('ES3 n=1.5, %d-point cloud' % len(points),
                common.problem_for(cloud, variant='ES3', n=1.5)))
    return out


def pyinstrument_text(fn) -> str:
    """Return pyinstrument's text tree of ``fn()`` ('' when pyinstrument is missing)."""
    try:
        from pyinstrument import Profiler
    except ImportError:
        return ''
    profiler = Profiler(interval=0.0005)
    profiler.start()
    fn()
    profiler.stop()
    return profiler.output_text(unicode=False, color=False, show_all=False)


def run(quick: bool) -> dict:
    """Profile every case; return the data and write profile.txt."""
    from mpemda_ros.pipeline import plan
    data = []
    text = []
    for label, problem in cases(quick):
        result = plan(problem)  # warm-up
        times = common.time_ms(lambda: plan(problem), 3 if quick else 5, warmup=0)
        result, st = common.profile_call(lambda: plan(problem))
        split = common.term_split(st)
        top_tt = common.top_entries(st, 25, 'tottime')
        top_ct = common.top_entries(st, 25, 'cumtime')
        buf = io.StringIO()
        st.stream = buf
        st.sort_stats('tottime').print_stats(30)
        tree = pyinstrument_text(lambda: plan(problem))
        data.append({'case': label, 'planning_ms': common.stats(times),
                     'status': result.status.value, 'split': split,
                     'top_tottime': top_tt, 'top_cumtime': top_ct})
        text += ['=' * 96, 'CASE: %s  (median %.1f ms unprofiled, status %s)' % (
            label, common.stats(times)['median'], result.status.value), '=' * 96,
            'term split (cProfile, inclusive ms): distance %.1f, motion %.1f, planner %.1f, '
            'total %.1f; distance by caller: %s' % (
                split['distance_ms'], split['motion_ms'], split['planner_ms'],
                split['total_ms'], ', '.join('%s %.1f' % kv
                                             for kv in split['distance_from_ms'].items())),
            '', '--- cProfile, top 30 by tottime ---', buf.getvalue()]
        if tree:
            text += ['--- pyinstrument (0.5 ms sampling) ---', tree]
        print('%s: median %.1f ms; distance %.0f / motion %.0f / planner %.0f ms (profiled)' % (
            label, common.stats(times)['median'], split['distance_ms'], split['motion_ms'],
            split['planner_ms']), flush=True)
    os.makedirs(common.RESULTS_DIR, exist_ok=True)
    with open(PROFILE_TXT, 'w') as fh:
        fh.write('Machine: %s\n\n' % common.machine_line(common.machine_info()))
        fh.write('\n'.join(text))
    return {'cases': data}


def markdown(data: dict) -> str:
    """Return the split table and the top entries of each case."""
    headers = ['case', 'median ms', 'profiled ms', 'distance', 'motion', 'planner',
               'distance by caller (ms)']
    rows = []
    for c in data['cases']:
        s = c['split']
        total = max(s['total_ms'], 1e-9)
        rows.append([c['case'], common.fmt(c['planning_ms']['median'], 1),
                     common.fmt(total, 1),
                     '%.0f ms (%.0f%%)' % (s['distance_ms'], 100 * s['distance_ms'] / total),
                     '%.0f ms (%.0f%%)' % (s['motion_ms'], 100 * s['motion_ms'] / total),
                     '%.0f ms (%.0f%%)' % (s['planner_ms'], 100 * s['planner_ms'] / total),
                     ', '.join('%s %.0f' % kv for kv in s['distance_from_ms'].items())])
    out = [common.table(headers, rows, align='lrrrrrl')]
    for c in data['cases']:
        out += ['', 'Top 8 by own time (cProfile), %s:' % c['case'], '',
                common.table(['function', 'calls', 'tottime ms', 'cumtime ms'],
                             [[e['function'].replace('|', '/'), e['calls'],
                               common.fmt(e['tottime_ms'], 1), common.fmt(e['cumtime_ms'], 1)]
                              for e in c['top_tottime'][:8]], align='lrrr')]
    return '\n'.join(out)


def main() -> None:
    """Run the profiles, print the summary and write profile.txt and the JSON."""
    args = common.base_parser(__doc__).parse_args()
    data = run(args.quick)
    text = markdown(data)
    notes = ('cProfile times are inflated by the profiler (per-call overhead on Python '
             'code); the shares are what matters. Full listings (cProfile top 30, '
             'pyinstrument tree) in bench/results/profile.txt.')
    common.report('profile', '6. Profile of the slowest cases', text, data, notes)


if __name__ == '__main__':
    main()

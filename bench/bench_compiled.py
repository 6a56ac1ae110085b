"""
The compiled hot paths side by side with a base source tree, in one run, as ratios.

Run: ``python bench/bench_compiled.py --base [NAME=]TREE [--base ...] [--quick]
[--no-latency]``, each TREE a checkout of a commit to compare with (``git worktree add
/tmp/base <commit>``, or ``git archive <commit> | tar -x -C /tmp/base``), NAME its label
(default: the folder's name). Every measurement runs in a fresh worker process
(``--worker``) with ``PYTHONPATH`` set to the tree it measures (this one or a base), the
workers of the trees taking turns round by round (the order reversed every other round) so
that the load of a shared machine falls on all alike; each number is the best (timings) or
the median (latencies) over the rounds. Ratios are base / this (> 1: this tree is faster),
except start-up, which is this / base (<= 1: not slower).

* distance per call at 50, 240, 2000 and 1e5 points on the paper scene;
* plan() of ES3, VS3 and AUTO on the paper scene (best of the repeats);
* time to a feasible path on the generated scene families, drawn once by this tree's
  generator and read by every tree from YAML (the same scenes; the default configuration:
  ES3 with its fallback; the planning_ms of each scene, summed per family);
* start-up to the first path of a fresh process (import, scene, ES3 plan), with a cold
  numba cache (deleted first) and a warm one, and (this tree) until the compiled path is
  ready after it (``kernels.load()`` cuts the background loading's delay short);
* obstacle -> planned_path latency over DDS of the node (bench_latency.py's run, fewer
  updates), and its ratio to plan().

The workers load the compiled path before timing (``kernels.load()``, in the trees that
have one), except for start-up, which runs the default (background) loading. Writes
``bench/results/compiled.json`` with the machine line (``uname``, CPU model, load average
before and after the run).
"""

import compileall
import glob
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)

SIZES = (50, 240, 2000, 100000)
VARIANTS = ('ES3', 'VS3', 'AUTO')
LOW, HIGH = (-2.0, -4.0, -3.0), (22.0, 6.0, 4.0)


# ---------------------------------------------------------------------------------------
# Workers (run with PYTHONPATH = the tree measured)
# ---------------------------------------------------------------------------------------

def _use_tree(tree: str) -> None:
    """Import mpemda_ros from ``tree`` (common put this tree's root first)."""
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or '.') != common.ROOT]
    sys.path.insert(0, tree)


def _load_compiled() -> str:
    try:
        from mpemda_ros import kernels
    except ImportError:
        return 'none'
    kernels.load()
    return kernels.status()[0]


def _best_us(fn, calls: int, rounds: int = 5) -> float:
    fn()
    best = float('inf')
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def family_scenes(quick: bool, folder: str) -> None:
    """
    Write the family scenes of the timing to ``folder`` as ``<k>_<family>_<seed>.yaml``.

    Drawn by this tree's generator, so that every tree plans the same scenes (a base may
    draw a family differently, or not have it); ``k``, the family's place in
    ``scene_families.FAMILIES``, keeps their order in the file names.
    """
    import yaml
    from mpemda_ros import scene_families
    for k, family in enumerate(scene_families.FAMILIES):
        for seed in range(3 if quick else 6):
            name = '%02d_%s_%02d.yaml' % (k, family, seed)   # sorted by name: in order
            with open(os.path.join(folder, name), 'w') as fh:
                yaml.safe_dump(scene_families.generate(family, seed), fh)


def work_timing(quick: bool, folder: str) -> dict:
    """Distance per call, plan() of the variants, time to feasible on the family scenes."""
    import numpy as np
    from mpemda_ros.scene import load_scene
    mode = _load_compiled()
    scene = common.paper_scene()
    rng = np.random.default_rng(0)
    out = {'mode': mode, 'distance_us': {}, 'plan_ms': {}, 'families_ms': {}}
    for m in SIZES:
        pts = rng.uniform(LOW, HIGH, (m, 3))
        out['distance_us'][str(m)] = _best_us(lambda: scene.distance(pts),
                                              max(3, int(1e5 // m) // (4 if quick else 1)))
    for variant in VARIANTS:
        problem = common.problem_for(scene, variant=variant)
        out['plan_ms'][variant] = min(common.time_ms(lambda: common.plan(problem),
                                                     5 if quick else 15, warmup=2))
    for name in sorted(os.listdir(folder)):
        family = name.split('_')[1]
        problem = common.problem_for(load_scene(os.path.join(folder, name)))
        common.plan(problem)                                # warm-up
        result = common.plan(problem)
        row = out['families_ms'].setdefault(family, {'ms': 0.0, 'feasible': 0})
        row['feasible'] += result.status.value == 'SUCCEEDED'
        row['ms'] += result.planning_ms
    return out


def work_startup() -> dict:
    """Seconds from interpreter start to the first path (import, scene, ES3 plan)."""
    t0 = time.perf_counter()
    from mpemda_ros.pipeline import plan
    from mpemda_ros.problem import PlanningProblem
    from mpemda_ros.scene import load_scene
    scene = load_scene(common.PAPER_SCENE)
    result = plan(PlanningProblem.from_scene(scene, variant='ES3'))
    out = {'first_path_s': time.perf_counter() - t0, 'status': result.status.value}
    mode = _load_compiled()         # then the compiled path: import, compile or cache load
    if mode != 'none':
        out['compiled_ready_s'] = time.perf_counter() - t0
    return out


def work_latency(updates: int) -> dict:
    """Return the node's obstacle -> planned_path latency and plan() (bench_latency.run)."""
    import bench_latency
    data = bench_latency.run(updates)
    obstacles = data['obstacles']
    return {'latency_ms': obstacles['latency_ms']['median'],
            'plan_ms': obstacles['plan_ms']['median'],
            'per_message': [(m['latency_ms']['median'], m['plan_ms']['median'])
                            for m in obstacles['per_message']],
            'pairs_mean_ms': obstacles['pairs_mean_ms'],
            'startup_to_first_path_s': data['startup_to_first_path_s']}


# ---------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------

def _worker(tree: str, kind: str, *args, env=None) -> dict:
    full = dict(os.environ, PYTHONPATH=tree, **(env or {}))
    start = time.perf_counter()
    done = subprocess.run([sys.executable, os.path.abspath(__file__), '--worker', tree, kind]
                          + [str(a) for a in args], capture_output=True, text=True, env=full,
                          timeout=1800)
    if done.returncode:
        raise RuntimeError('%s worker on %s failed:\n%s' % (kind, tree, done.stderr[-3000:]))
    out = json.loads(done.stdout.strip().splitlines()[-1])
    out['process_s'] = time.perf_counter() - start
    return out


def _clear_numba_cache(tree: str) -> None:
    for path in glob.glob(os.path.join(tree, 'mpemda_ros', '**', '__pycache__', '*.nb[ic]'),
                          recursive=True):
        os.remove(path)


def run(bases: dict, quick: bool, latency: bool) -> dict:
    """Run every measurement for every tree, taking turns; return the raw data and ratios."""
    trees = {name: os.path.abspath(tree) for name, tree in bases.items()}
    trees['this'] = common.ROOT
    rounds = 2 if quick else 3
    raw = {name: {'timing': [], 'startup_cold': [], 'startup_warm': [], 'latency': []}
           for name in trees}
    folder = tempfile.mkdtemp(prefix='bench_compiled_scenes_')
    family_scenes(quick, folder)
    for tree in trees.values():
        # Byte code compiled in every tree, as an install has it: a tree whose .pyc files
        # are stale (PYTHONDONTWRITEBYTECODE, edited sources) compiles its modules at every
        # import, ~50 ms more start-up.
        compileall.compile_dir(os.path.join(tree, 'mpemda_ros'), quiet=1)
    for r in range(rounds):
        for name, tree in (list(trees.items()) if r % 2 == 0 else
                           list(reversed(trees.items()))):
            print('round %d: %s timing' % (r + 1, name), flush=True)
            raw[name]['timing'].append(_worker(tree, 'timing', int(quick), folder))
            _clear_numba_cache(tree)
            raw[name]['startup_cold'].append(_worker(tree, 'startup'))
            raw[name]['startup_warm'].append(_worker(tree, 'startup'))
    shutil.rmtree(folder, ignore_errors=True)
    if latency:
        for name, tree in trees.items():
            print('%s latency over DDS' % name, flush=True)
            raw[name]['latency'].append(_worker(tree, 'latency', 20 if quick else 40))
    return {'trees': trees, 'raw': raw, 'summary': summarize(raw)}


def summarize(raw: dict) -> dict:
    """Return the best (or median) of each number per tree and the ratios to each base."""
    bases = [name for name in raw if name != 'this']

    def best(name, *keys):
        values = []
        for sample in raw[name][keys[0]]:
            for key in keys[1:]:
                sample = sample.get(key, float('nan')) if isinstance(sample, dict) else sample
            values.append(sample)
        return min(values) if values else float('nan')
    out = {}
    for m in SIZES:
        out['distance %d points (us)' % m] = ('distance', str(m))
    for variant in VARIANTS:
        out['plan() %s (ms)' % variant] = ('plan', variant)
    families = raw['this']['timing'][0]['families_ms']
    for family in families:
        out['time to feasible, %s family (ms)' % family] = ('family', family)
    table = {}
    for label, (kind, key) in out.items():
        field = {'distance': 'distance_us', 'plan': 'plan_ms', 'family': 'families_ms'}[kind]
        path = ('timing', field, key) + (('ms',) if kind == 'family' else ())
        t = best('this', *path)
        row = {'this': t}
        for name in bases:
            row[name] = best(name, *path)
            row['ratio ' + name] = row[name] / t
        table[label] = row
    for which in ('cold', 'warm'):
        t = best('this', 'startup_' + which, 'first_path_s')
        row = {'this': t, 'ratio_is': 'this / base'}
        for name in bases:
            row[name] = best(name, 'startup_' + which, 'first_path_s')
            row['ratio ' + name] = t / row[name]
        table['start-up to first path, %s cache (s)' % which] = row
    for which in ('cold', 'warm'):
        row = {'this': best('this', 'startup_' + which, 'compiled_ready_s'), 'ratio_is': '-'}
        for name in bases:
            row[name] = best(name, 'startup_' + which, 'compiled_ready_s')
            row['ratio ' + name] = float('nan')
        table['start-up to compiled path ready, %s cache (s)' % which] = row
    if raw['this']['latency']:
        for name in raw:
            sample = raw[name]['latency'][0]
            # Each obstacle set alone (medians of one mode each: one set needs the fallback),
            # then all updates time-weighted (sum of latencies / sum of plans).
            for index, (latency, plan) in enumerate(sample['per_message']):
                table['%s: latency / plan(), obstacle set %s' % (name, 'AB'[index])] = {
                    'latency_ms': latency, 'plan_ms': plan, 'ratio': latency / plan}
            latency, plan = sample['pairs_mean_ms']
            table['%s: latency / plan(), all updates (means)' % name] = {
                'latency_ms': latency, 'plan_ms': plan, 'ratio': latency / plan}
        t = raw['this']['latency'][0]['latency_ms']
        row = {'this': t}
        for name in bases:
            row[name] = raw[name]['latency'][0]['latency_ms']
            row['ratio ' + name] = row[name] / t
        table['obstacle -> path latency over DDS (ms)'] = row
    return table


def markdown(summary: dict, bases: list) -> str:
    """Return the side-by-side table: each base, this tree, the ratio to each base."""
    rows = []
    for label, row in summary.items():
        if 'latency_ms' in row:
            rows.append([label] + [''] * len(bases) + [
                common.fmt(row['latency_ms'], 1) + ' / ' + common.fmt(row['plan_ms'], 1)]
                + [common.fmt(row['ratio'], 2)] + [''] * (len(bases) - 1))
            continue
        digits = 3 if '(s)' in label else 1
        suffix = ' (this / base)' if row.get('ratio_is') == 'this / base' else ''
        rows.append([label] + [common.fmt(row[name], digits) for name in bases]
                    + [common.fmt(row['this'], digits)]
                    + [common.fmt(row['ratio ' + name], 2) + suffix for name in bases])
    return common.table(['measure'] + bases + ['this']
                        + ['ratio %s / this' % name for name in bases], rows)


def _bases(values: list) -> dict:
    """Return {label: tree} of the --base values ``[NAME=]TREE``."""
    out = {}
    for value in values:
        name, _, tree = value.rpartition('=')
        out[name or os.path.basename(os.path.normpath(tree))] = tree
    return out


def main() -> None:
    """Parse the arguments; run a worker or the whole comparison."""
    if len(sys.argv) > 2 and sys.argv[1] == '--worker':
        tree, kind, args = sys.argv[2], sys.argv[3], sys.argv[4:]
        _use_tree(tree)
        if kind == 'timing':
            out = work_timing(bool(int(args[0])), args[1])
        elif kind == 'startup':
            out = work_startup()
        else:
            out = work_latency(int(args[0]))
        print(json.dumps(out))
        return
    parser = common.base_parser(__doc__)
    parser.add_argument('--base', required=True, action='append',
                        help='[NAME=]source tree of a base commit (repeatable)')
    parser.add_argument('--no-latency', action='store_true', help='skip the DDS latency')
    args = parser.parse_args()
    bases = _bases(args.base)
    machine = common.machine_info()       # the load average before the run
    data = run(bases, args.quick, not args.no_latency)
    after = common.load_average() or []
    notes = ('%s; this = %s; each in fresh worker processes, taking turns, best of the '
             'rounds (latency: the median of one run each). Compiled path loaded before '
             'timing (start-up: the default background loading). Ratios base / this, '
             'start-up this / base. %s; load average after the run %s.' % (
                 ', '.join('%s = %s' % item for item in bases.items()), data['trees']['this'],
                 ' '.join(platform.uname()[:3]), ' / '.join('%.2f' % v for v in after)))
    common.report('compiled', 'Compiled hot paths against the base commits',
                  markdown(data['summary'], list(bases)), data, notes, machine)


if __name__ == '__main__':
    main()

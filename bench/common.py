"""
Shared helpers of the benchmarks in bench/: threads, machine info, statistics, output.

Import this module before numpy (``import common`` first): it pins BLAS/OpenMP to one
thread, as bench_distance.py does, so that the numbers do not depend on how many cores the
BLAS library grabs on a shared machine.

``python bench/common.py --readme`` writes ``bench/results/README.md``: every table of the
``bench/results/*.json`` files of the last run, with the machine they ran on.
"""

import argparse
import contextlib
import cProfile
import datetime
import glob
import importlib.util
import json
import os
import platform
import pstats
import subprocess
import sys
import time
from typing import Optional

os.environ['OMP_NUM_THREADS'] = '1'
os.environ['OPENBLAS_NUM_THREADS'] = '1'
os.environ['MKL_NUM_THREADS'] = '1'

import numpy as np  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

RESULTS_DIR = os.path.join(ROOT, 'bench', 'results')
PAPER_SCENE = os.path.join(ROOT, 'config', 'paper_scene.yaml')
#: The order of the sections in the combined README.
ORDER = ('planning', 'peers', 'scenes', 'latency', 'motion', 'cloud', 'scaling', 'profile',
         'distance')


# ---------------------------------------------------------------------------------------
# Machine and run information
# ---------------------------------------------------------------------------------------

def cpu_model() -> str:
    """Return the CPU model name from /proc/cpuinfo (or platform.processor())."""
    try:
        with open('/proc/cpuinfo') as fh:
            for line in fh:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> list:
    """Return the 1, 5 and 15 minute load averages (empty when unknown)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def _version(module: str) -> str:
    """Return the version of an installed distribution or module, '' when absent."""
    try:
        from importlib import metadata
        return metadata.version(module)
    except Exception:  # noqa: B902  any failure means: unknown
        return ''


def git_commit() -> str:
    """Return the short commit of the working tree, '+dirty' when mpemda_ros/ has changes."""
    try:
        out = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT,
                             capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(['git', 'status', '--porcelain', '--', 'mpemda_ros'], cwd=ROOT,
                               capture_output=True, text=True, timeout=5)
        return out.stdout.strip() + ('+dirty' if dirty.stdout.strip() else '')
    except (OSError, subprocess.SubprocessError):
        return ''


def machine_info() -> dict:
    """Return the machine and software the benchmark runs on (JSON-ready)."""
    import scipy
    return {
        'cpu': cpu_model(),
        'cores': os.cpu_count(),
        'machine': platform.machine(),
        'system': platform.platform(),
        'python': platform.python_version(),
        'numpy': np.__version__,
        'scipy': scipy.__version__,
        'rclpy': _version('ros-jazzy-rclpy') or _version('rclpy'),
        'ompl': _version('ompl'),
        'blas_threads': 1,
        'load_average': load_average(),
        'date': datetime.datetime.now().astimezone().isoformat(timespec='seconds'),
        'commit': git_commit(),
    }


def machine_line(info: dict) -> str:
    """Return a one-line description of ``machine_info()``."""
    load = info.get('load_average') or []
    return ('%s, %s cores, Python %s, numpy %s, scipy %s; load average %s; %s (commit %s)' % (
        info['cpu'], info['cores'], info['python'], info['numpy'], info['scipy'],
        ' / '.join('%.2f' % v for v in load) or 'n/a', info['date'], info['commit'] or '-'))


def refine_available() -> bool:
    """Return whether the J-optimal refinement module (mpemda_ros.refine) exists."""
    try:
        return importlib.util.find_spec('mpemda_ros.refine') is not None
    except (ImportError, ValueError):
        return False


# ---------------------------------------------------------------------------------------
# Statistics and timing
# ---------------------------------------------------------------------------------------

def stats(samples) -> dict:
    """Return n, median, p95, mean, min and max of a sequence of numbers (nan when empty)."""
    a = np.asarray([s for s in samples if s is not None and np.isfinite(s)], dtype=float)
    if a.size == 0:
        nan = float('nan')
        return {'n': 0, 'median': nan, 'p95': nan, 'mean': nan, 'min': nan, 'max': nan}
    return {'n': int(a.size), 'median': float(np.median(a)),
            'p95': float(np.percentile(a, 95)), 'mean': float(np.mean(a)),
            'min': float(np.min(a)), 'max': float(np.max(a))}


def time_ms(fn, repeats: int, warmup: int = 1) -> list:
    """Call ``fn()`` ``warmup`` + ``repeats`` times; return the wall times in ms of the repeats."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def fmt(value, digits: int = 2) -> str:
    """Format a number for a table ('-' for None or nan, yes/no for booleans)."""
    if value is None:
        return '-'
    if isinstance(value, (bool, np.bool_)):
        return 'yes' if value else 'no'
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, str):
        return value
    if not np.isfinite(value):
        return '-' if np.isnan(value) else ('inf' if value > 0 else '-inf')
    return '%.*f' % (digits, value)


def table(headers, rows, align=None) -> str:
    """Return a markdown table; ``align`` is a string of 'l'/'r' per column (default r)."""
    align = align or 'l' + 'r' * (len(headers) - 1)
    sep = ['---:' if a == 'r' else '---' for a in align]
    lines = ['| ' + ' | '.join(headers) + ' |', '|' + '|'.join(sep) + '|']
    for row in rows:
        lines.append('| ' + ' | '.join(str(c) for c in row) + ' |')
    return '\n'.join(lines)


def metrics_cells(metrics) -> list:
    """Return the table cells P_long, max psi, min d_obs, J x 100, feasible of PathMetrics."""
    if metrics is None:
        return ['-'] * 5
    return [fmt(metrics.P_long), fmt(metrics.max_psi_deg), fmt(metrics.min_d_obs, 3),
            fmt(metrics.J100), fmt(bool(metrics.feasible))]


# ---------------------------------------------------------------------------------------
# Problems
# ---------------------------------------------------------------------------------------

def paper_scene():
    """Return the paper's scene (config/paper_scene.yaml)."""
    from mpemda_ros.scene import load_scene
    return load_scene(PAPER_SCENE)


#: The node's planner configuration, which every timed plan uses unless a bench says
#: otherwise: the path and its Eq. 8 metrics; the whole-body clearance (beyond Eq. 8, not
#: part of feasibility) is computed by the node after the path is published, and by the
#: benches that report it separately (``evaluate_path(..., body=True)``).
NODE_CONFIG = {'body_clearance': False}


def problem_for(scene, **config):
    """
    Return the PlanningProblem of a scene (its start, goal, straight feed) and config.

    The config starts from :data:`NODE_CONFIG`.
    """
    from mpemda_ros.problem import PlannerConfig, PlanningProblem
    return PlanningProblem.from_scene(scene,
                                      PlannerConfig.from_flat(**dict(NODE_CONFIG, **config)))


def plan(problem):
    """
    Plan a problem with the package's one entry point; return its PlanResult.

    The one place the benches name that entry point (``mpemda_ros.pipeline.plan``).
    """
    from mpemda_ros.pipeline import plan as plan_entry
    return plan_entry(problem)


def evaluate(problem, path):
    """
    Return the honest PathMetrics of a whole path with the whole-body clearance.

    ``evaluate_path(problem, path, body=True)``: Eq. 8 over the follow-the-leader motion;
    None when there is no path (None or fewer than two points).
    """
    from mpemda_ros.evaluation import evaluate_path
    if path is None or len(path) < 2:
        return None
    return evaluate_path(problem, np.asarray(path, float), body=True)


# ---------------------------------------------------------------------------------------
# Profiles: where the time goes, by term
# ---------------------------------------------------------------------------------------

#: Term of each project module (path suffix -> term).
TERMS = (
    (os.path.join('mpemda_ros', 'scene.py'), 'distance'),
    (os.path.join('mpemda_ros', 'follow.py'), 'motion'),
    (os.path.join('mpemda_ros', 'sweep.py'), 'motion'),
    (os.path.join('mpemda_ros', 'evaluation.py'), 'evaluation'),
    (os.path.join('mpemda_ros', 'planners'), 'planner'),
    (os.path.join('mpemda_ros', 'pipeline.py'), 'planner'),
    (os.path.join('mpemda_ros', 'bounds.py'), 'planner'),
    (os.path.join('mpemda_ros', 'selection.py'), 'planner'),
    (os.path.join('mpemda_ros', 'potential.py'), 'planner'),
    (os.path.join('mpemda_ros', 'refine.py'), 'refine'),
)


def term_of(filename: str) -> str:
    """Return the term of a source file ('' when it is not one of the project's modules)."""
    for suffix, term in TERMS:
        if suffix in filename:
            return term
    return ''


def profile_call(fn):
    """Run ``fn()`` under cProfile; return (its result, pstats.Stats)."""
    prof = cProfile.Profile()
    prof.enable()
    try:
        result = fn()
    finally:
        prof.disable()
    return result, pstats.Stats(prof)


def term_split(st: pstats.Stats) -> dict:
    """
    Split the profiled time into distance, motion and planner terms (ms, inclusive).

    * distance: time inside mpemda_ros/scene.py entered from any other module (with the numpy
      calls it makes), whoever calls it (planner candidates, evaluation, body clearance).
    * motion: time inside mpemda_ros/follow.py and sweep.py (the follow-the-leader
      evaluation) entered from outside, minus the distance calls they make (the
      whole-body clearance).
    * planner: everything else (planner Python, selection ranges, potential, the J
      bookkeeping of evaluation.py, and the numpy calls they make).

    Also returns the distance time by calling term (``distance_from``) and the total.
    """
    raw = st.stats  # (file, line, name) -> (cc, nc, tt, ct, callers)
    total = max(v[3] for v in raw.values()) if raw else 0.0
    # The top-level time: the largest inclusive time of one function (the profiled call).
    distance = 0.0
    motion = 0.0
    distance_from = {}
    for func, (_cc, _nc, _tt, _ct, callers) in raw.items():
        term = term_of(func[0])
        if term not in ('distance', 'motion'):
            continue
        for caller, edge in callers.items():
            caller_term = term_of(caller[0])
            if caller_term == term:
                continue
            ct = edge[3]
            if term == 'distance':
                distance += ct
                key = caller_term or 'other'
                distance_from[key] = distance_from.get(key, 0.0) + ct
            else:
                motion += ct
    motion -= distance_from.get('motion', 0.0)
    refine = 0.0
    for func, (_cc, _nc, _tt, _ct, callers) in raw.items():
        if term_of(func[0]) != 'refine':
            continue
        for caller, edge in callers.items():
            if term_of(caller[0]) != 'refine':
                refine += edge[3]
    out = {'total_ms': total * 1e3, 'distance_ms': distance * 1e3, 'motion_ms': motion * 1e3,
           'planner_ms': (total - distance - motion) * 1e3,
           'distance_from_ms': {k: v * 1e3 for k, v in sorted(distance_from.items())}}
    if refine:
        out['refine_incl_ms'] = refine * 1e3
    return out


def top_entries(st: pstats.Stats, count: int = 25, key: str = 'tottime') -> list:
    """Return the ``count`` functions of largest ``key`` as dicts (ms)."""
    index = {'tottime': 2, 'cumtime': 3}[key]
    rows = sorted(st.stats.items(), key=lambda kv: kv[1][index], reverse=True)[:count]
    out = []
    for (file, line, name), (cc, nc, tt, ct, _callers) in rows:
        short = os.path.relpath(file, ROOT) if file.startswith(ROOT) else \
            os.path.basename(file) if file != '~' else '~'
        out.append({'function': '%s:%d(%s)' % (short, line, name), 'calls': int(nc),
                    'tottime_ms': tt * 1e3, 'cumtime_ms': ct * 1e3})
    return out


# ---------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------

def write_result(name: str, title: str, markdown: str, data: dict, notes: str = '',
                 machine: Optional[dict] = None) -> str:
    """
    Write ``bench/results/<name>.json`` with the machine, the table and the raw data.

    ``machine``: the ``machine_info()`` of the run (default: now's).
    """
    os.makedirs(RESULTS_DIR, exist_ok=True)
    path = os.path.join(RESULTS_DIR, name + '.json')
    payload = {'name': name, 'title': title, 'machine': machine or machine_info(),
               'markdown': markdown,
               'notes': notes, 'data': data}
    with open(path, 'w') as fh:
        json.dump(payload, fh, indent=2, default=_json_default)
        fh.write('\n')
    print('\nwritten %s' % os.path.relpath(path, ROOT))
    return path


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def report(name: str, title: str, markdown: str, data: dict, notes: str = '',
           machine: Optional[dict] = None) -> None:
    """Print the table (with the machine line) and write the JSON (``machine``: the run's)."""
    machine = machine or machine_info()
    print('\n## %s\n' % title)
    print('Machine: %s\n' % machine_line(machine))
    print(markdown)
    if notes:
        print('\n' + notes)
    write_result(name, title, markdown, data, notes, machine)


def base_parser(doc: str) -> argparse.ArgumentParser:
    """Return an argument parser with ``--quick`` and ``--repeats``."""
    parser = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='fewer repeats, smaller cases')
    parser.add_argument('--repeats', type=int, default=None,
                        help='timed runs per case (default: 20, 5 with --quick)')
    return parser


def repeats_of(args, full: int = 20, quick: int = 5) -> int:
    """Return the number of timed runs per case from the parsed arguments."""
    if args.repeats:
        return int(args.repeats)
    return quick if args.quick else full


@contextlib.contextmanager
def quiet_stderr():
    """Redirect the process's stderr (file descriptor 2) to /dev/null inside the block."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def ros_domain_id() -> int:
    """Return ROS_DOMAIN_ID, set to a value in 150-199 (from the pid) when unset."""
    value = os.environ.get('ROS_DOMAIN_ID')
    if not value:
        value = str(150 + os.getpid() % 50)
        os.environ['ROS_DOMAIN_ID'] = value
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    return int(value)


PLANNER_EXE = os.path.join(ROOT, '.venv', 'bin', 'planner')


def sphere_marker_array(center, radius: float, frame_id: str = 'world', ns: str = 'bench',
                        marker_id: int = 0):
    """Return a MarkerArray that adds (or replaces) one SPHERE obstacle."""
    from visualization_msgs.msg import Marker, MarkerArray
    m = Marker()
    m.header.frame_id = frame_id
    m.ns, m.id = ns, int(marker_id)
    m.type, m.action = Marker.SPHERE, Marker.ADD
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in center)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 2.0 * float(radius)
    m.color.r, m.color.a = 1.0, 1.0
    return MarkerArray(markers=[m])


class PlannerProcess:
    """The node ``.venv/bin/planner`` in its own process (context manager)."""

    def __init__(self, params: dict, log_name: str = 'planner') -> None:
        self.params = params
        import tempfile
        self.log_path = os.path.join(tempfile.gettempdir(), 'mpemda_bench_%s_%d.log' % (
            log_name, os.getpid()))
        self.proc = None

    def __enter__(self) -> 'PlannerProcess':
        """Start the node with ``--ros-args -p name:=value`` for every parameter."""
        if not os.path.exists(PLANNER_EXE):
            raise RuntimeError('%s not found: run bash scripts/bootstrap.sh' % PLANNER_EXE)
        args = [PLANNER_EXE, '--ros-args']
        for name, value in self.params.items():
            if isinstance(value, bool):
                value = 'true' if value else 'false'
            args += ['-p', '%s:=%s' % (name, value)]
        self._log = open(self.log_path, 'w')
        env = dict(os.environ, PYTHONUNBUFFERED='1')
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        return self

    def __exit__(self, *exc) -> None:
        """Stop the node with SIGINT (SIGKILL after 5 s)."""
        import signal
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self._log.close()

    def alive(self) -> bool:
        """Return whether the node process still runs."""
        return self.proc is not None and self.proc.poll() is None


class RosClient:
    """
    A client rclpy node (own context, executor thread) that talks to the planner node.

    Publishes ``goal_pose``, ``obstacles`` and ``obstacle_cloud`` with the QoS of the
    contract, and records every ``planned_path`` (receive time, content, header stamp) and
    every ``/diagnostics`` message.
    """

    def __init__(self, name: str = 'bench_client') -> None:
        import threading
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import MarkerArray
        ros_domain_id()
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        # The QoS of the contract, as the node defines it.
        from mpemda_ros.node import GOAL_QOS as goal_qos, LATCHED_QOS as latched
        self.pub_goal = self.node.create_publisher(PoseStamped, 'goal_pose', goal_qos)
        self.pub_obstacles = self.node.create_publisher(MarkerArray, 'obstacles', latched)
        self.pub_cloud = self.node.create_publisher(PointCloud2, 'obstacle_cloud',
                                                    qos_profile_sensor_data)
        self.cond = threading.Condition()
        self.paths = []        # (perf_counter, time.time(), path (K, 3), stamp seconds)
        self.diagnostics = []  # (perf_counter, values dict, message)
        self.node.create_subscription(Path, 'planned_path', self._on_path, latched)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: B902  the context shut down
            pass

    def _on_path(self, msg) -> None:
        t, wall = time.perf_counter(), time.time()
        from mpemda_ros.conversions import path_from_msg
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        with self.cond:
            self.paths.append((t, wall, path_from_msg(msg), stamp))
            self.cond.notify_all()

    def _on_diag(self, msg) -> None:
        from mpemda_ros.conversions import diagnostics_values
        t = time.perf_counter()
        values = diagnostics_values(msg)
        text = msg.status[0].message if msg.status else ''
        with self.cond:
            self.diagnostics.append((t, values, text))
            self.cond.notify_all()

    def wait_for(self, predicate, timeout: float) -> bool:
        """Wait until ``predicate()`` (called under the lock) is true; return it."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
            return True

    def wait_for_subscribers(self, timeout: float = 20.0) -> bool:
        """Wait until the planner node subscribes to our goal and obstacles publishers."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.pub_goal.get_subscription_count() and \
                    self.pub_obstacles.get_subscription_count() and \
                    self.pub_cloud.get_subscription_count():
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        """Shut the client down."""
        import rclpy
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.thread.join(2.0)


def combined_readme() -> str:
    """Return the combined README of every bench/results/*.json (tables and machines)."""
    results = {}
    for path in glob.glob(os.path.join(RESULTS_DIR, '*.json')):
        try:
            with open(path) as fh:
                data = json.load(fh)
        except (OSError, ValueError):
            continue
        name = data.get('name') or os.path.splitext(os.path.basename(path))[0]
        results[name] = data
    names = [n for n in ORDER if n in results]  # other tools' JSON files stay out
    lines = ['# Benchmark results', '',
             'Written by `bash scripts/bench.sh` (see docs/benchmarks.md for what the numbers '
             'mean). Times are wall-clock on a shared 2-core machine (the tests of other '
             'engineers ran concurrently: see the load average of each section).', '']
    machines = [results[n]['machine'] for n in names
                if isinstance(results[n].get('machine'), dict)]
    if machines:
        lines += ['Machine: ' + machine_line(machines[0]), '']
    for name in names:
        data = results[name]
        title = data.get('title') or name
        lines += ['## %s' % title, '']
        machine = data.get('machine')
        if isinstance(machine, dict):
            lines += ['Run: %s' % machine_line(machine), '']
        elif name == 'distance':
            lines += ['Run: numpy %s, Python %s, %s' % (
                data.get('numpy', '?'), data.get('python', '?'), data.get('machine', '?')), '']
        lines += [data.get('markdown', '').rstrip(), '']
        if data.get('notes'):
            lines += [data['notes'].rstrip(), '']
    return '\n'.join(lines)


def main() -> None:
    """Write bench/results/README.md (``--readme``) or print the machine info."""
    parser = argparse.ArgumentParser(description='benchmark helpers')
    parser.add_argument('--readme', action='store_true',
                        help='write bench/results/README.md from the JSON results')
    args = parser.parse_args()
    if args.readme:
        text = combined_readme()
        os.makedirs(RESULTS_DIR, exist_ok=True)
        path = os.path.join(RESULTS_DIR, 'README.md')
        with open(path, 'w') as fh:
            fh.write(text)
        print('written %s' % os.path.relpath(path, ROOT))
    else:
        print(json.dumps(machine_info(), indent=2))


if __name__ == '__main__':
    main()

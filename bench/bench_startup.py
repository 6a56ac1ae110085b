"""
Start-up to the first path: source trees side by side, runs interleaved.

For each run a fresh node process (``python -m mpemda_ros.node`` with the tree first on
``sys.path``, everything else from this venv) starts with its default parameters, which
plan the paper scene at once. Three times are taken from the moment the process is
started:

* ``published``: the stamp of the node's own log line that says the plan succeeded
  (the node's clock, i.e. when the path went out);
* ``received``: when a client that was running before the process started received the
  latched ``planned_path``: what a robot stack waits for, DDS discovery included;
* ``cpu``: the CPU time (user + system) the node process had used when it logged that
  line: what the start-up costs, much less sensitive to the load of a shared machine than
  the wall times;
* ``import``: ``python -c 'import mpemda_ros.node'`` alone, in a separate process.

Usage::

    python bench/bench_startup.py --tree before=/path/to/old/tree --tree after=. \
        --tree floor=floor --runs 10

``floor`` (bench/startup_floor.py) is a node with the planner's interface and imports but
none of its code: the part of the start-up no change in this package can remove.

Every tree runs once before the measured runs (byte code, page cache). Each run uses its
own ``ROS_DOMAIN_ID`` (from ``--domain``), so that no participant of an earlier run is
discovered. The machine is shared: compare the trees by their ratios.
"""

import argparse
import os
import re
import subprocess
import sys
import threading
import time

import common  # noqa: I100  (first: pins BLAS threads)

import numpy as np  # noqa: I100

#: The tree name of ``bench/startup_floor.py``: any rclpy node with the planner's interface.
FLOOR = 'floor'
LOG_STAMP = re.compile(r'\[(\d+\.\d+)\] \[[^\]]*\]: plan SUCCEEDED')


def _env(domain: int) -> dict:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    env.pop('PYTHONPATH', None)
    # Byte code as an installed package has it (pip compiles on install): a source tree
    # gets its __pycache__ in the warm-up run.
    env.pop('PYTHONDONTWRITEBYTECODE', None)
    return env


def _command(tree: str) -> list:
    """Return the command that starts the node of ``tree`` (``floor``: the floor process)."""
    if tree == FLOOR:
        return [sys.executable, os.path.join(common.ROOT, 'bench', 'startup_floor.py')]
    return [sys.executable, '-m', 'mpemda_ros.node']


def import_time(tree: str) -> float:
    """Return the wall time (s) of ``import mpemda_ros.node`` in a new process in ``tree``."""
    if tree == FLOOR:
        return float('nan')
    started = time.time()
    subprocess.run([sys.executable, '-c', 'import mpemda_ros.node'], cwd=tree, check=True,
                   env=_env(0))
    return time.time() - started


def _cpu_seconds(pid: int) -> float:
    """Return the CPU time (user + system, s) that process ``pid`` has used so far."""
    with open('/proc/%d/stat' % pid) as fh:
        fields = fh.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def first_path(tree: str, domain: int, timeout: float = 30.0) -> dict:
    """Start a node in ``tree`` and return when its first path was published and received."""
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from nav_msgs.msg import Path
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('startup_client', context=context)
    got = threading.Event()
    received = []

    def on_path(msg: Path) -> None:
        if not got.is_set():
            received.append(time.time())
            got.set()

    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(Path, 'planned_path', on_path, qos)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=lambda: executor.spin_until_future_complete(
        rclpy.task.Future(), timeout_sec=timeout), daemon=True)
    spinner.start()
    time.sleep(1.0)   # the client runs already when the node starts
    started = time.time()
    process = subprocess.Popen(_command(tree), cwd=common.ROOT if tree == FLOOR else tree,
                               env=_env(domain), stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    published = cpu = None
    deadline = started + timeout
    lines = []
    try:
        for line in process.stdout:
            lines.append(line)
            match = LOG_STAMP.search(line)
            if match:
                published = float(match.group(1))
                cpu = _cpu_seconds(process.pid)
                break
            if time.time() > deadline:
                break
        got.wait(max(0.0, deadline - time.time()))
    finally:
        process.send_signal(2)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    if published is None or not received:
        raise RuntimeError('no first path from %s:\n%s' % (tree, ''.join(lines[-20:])))
    return {'published': published - started, 'received': received[0] - started, 'cpu': cpu}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--tree', action='append', required=True,
                        help='NAME=PATH of a source tree (repeat; the first is the baseline); '
                        'PATH %s runs bench/startup_floor.py instead' % FLOOR)
    parser.add_argument('--runs', type=int, default=10)
    parser.add_argument('--domain', type=int, default=150)
    args = parser.parse_args()
    trees = [item.split('=', 1) for item in args.tree]
    samples = {name: {'import': [], 'published': [], 'cpu': [], 'received': []}
               for name, _ in trees}
    domain = args.domain
    for _, path in trees:   # warm-up: byte code and the page cache, not measured
        import_time(path)
        first_path(path, domain)
        domain += 1
    for run in range(args.runs):
        for name, path in trees:
            samples[name]['import'].append(import_time(path))
            times = first_path(path, domain)
            domain += 1
            for key, value in times.items():
                samples[name][key].append(value)
            print('run %d %s: import %.2f s, published %.2f s, cpu %.2f s, received %.2f s'
                  % (run, name, samples[name]['import'][-1], times['published'], times['cpu'],
                     times['received']), flush=True)
    base = trees[0][0]
    rows = []
    for name, _ in trees:
        row = [name]
        for key in ('import', 'published', 'cpu', 'received'):
            values = np.asarray(samples[name][key], float)
            if np.isnan(values).all():
                row.append('')
                continue
            median = float(np.median(values))
            ratio = median / float(np.median(samples[base][key]))
            row.append('%.2f s (%.2f-%.2f), %.2fx' % (median, values.min(), values.max(),
                                                      ratio))
        rows.append(row)
    text = common.table(['tree', 'import mpemda_ros.node', 'start -> path published',
                         'CPU time to the path', 'start -> path received by a running client'],
                        rows)
    print(common.machine_line(common.machine_info()))
    print(text)
    common.write_result('startup', 'Start-up to the first path', text,
                        {'trees': dict(trees), 'samples': samples},
                        notes='medians (min-max) and ratios to %s, runs interleaved' % base)


if __name__ == '__main__':
    main()

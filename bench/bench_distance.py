"""
Benchmark d_obs throughput on the paper scene: fused Scene.distance vs per-obstacle numpy.

The fused evaluator runs compiled (mpemda_ros.kernels, loaded first) and, in the same
process on the same points, on its numpy path (``kernels.numpy_path()``).

Run: ``python bench/bench_distance.py [--quick]`` (single core).  Prints a markdown table and
writes it as JSON to ``bench/results/distance.json``.

The baseline is the straightforward version: each obstacle takes the points into its own
body frame (inverse of Eq. 2), computes its exact distance with plain numpy expressions, and
the results are combined with ``np.minimum``.  Both run in this process on the same points.
"""

import argparse
import json
import math
import os
import platform
import sys
import time

os.environ['OMP_NUM_THREADS'] = '1'
os.environ['OPENBLAS_NUM_THREADS'] = '1'
os.environ['MKL_NUM_THREADS'] = '1'

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from mpemda_ros import kernels  # noqa: E402
from mpemda_ros.scene import (  # noqa: E402
    Cone, Cuboid, Cylinder, IncompleteCylinder, load_scene, Sphere,
)
import numpy as np  # noqa: E402

PAPER = os.path.join(ROOT, 'config', 'paper_scene.yaml')
RESULTS = os.path.join(ROOT, 'bench', 'results', 'distance.json')
LOW = np.array([-2.0, -4.0, -3.0])
HIGH = np.array([22.0, 6.0, 4.0])


def baseline_distance(scene, points):
    """Straightforward per-obstacle numpy d_obs: transform, distance, np.minimum."""
    d = np.full(points.shape[0], np.inf)
    for o in scene.obstacles:
        q = (points - o.pose.translation) @ o.pose.rotation
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        if isinstance(o, Sphere):
            di = np.maximum(np.linalg.norm(q, axis=1) - o.radius, 0.0)
        elif isinstance(o, Cuboid):
            di = np.linalg.norm(np.maximum(np.abs(q) - np.array(o.size) / 2, 0.0), axis=1)
        elif isinstance(o, Cylinder):
            rho = np.sqrt(x * x + y * y)
            dz = np.maximum(np.maximum(-z, z - o.height), 0.0)
            di = np.sqrt(np.maximum(rho - o.radius, 0.0) ** 2 + dz ** 2)
        elif isinstance(o, Cone):
            r, h = o.radius, o.height
            rho = np.sqrt(x * x + y * y)
            cap = np.sqrt(np.maximum(rho - r, 0.0) ** 2 + (z - h) ** 2)
            t = np.clip((r * rho + h * z) / (r * r + h * h), 0.0, 1.0)
            slant = np.sqrt((rho - t * r) ** 2 + (z - t * h) ** 2)
            inside = (z <= h) & (h * rho <= r * z)
            di = np.where(inside, 0.0, np.minimum(cap, slant))
        elif isinstance(o, IncompleteCylinder):
            r, a, h = o.radius, o.cut, o.height
            s = math.sqrt(r * r - a * a)
            rho = np.sqrt(x * x + y * y)
            wedge = s * x + a * np.abs(y) < 0
            flat = np.hypot(np.maximum(-a - x, 0.0), np.maximum(np.abs(y) - s, 0.0))
            d2 = np.where(wedge, flat, np.maximum(rho - r, 0.0))
            dz = np.maximum(np.maximum(-z, z - h), 0.0)
            di = np.sqrt(d2 ** 2 + dz ** 2)
        else:
            di = o.distance(points)
        d = np.minimum(d, di)
    for w in scene.walls:
        d = np.minimum(d, np.maximum((points - w.point) @ w.normal, 0.0))
    return d


def _time(fn, points, repeats):
    fn(points)                                     # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(points)
        times.append(time.perf_counter() - t0)
    return np.array(times)


def _numpy_path(scene):
    def distance(points):
        with kernels.numpy_path():
            return scene.distance(points)
    return distance


def run(sizes, budget):
    """Time the three versions for each M; return a list of result rows."""
    kernels.load()
    scene = load_scene(PAPER)
    rng = np.random.default_rng(0)
    rows = []
    for m in sizes:
        pts = rng.uniform(LOW, HIGH, size=(m, 3))
        err = float(np.max(np.abs(scene.distance(pts) - baseline_distance(scene, pts))))
        repeats = int(min(500, max(5, budget / (m * 4e-7))))
        row = {'M': m, 'repeats': repeats, 'max_abs_diff': err}
        for label, fn in (('fused', scene.distance), ('numpy_path', _numpy_path(scene)),
                          ('baseline', lambda p: baseline_distance(scene, p))):
            t = _time(fn, pts, repeats)
            med, p95 = float(np.median(t)), float(np.percentile(t, 95))
            row[label] = {'median_s': med, 'p95_s': p95, 'median_pts_per_s': m / med,
                          'p95_pts_per_s': m / p95}
        row['speedup'] = row['baseline']['median_s'] / row['fused']['median_s']
        row['compiled_speedup'] = row['numpy_path']['median_s'] / row['fused']['median_s']
        rows.append(row)
    return rows


def table(rows):
    """Return the markdown table of the result rows."""
    out = ['| M | fused median (M pts/s) | fused p95 (M pts/s) | fused median us/call '
           '| numpy path us/call | compiled / numpy path | baseline median (M pts/s) '
           '| baseline p95 (M pts/s) | speedup | max diff |',
           '|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|']
    for r in rows:
        f, n, b = r['fused'], r['numpy_path'], r['baseline']
        out.append(f"| {r['M']:,} | {f['median_pts_per_s'] / 1e6:.2f} | "
                   f"{f['p95_pts_per_s'] / 1e6:.2f} | {f['median_s'] * 1e6:.0f} | "
                   f"{n['median_s'] * 1e6:.0f} | {r['compiled_speedup']:.2f}x | "
                   f"{b['median_pts_per_s'] / 1e6:.2f} | {b['p95_pts_per_s'] / 1e6:.2f} | "
                   f"{r['speedup']:.2f}x | {r['max_abs_diff']:.1e} |")
    return '\n'.join(out)


def main():
    """Run the benchmark, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='fewer repeats')
    ap.add_argument('--sizes', type=int, nargs='*',
                    default=[50, 240, 500, 2000, 10000, 100000, 1000000])
    args = ap.parse_args()
    rows = run(args.sizes, budget=0.5 if args.quick else 3.0)
    text = table(rows)
    print('d_obs on the paper scene (5 obstacles, 4 walls), one core, float64\n')
    print(text)
    os.makedirs(os.path.dirname(RESULTS), exist_ok=True)
    with open(RESULTS, 'w') as fh:
        json.dump({'scene': 'config/paper_scene.yaml', 'numpy': np.__version__,
                   'kernels': kernels.status(),
                   'python': platform.python_version(), 'machine': platform.machine(),
                   'threads': 1, 'rows': rows, 'markdown': text}, fh, indent=2)
    print(f'\nwritten {os.path.relpath(RESULTS, ROOT)}')


if __name__ == '__main__':
    main()

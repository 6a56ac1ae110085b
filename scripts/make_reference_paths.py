#!/usr/bin/env python3
"""
Write test/data/reference_paths.json: every variant's plan of the reference scenes, to the bit.

Run it with the source tree to take the reference from on PYTHONPATH, e.g. a checkout of the
commit before a restructuring::

    PYTHONPATH=/tmp/start python3 scripts/make_reference_paths.py --label bbd6210

It plans every variant (ES1..VS3, APF1..APF4, AUTO) with ``mpemda_ros.planners.plan`` on the
paper scene (config/paper_scene.yaml of THIS repository) and on the scene files of
test/data/reference_scenes/, with PlannerConfig's defaults except ``n`` (the paper's Table 4
n of ES1, ES2 and ES3) and the node's ``body_clearance=False``. Per (scene, variant) it
stores the status, reason, steps, the winning variant and n, the path and the metrics
P_long, max_psi_deg, min_d_obs and J, every float as ``float.hex`` (exact). A plan that
takes longer than ``--max-seconds`` is left out (listed under ``dropped``) to keep the
test that replays the file quick.

Only the planner API that the reference commit already has is used (``planners.plan``,
``PlannerConfig``, ``PlanningProblem.from_scene``, ``scene.load_scene``).
test/test_reference_paths.py replays the cases with the current code (the problem from
``PlanningProblem.from_scene(scene, PlannerConfig.from_flat(**config))``: the flat names
of the reference commit's PlannerConfig are the flat names of today's groups).
"""

import argparse
import json
import os
import sys
import time
from typing import Any, Dict, List, Optional, Tuple

from mpemda_ros import planners
from mpemda_ros.scene import load_scene
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER_SCENE = os.path.join(ROOT, 'config', 'paper_scene.yaml')
SCENES_DIR = os.path.join(ROOT, 'test', 'data', 'reference_scenes')
OUTPUT = os.path.join(ROOT, 'test', 'data', 'reference_paths.json')

VARIANTS = ('ES1', 'ES2', 'ES3', 'VS1', 'VS2', 'VS3', 'APF1', 'APF2', 'APF3', 'APF4', 'AUTO')
#: The n of Table 4 for the fixed-step variants (the others choose or ignore n).
TABLE4_N = {'ES1': 1.9, 'ES2': 2.9, 'ES3': 1.5}
METRICS = ('P_long', 'max_psi_deg', 'min_d_obs', 'J')


def config_for(variant: str) -> Dict[str, Any]:
    """Return the PlannerConfig fields (by name) that differ from the defaults."""
    config: Dict[str, Any] = {'variant': variant, 'body_clearance': False}
    if variant in TABLE4_N:
        config['n'] = TABLE4_N[variant]
    return config


def scene_files(scenes_dir: str = SCENES_DIR) -> List[Tuple[str, str]]:
    """Return ``(name, path)`` of the paper scene and of every reference scene file."""
    files = [('paper', PAPER_SCENE)]
    for name in sorted(os.listdir(scenes_dir)):
        if name.endswith('.yaml'):
            files.append((name[:-len('.yaml')], os.path.join(scenes_dir, name)))
    return files


def problem_for(scene: Any, config: Dict[str, Any]) -> Any:
    """Return the planning problem of ``scene`` with ``PlannerConfig(**config)``."""
    return planners.PlanningProblem.from_scene(scene, planners.PlannerConfig(**config))


def _hex(value: Optional[float]) -> Optional[str]:
    return None if value is None else float(value).hex()


def record(result: Any) -> Dict[str, Any]:
    """Return the exact record of a PlanResult (floats as ``float.hex``)."""
    metrics = result.metrics
    return {
        'status': result.status.value,
        'reason': result.reason,
        'variant': result.variant,
        'n': _hex(result.n),
        'steps': int(result.steps),
        'path': [[_hex(v) for v in point] for point in np.asarray(result.path, float)],
        'metrics': None if metrics is None else {
            key: _hex(getattr(metrics, key)) for key in METRICS},
    }


def main(argv: Optional[List[str]] = None) -> int:
    """Plan every (scene, variant) and write the JSON; return the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--out', default=OUTPUT)
    parser.add_argument('--scenes', default=SCENES_DIR)
    parser.add_argument('--label', default='', help='where the reference comes from')
    parser.add_argument('--max-seconds', type=float, default=2.0,
                        help='leave out a plan that takes longer than this')
    args = parser.parse_args(argv)
    print('planning with %s' % planners.__file__, file=sys.stderr)
    cases: List[Dict[str, Any]] = []
    dropped: List[Dict[str, Any]] = []
    for name, path in scene_files(args.scenes):
        scene = load_scene(path)
        for variant in VARIANTS:
            config = config_for(variant)
            started = time.perf_counter()
            result = planners.plan(problem_for(scene, config))
            seconds = time.perf_counter() - started
            print('%-14s %-5s %-15s %6.0f ms' % (name, variant, result.status.value,
                                                 seconds * 1e3), file=sys.stderr)
            case = {'scene': name, 'config': config}
            if seconds > args.max_seconds:
                dropped.append(dict(case, seconds=round(seconds, 2)))
                continue
            cases.append(dict(case, result=record(result)))
    data = {
        'source': args.label,
        'scenes': {name: os.path.relpath(path, ROOT) for name, path in scene_files(args.scenes)},
        'max_seconds': args.max_seconds,
        'cases': cases,
        'dropped': dropped,
    }
    with open(args.out, 'w', encoding='utf-8') as fh:
        json.dump(data, fh, indent=1)
        fh.write('\n')
    print('%d cases, %d dropped -> %s' % (len(cases), len(dropped), args.out), file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""
Every variant plans the reference scenes exactly as the reference commit did, to the bit.

test/data/reference_paths.json was written by scripts/make_reference_paths.py with an
earlier source tree on PYTHONPATH (its ``source``); this replays every stored (scene,
variant) with the current code and compares status, reason, steps, winner, n, every path
coordinate and the metrics P_long, max psi, min d_obs and J as ``float.hex`` strings (so
that even the sign of a zero counts).
"""

import dataclasses
import json
import os

from mpemda_ros.pipeline import plan, variants
from mpemda_ros.problem import PlannerConfig, PlanningProblem
from mpemda_ros.scene import load_scene
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
with open(os.path.join(ROOT, 'test', 'data', 'reference_paths.json'), encoding='utf-8') as _fh:
    DATA = json.load(_fh)
CASES = DATA['cases']
METRICS = ('P_long', 'max_psi_deg', 'min_d_obs', 'J')
_SCENES = {}

pytestmark = pytest.mark.slow


def _scene(name):
    if name not in _SCENES:
        _SCENES[name] = load_scene(os.path.join(ROOT, DATA['scenes'][name]))
    return _SCENES[name]


def _hex(value):
    return None if value is None else float(value).hex()


def test_the_reference_covers_every_variant_and_scene():
    """The stored cases are the full grid less the listed slow ones, with a known source."""
    assert DATA['source'] and 'paper' in DATA['scenes']
    fields = {f.name for f in dataclasses.fields(PlannerConfig)}
    seen = []
    for case in CASES + DATA['dropped']:
        assert set(case['config']) <= fields
        assert case['config']['body_clearance'] is False
        seen.append((case['scene'], case['config']['variant']))
    assert sorted(seen) == sorted((scene, v) for scene in DATA['scenes'] for v in variants())
    for path in DATA['scenes'].values():
        assert os.path.isfile(os.path.join(ROOT, path))


@pytest.mark.parametrize('case', CASES, ids=['%s-%s' % (c['scene'], c['config']['variant'])
                                             for c in CASES])
def test_plan_is_bit_identical_to_the_reference(case):
    problem = PlanningProblem.from_scene(_scene(case['scene']), PlannerConfig(**case['config']))
    result = plan(problem)
    expected = case['result']
    assert result.status.value == expected['status']
    assert result.reason == expected['reason']
    assert result.variant == expected['variant']
    assert _hex(result.n) == expected['n']
    assert result.steps == expected['steps']
    metrics = None if result.metrics is None else {
        key: _hex(getattr(result.metrics, key)) for key in METRICS}
    assert metrics == expected['metrics']
    path = [[_hex(v) for v in point] for point in np.asarray(result.path, float)]
    assert len(path) == len(expected['path'])
    assert path == expected['path']

"""
Every variant plans the reference scenes exactly as the reference commit did, to the bit.

test/data/reference_paths.json was written by scripts/make_reference_paths.py with an
earlier source tree on PYTHONPATH (its ``source``); this replays every stored (scene,
variant) with the current code and compares status, reason, steps, winner, n, every path
coordinate and the metrics P_long, max psi, min d_obs and J as ``float.hex`` strings (so
that even the sign of a zero counts).

The reference predates the time budget: its cases run without the fallback, AUTO without
its COMPLETE stage and with a budget no run reaches. With the defaults (fallback, COMPLETE
stage, a budget of 1 s) every case that was feasible is still the same, to the bit.
COMPLETE itself is not stored: its anytime runs depend on the time they get.
"""

import json
import os

from mpemda_ros.pipeline import COMPLETE, plan, variants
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
#: The config of the stored behaviour: no fallback, no COMPLETE stage, no budget reached.
AS_STORED = {'fallback': False, 'complete_stage': False, 'time_budget': 3600.0}
FEASIBLE = [c for c in CASES if c['result']['status'] == 'SUCCEEDED']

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
    fields = set(PlannerConfig().flat())
    seen = []
    for case in CASES + DATA['dropped']:
        assert set(case['config']) <= fields
        assert case['config']['body_clearance'] is False
        seen.append((case['scene'], case['config']['variant']))
    assert sorted(seen) == sorted((scene, v) for scene in DATA['scenes'] for v in variants()
                                  if v != COMPLETE)
    assert not set(AS_STORED) & set(DATA['cases'][0]['config'])
    for path in DATA['scenes'].values():
        assert os.path.isfile(os.path.join(ROOT, path))


def _assert_as_stored(result, expected):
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


def _ids(cases):
    return ['%s-%s' % (c['scene'], c['config']['variant']) for c in cases]


@pytest.mark.parametrize('case', CASES, ids=_ids(CASES))
def test_plan_is_bit_identical_to_the_reference(case):
    config = PlannerConfig.from_flat(**dict(case['config'], **AS_STORED))
    result = plan(PlanningProblem.from_scene(_scene(case['scene']), config))
    _assert_as_stored(result, case['result'])


@pytest.mark.parametrize('case', FEASIBLE, ids=_ids(FEASIBLE))
def test_feasible_cases_are_unchanged_with_the_defaults(case):
    """
    The budget, the fallback and the COMPLETE stage leave a feasible result as it was.

    Unless the budget cut AUTO's walks on a loaded machine (the result says so).
    """
    config = PlannerConfig.from_flat(**case['config'])
    problem = PlanningProblem.from_scene(_scene(case['scene']), config)
    result = plan(problem)
    if result.info.get('deadline_reached'):
        pytest.skip('the budget of %g s ran out on this machine' % config.search.time_budget)
    _assert_as_stored(result, case['result'])
    assert result.info['stage'] == ('apf' if case['config']['variant'].startswith('APF')
                                    else 'mpemda')
    assert 'fallback' not in result.info
    assert 0.0 <= result.info['first_feasible_ms'] <= result.planning_ms

"""Every variant plans the reference scenes exactly as the reference commit did, to the bit.

test/data/reference_paths.json was written by scripts/make_reference_paths.py with an
earlier source tree on PYTHONPATH (its ``source``); this replays every stored (scene,
variant) with the current code and compares status, reason, steps, winner, n, every path
coordinate and the metrics P_long, max psi, min d_obs and J as ``float.hex`` strings.
"""

import dataclasses
import importlib.util
import json
import os

import pytest

from mpemda_ros import planners
from mpemda_ros.scene import load_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REFERENCE = os.path.join(ROOT, 'test', 'data', 'reference_paths.json')


def _load_script():
    path = os.path.join(ROOT, 'scripts', 'make_reference_paths.py')
    spec = importlib.util.spec_from_file_location('make_reference_paths', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


SCRIPT = _load_script()
with open(REFERENCE, encoding='utf-8') as _fh:
    DATA = json.load(_fh)
CASES = DATA['cases']
_SCENES = {}

pytestmark = pytest.mark.slow


def _scene(name):
    if name not in _SCENES:
        _SCENES[name] = load_scene(os.path.join(ROOT, DATA['scenes'][name]))
    return _SCENES[name]


def test_the_reference_covers_every_variant_and_scene():
    """The stored cases are the full grid less the listed slow ones, with a known source."""
    assert DATA['source']
    fields = {f.name for f in dataclasses.fields(planners.PlannerConfig)}
    seen = set()
    for case in CASES + DATA['dropped']:
        assert set(case['config']) <= fields
        seen.add((case['scene'], case['config']['variant']))
    assert seen == {(scene, v) for scene in DATA['scenes'] for v in SCRIPT.VARIANTS}
    assert len(seen) == len(CASES) + len(DATA['dropped'])
    assert {name for name, _ in SCRIPT.scene_files()} == set(DATA['scenes'])


@pytest.mark.parametrize('case', CASES, ids=['%s-%s' % (c['scene'], c['config']['variant'])
                                             for c in CASES])
def test_plan_is_bit_identical_to_the_reference(case):
    problem = SCRIPT.problem_for(_scene(case['scene']), case['config'])
    got = SCRIPT.record(planners.plan(problem))
    expected = case['result']
    for key in ('status', 'reason', 'variant', 'n', 'steps', 'metrics'):
        assert got[key] == expected[key], key
    assert len(got['path']) == len(expected['path'])
    assert got['path'] == expected['path']

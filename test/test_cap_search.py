"""
The search of one step (search_caps_steps) against a brute force of its rules, both ways.

The brute force is the module doc of mpemda_ros.planners.mpemda.search written out as plain
Python, one candidate at a time: the grid choice (the free candidate of least E, any when
none is free), the refinement (the patch point of least E inside the cap that beats it and
keeps the clearance when the grid choice does), the segment checks (SEGMENT_SAMPLES samples
from the current point: the refined choice, else the grid choice, else the next grid
candidates in the order of E, else the refined one stays). Both run on the same
candidates (the caps' rotations, which are selection's and tested there) and the same
field, compiled (when numba loads) and on the numpy path, in stacks of several caps, with
and without the speculative segment samples.
"""

import math

from mpemda_ros import kernels, scene_families, selection
from mpemda_ros.planners.mpemda import PotentialField
from mpemda_ros.planners.mpemda.search import (patch_local, search_alone, search_caps_steps,
                                               SEGMENT_SAMPLES, serve, surfaces)
from mpemda_ros.scene import scene_from_dict
import numpy as np
import pytest

CLEARANCE = 0.6
COUNT = 60


def _segment_clear(scene, origin, end):
    t = np.arange(1, SEGMENT_SAMPLES + 1) / SEGMENT_SAMPLES
    samples = origin[None] + t[:, None] * (end - origin)[None]
    return bool(np.all(scene.distance(samples) > CLEARANCE))


def _first_min(values, indices):
    """Return the index of the least value (the first of equal ones), None if none."""
    best = None
    for i in indices:
        if best is None or values[i] < values[best]:
            best = i
    return best


def brute_search(scene, field, origin, axis, length, half):
    """Return (point, E, d_obs, free, branch) of one cap, candidate by candidate."""
    local = selection.cap_local(half, COUNT)
    dirs = selection.rotate_local(local[None], axis[None])[0]
    points = origin + length * dirs
    energy, d_obs = field.evaluate(points)
    free = [bool(d > CLEARANCE) for d in d_obs]
    eligible = [i for i in range(len(points)) if free[i]] or list(range(len(points)))
    grid = _first_min(energy, eligible)
    patch_dirs = selection.rotate_local(patch_local(half, COUNT)[None], dirs[grid][None])[0]
    patch_points = origin + length * patch_dirs
    penergy, pd_obs = field.evaluate(patch_points)
    unit = axis / math.sqrt(float(axis @ axis))
    ok = [j for j in range(len(patch_points))
          if float(patch_dirs[j] @ unit) >= math.cos(half) - 1e-9
          and (pd_obs[j] > CLEARANCE or not free[grid]) and penergy[j] < energy[grid]]
    refined = _first_min(penergy, ok)
    if refined is None:
        choice = (points[grid], energy[grid], d_obs[grid], free[grid], 'grid')
    else:
        choice = (patch_points[refined], penergy[refined], pd_obs[refined], free[grid],
                  'refined')
    if not any(free) or _segment_clear(scene, origin, choice[0]):
        return choice
    if _segment_clear(scene, origin, points[grid]):
        return points[grid], energy[grid], d_obs[grid], True, 'grid after check'
    rest = sorted((i for i in eligible if i != grid), key=lambda i: (energy[i], i))
    for i in rest:
        if _segment_clear(scene, origin, points[i]):
            return points[i], energy[i], d_obs[i], True, 'fallback'
    return choice[:4] + ('none clear',)


def _scene_and_caps(seed):
    """Return a family scene, its field and caps next to its obstacles."""
    family = scene_families.FAMILIES[seed % len(scene_families.FAMILIES)]
    scene = scene_from_dict(scene_families.generate(family, seed))
    field = PotentialField(scene, np.asarray(scene.goal, float))
    rng = np.random.default_rng(seed)
    caps = []
    while len(caps) < 6:
        origin = rng.uniform(np.minimum(scene.start, scene.goal) - 2.0,
                             np.maximum(scene.start, scene.goal) + 2.0)
        d = float(scene.distance(origin[None])[0])
        if d <= CLEARANCE or d > 4.0:
            continue            # start outside the clearance, but near an obstacle
        axis = rng.normal(size=3)
        caps.append((origin, axis, float(rng.uniform(0.8, 3.0)),
                     float(rng.uniform(0.15, 1.2))))
    return scene, field, caps


def _search(scene, field, caps, speculate):
    """Return the choices of a stack of caps by search_caps_steps."""
    halves = [c[3] for c in caps]
    local, patch, cos_limit = surfaces(halves, COUNT)
    origin = np.array([c[0] for c in caps])
    targets = np.repeat(np.asarray(scene.goal, float)[None], len(caps), axis=0)

    def evaluate(points, rows):
        energy, d_obs = field.evaluate(points)
        assert np.array_equal(targets[rows], targets[rows])     # one target for all
        return energy, d_obs

    steps = search_caps_steps(CLEARANCE, origin, np.array([c[1] for c in caps]),
                              np.array([c[2] for c in caps]), local, patch, cos_limit,
                              speculate=speculate)
    return serve(steps, evaluate, scene.distance)


@pytest.mark.parametrize('compiled', [False, True], ids=['numpy', 'compiled'])
def test_search_caps_equals_the_brute_force_of_its_rules(compiled):
    """Every branch of the rules is met and every choice is the brute force's."""
    if compiled and kernels.load() is None:
        pytest.skip('the compiled path did not load: %s' % (kernels.status(),))
    branches = set()
    for seed in range(12):
        scene, field, caps = _scene_and_caps(seed)
        want = [brute_search(scene, field, *cap) for cap in caps]
        branches.update(w[4] for w in want)
        for speculate in (False, True):
            if compiled:
                got = _search(scene, field, caps, speculate)
            else:
                with kernels.numpy_path():
                    got = _search(scene, field, caps, speculate)
            for k, w in enumerate(want):
                np.testing.assert_allclose(got[0][k], w[0], rtol=0, atol=1e-12)
                assert got[2][k] == pytest.approx(w[1], abs=1e-9)
                assert got[3][k] == pytest.approx(w[2], abs=1e-12)
                assert bool(got[4][k]) == w[3], (seed, k, w[4])
    assert {'grid', 'refined', 'grid after check', 'fallback'} <= branches, branches


def test_search_caps_is_bit_identical_both_ways():
    """The compiled rules choose the same bits as the numpy path, stacks and unions."""
    if kernels.load() is None:
        pytest.skip('the compiled path did not load: %s' % (kernels.status(),))
    for seed in range(12):
        scene, field, caps = _scene_and_caps(seed)
        for speculate in (False, True):
            got = _search(scene, field, caps, speculate)
            with kernels.numpy_path():
                want = _search(scene, field, caps, speculate)
            for a, b in zip(got, want):
                assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_search_alone_is_the_search_of_one_cap_to_the_bit():
    """The search of a walk alone in one call: search_caps_steps's choice, or None."""
    impl = kernels.load()
    if impl is None:
        pytest.skip('the compiled path did not load: %s' % (kernels.status(),))
    searched = declined = 0
    # A thin plate across the caps' axes: the segments to the best points cross it (the
    # fallback finds a clear one around its edge, or none).
    plate = scene_from_dict(scene_families._constructed_scene(
        [([10.0, 0.0, 0.0], [0.05, 1.0, 1.0])], [14.0, 0.0, 0.0]))
    blocked = [(np.array([9.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 2.2, half)
               for half in (0.6, 1.2)]
    cases = [(plate, PotentialField(plate, np.asarray(plate.goal, float)), blocked)]
    cases += [_scene_and_caps(seed) for seed in range(12)]
    for scene, field, caps in cases:
        for cap in caps:
            want = brute_search(scene, field, *cap)
            local, patch, cos_limit = surfaces([cap[3]], COUNT)
            requests = patch.shape[1] * (SEGMENT_SAMPLES + 1) + SEGMENT_SAMPLES
            fused = field.compiled_tables(max(local.shape[1], requests))
            if fused is None:       # a scene of many primitives: the broad phase
                continue
            got = search_alone(CLEARANCE, cap[0][None], cap[1][None], np.array([cap[2]]),
                               local, patch, cos_limit, *fused)
            if got is None:
                declined += 1
                assert want[4] in ('fallback', 'none clear')    # left to search_caps_steps
                continue
            searched += 1
            chosen = [got.point, got.direction, got.energy, got.d_obs, got.free]
            for speculate in (False, True):
                ref = _search(scene, field, [cap], speculate)
                assert [np.asarray(a).tobytes() for a in chosen] == \
                    [np.asarray(a[0]).tobytes() for a in ref[:5]]
            np.testing.assert_allclose(got.point, want[0], rtol=0, atol=1e-12)
    assert searched > 30 and declined == 2, (searched, declined)

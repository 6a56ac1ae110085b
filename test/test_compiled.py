"""
The compiled hot paths (mpemda_ros.kernels) run both ways, and the package runs without them.

One source, three runs: compiled by numba, the same functions run as plain Python
(:func:`kernels.python_functions`, and numba's own NUMBA_DISABLE_JIT), and the element
functions evaluated as numpy on blocks (the path without numba).  The truth of each
comparison is the other run, to the bit; the truth of the kernels themselves (exact
distances, Eq. 3-6) is test_scene's.  Without numba (its import blocked) the package
imports, plans the same paths and says so once in the log; a cache folder that cannot be
written leaves the compiled path working.
"""

import contextlib
import dataclasses
import json
import math
import os
import subprocess
import sys

from mpemda_ros import (evaluation, follow, invariants, kernels, potential, scene_families,
                        selection, sweep)
from mpemda_ros.pipeline import plan
from mpemda_ros.planners.mpemda import field
from mpemda_ros.problem import PlanningProblem
from mpemda_ros.scene import (Cone, Cuboid, Cylinder, HalfSpace, IncompleteCylinder, load_scene,
                              Pose, Scene, scene_from_dict, Sphere)
from mpemda_ros.sweep import sweep_limits
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, 'config', 'paper_scene.yaml')
numba = pytest.importorskip('numba', reason='the compiled path needs numba')


@pytest.fixture(scope='module')
def impl():
    """Return the compiled functions (loaded now)."""
    ns = kernels.load()
    assert ns is not None and kernels.status()[0] == 'compiled', kernels.status()
    return ns


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


def _family_scenes():
    out = [load_scene(PAPER)]
    for family in scene_families.FAMILIES:
        out += [scene_from_dict(scene_families.generate(family, seed)) for seed in range(3)]
    return out + [scene_from_dict(scene_families.constructed(name))
                  for name in scene_families.CONSTRUCTED]


def _points(scene, rng, count):
    lo = np.minimum(scene.start, scene.goal) - 5.0
    hi = np.maximum(scene.start, scene.goal) + 5.0
    return rng.uniform(lo, hi, (count, 3))


def test_chunk_distance_compiled_equals_its_python_run(impl):
    """The compiled loop and the same source run as Python give the same bits, every kind."""
    py = kernels.python_functions()
    rng = np.random.default_rng(3)
    for trial in range(30):
        count = int(rng.integers(1, 7))
        loc = rng.normal(0.0, 2.0, (3 * count + 2, 40))
        kinds = rng.integers(0, 6, count)
        index = np.column_stack([kinds, np.arange(count) * 3, np.arange(count) * 3 + 1,
                                 np.arange(count) * 3 + 2]).astype(np.int64)
        params = np.abs(rng.normal(1.0, 0.5, (count, 4)))
        params[:, 2] = np.minimum(params[:, 2], params[:, 0])
        a, b = np.empty(40), np.empty(40)
        impl.chunk_distance(loc, index, params, a)
        py.chunk_distance(loc, index, params, b)
        assert _bits(a) == _bits(b)
        assert np.all(a >= 0.0)


def test_cap_frames_are_bit_identical_three_ways_and_rotations(impl):
    """The cap frames: compiled, as Python, as numpy; each a rotation onto its axis."""
    rng = np.random.default_rng(8)
    axes = rng.normal(0.0, 1.0, (400, 3)) * rng.uniform(0.01, 10.0, (400, 1))
    axes[:40, 1:] *= 1e-3                         # near e_x: the other helper
    got, py = np.empty((400, 3, 3)), np.empty((400, 3, 3))
    assert impl.cap_frames(axes, got) == 0
    assert kernels.python_functions().cap_frames(axes, py) == 0
    with kernels.numpy_path():
        want = selection.frames_from_axes(axes)
    assert _bits(got) == _bits(want) == _bits(py)
    assert _bits(selection.frames_from_axes(axes)) == _bits(got)
    np.testing.assert_allclose(np.einsum('kji,kjl->kil', got, got),
                               np.broadcast_to(np.eye(3), got.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(got), 1.0, atol=1e-12)
    np.testing.assert_allclose(got[:, :, 2], axes / np.linalg.norm(axes, axis=1)[:, None],
                               atol=1e-15)
    for bad in ([0.0, 0.0, 0.0], [np.nan, 1.0, 0.0], [np.inf, 0.0, 0.0]):
        for path in (contextlib.nullcontext(), kernels.numpy_path()):
            with path, pytest.raises(ValueError):
                selection.frame_from_axis(np.array(bad))


def test_scene_distance_is_bit_identical_both_ways(impl):
    """Scene.distance compiled equals the numpy path on the paper scene and the families."""
    rng = np.random.default_rng(11)
    for scene in _family_scenes():
        for count in (1, 50, 240, 2000, 9000):
            pts = _points(scene, rng, count)
            got = scene.distance(pts)
            with kernels.numpy_path():
                want = scene.distance(pts)
            assert _bits(got) == _bits(want)
        seg = scene.segment_distance(pts[:300], pts[300:600], with_upper=True)
        with kernels.numpy_path():
            want = scene.segment_distance(pts[:300], pts[300:600], with_upper=True)
        assert _bits(seg[0]) == _bits(want[0]) and _bits(seg[1]) == _bits(want[1])


def test_broad_phase_scenes_are_bit_identical_both_ways(impl):
    """Scenes of many primitives (the broad phase keeps subsets of groups), inside points too."""
    rng = np.random.default_rng(5)
    makers = [lambda p: Sphere(1.0, p), lambda p: Cuboid((1.0, 2.0, 0.5), p),
              lambda p: Cylinder(0.7, 2.0, p), lambda p: Cone(1.0, 1.5, p),
              lambda p: IncompleteCylinder(1.0, 2.0, 0.4, p)]
    for trial in range(8):
        obs = [makers[int(rng.integers(5))](Pose.from_xyz_rpy(rng.uniform(-15, 15, 3),
                                                              rng.uniform(-3, 3, 3)))
               for _ in range(int(rng.integers(16, 60)))]
        walls = (HalfSpace([0, 0, -9], [0, 0, 1]),) if trial % 2 else ()
        s = Scene(obstacles=tuple(obs), walls=walls, start=[0, 0, 0], straight_length=1.0,
                  goal=[1, 0, 0])
        assert s._ev.bounds is not None
        for width in (0.5, 4.0, 30.0):
            pts = rng.uniform(-15, 15, 3) + rng.uniform(-width, width, (500, 3))
            pts[:20] = [o.pose.translation for o in obs[:20]]       # inside
            got = s.distance(pts)
            with kernels.numpy_path():
                want = s.distance(pts)
            assert _bits(got) == _bits(want)


def _energy_inputs(rng, count):
    """Return distances covering every section of Eq. 7 and its breakpoints, (count,)."""
    breaks = [0.0, kernels.D_MIN, kernels.D_CUBIC, kernels.D_EXP, 1e3, np.inf]
    d = np.concatenate([rng.uniform(0.0, 3.0, count), breaks])
    return np.concatenate([d, np.nextafter(d[-6:-2], 0.0), np.nextafter(d[-6:-2], 9.0)])


def test_fused_field_kernels_equal_their_python_run(impl):
    """field_energy and energies: compiled and as Python give the same bits, every form."""
    py = kernels.python_functions()
    rng = np.random.default_rng(21)
    for trial in range(12):
        count = int(rng.integers(1, 5))
        d_obs = _energy_inputs(rng, 30)
        m = len(d_obs)
        loc = rng.normal(0.0, 2.0, (3 * count + 1, m))
        index = np.column_stack([rng.integers(0, 6, count), np.arange(count) * 3,
                                 np.arange(count) * 3 + 1, np.arange(count) * 3 + 2])
        index = index.astype(np.int64)
        params = np.abs(rng.normal(1.0, 0.5, (count, 4)))
        params[:, 2] = np.minimum(params[:, 2], params[:, 0])
        points = rng.normal(0.0, 1.0, (m, 3))
        targets = points[:1] + rng.normal(0.0, 1.0, (m, 3)) if trial % 2 else \
            rng.normal(0.0, 1.0, (1, 3))
        for squared in (False, True):
            for continuous in (False, True):
                flags = (squared, continuous, field.D_OBS_CAP)
                out = [np.empty(m) for _ in range(6)]
                impl.field_energy(loc, index, params, points, targets, *flags, out[0], out[1])
                py.field_energy(loc, index, params, points, targets, *flags, out[2], out[3])
                impl.energies(points, targets, d_obs, *flags, out[4])
                py.energies(points, targets, d_obs, *flags, out[5])
                assert _bits(out[0]) == _bits(out[2]) and _bits(out[1]) == _bits(out[3])
                assert _bits(out[4]) == _bits(out[5])


def test_potential_element_equals_the_printed_sections(impl):
    """kernels.potential, numpy and compiled, equals Eq. 7 section by section (masks)."""
    rng = np.random.default_rng(4)
    d = _energy_inputs(rng, 5000)
    points = np.zeros((len(d), 3))
    points[:, 0] = d
    for join in potential.JOINS:
        # The truth: each printed section on its own points (the reference's form).
        want = d.copy()
        near = d <= 2.5
        want[near] = -18811.0 * np.exp(-9.0 * d[near]) + d[near]
        low = d <= 0.8
        cubic = ((-276.0 * d[low] + 456.0) * d[low] - 83.0) * d[low] - 96.0
        if join == 'continuous':
            cubic += kernels.JUMP * (d[low] - 0.1) / (0.8 - 0.1)
        want[low] = cubic
        want[d <= 0.1] = -100.0
        assert _bits(potential.distance_potential(d, join)) == _bits(want)
        # Compiled: E of points at d_aim = d (euclidean, target at the origin), d_obs = 1e3.
        got = np.empty(len(d))
        impl.energies(points, np.zeros((1, 3)), np.full(len(d), 1e3), False,
                      join == 'continuous', field.D_OBS_CAP, got)
        assert _bits(got) == _bits(want - potential.distance_potential(np.array([1e3])))


def test_aim_element_keeps_the_einsum_order(impl):
    """d_aim's sum (dx^2 + dz^2) + dy^2 gives the bits of the reference's np.einsum."""
    rng = np.random.default_rng(9)
    points = rng.normal(0.0, 10.0, (20000, 3))
    target = np.array([20.0, 0.3, -0.1])
    delta = points - target
    want = np.einsum('ij,ij->i', delta, delta)
    assert _bits(potential.aim_distance(points, target, 'squared')) == _bits(want)
    assert _bits(potential.aim_distance(points, target, 'euclidean')) == _bits(np.sqrt(want))


def test_fused_field_is_bit_identical_both_ways(impl):
    """energy_at / energy_rows / energy_of compiled (fused) equal the numpy path, every scene."""
    rng = np.random.default_rng(13)
    for scene in _family_scenes():
        for count in (1, 40, 241, 9000):
            pts = _points(scene, rng, count)
            rows = pts[:count - count % 4].reshape(4, -1, 3) if count >= 4 else pts[None]
            row_targets = _points(scene, rng, len(rows))
            for form in potential.FORMS:
                for join in potential.JOINS:
                    runs = []
                    for numpy_path in (False, True):
                        with kernels.numpy_path() if numpy_path else contextlib.nullcontext():
                            a = field.energy_at(scene, pts, scene.goal, form, join)
                            b = field.energy_rows(scene, rows, row_targets, form, join)
                            c = field.energy_of(pts, a[1], pts[::-1], form, join)
                        runs.append([_bits(v) for v in a + b + c])
                    assert runs[0] == runs[1]
    assert load_scene(PAPER).field(np.zeros((2, 3)), np.zeros((1, 3)), True, False, 1e3) \
        is not None
    empty = Scene(obstacles=(), walls=(), start=[0, 0, 0], straight_length=1.0, goal=[1, 0, 0])
    assert empty.field(np.zeros((2, 3)), np.zeros((1, 3)), True, False, 1e3) is None
    energy, d_obs = field.energy_at(empty, np.zeros((2, 3)), np.ones(3), 'squared', 'paper')
    assert np.all(np.isinf(d_obs)) and np.all(np.isfinite(energy))


def test_follow_chain_and_sweep_are_bit_identical_both_ways(impl, paper_problem):
    """The chord step: the chain, the sampled motion and the sweep, compiled and numpy."""
    path = plan(paper_problem).path
    arm = evaluation.arm_model(paper_problem)
    straight = paper_problem.scene.straight_length
    ext = follow._ExtendedPath(path, arm)
    feeds = np.linspace(0.0, ext.total, 700)
    runs = []
    for numpy_path in (False, True):
        with kernels.numpy_path() if numpy_path else contextlib.nullcontext():
            params, joints = ext.chain(feeds)
            motion = follow.compute_motion(path, arm, straight, paper_problem.scene)
            limits = sweep_limits(path, arm, straight, paper_problem.scene)
        runs.append([_bits(params), _bits(joints), _bits(motion.joints), _bits(motion.feeds),
                     _bits(motion.params)]
                    + [_bits(getattr(limits, f.name)) if not isinstance(
                        getattr(limits, f.name), bool) else getattr(limits, f.name)
                       for f in dataclasses.fields(limits)])
    assert runs[0] == runs[1]


def test_segment_distance_is_bit_identical_three_ways(impl):
    """The segments' bounds: compiled, as Python loops and numpy; below the dense minimum."""
    py = kernels.python_functions()
    rng = np.random.default_rng(23)
    for scene in _family_scenes()[:6]:
        a = _points(scene, rng, 40)
        b = a + rng.normal(0.0, 1.5, a.shape)
        b[::7] = a[::7]                     # zero-length segments: one sample each
        lower, upper = scene.segment_distance(a, b, 0.05, with_upper=True)
        with kernels.numpy_path():
            want = scene.segment_distance(a, b, 0.05, with_upper=True)
        assert _bits(lower) + _bits(upper) == _bits(want[0]) + _bits(want[1])
        counts = np.ceil(np.linalg.norm(b - a, axis=1) / 0.05).astype(np.int64) + 1
        delta = np.linalg.norm(b - a, axis=1) / np.maximum(counts - 1, 1)
        runs = []
        for fn in (impl, py):
            pts = np.empty((int(counts.sum()), 3))
            fn.segment_points(a, b, counts, pts)
            low, high = np.empty(len(a)), np.empty(len(a))
            fn.segment_bounds(scene.distance(pts), counts, delta, low, high)
            runs.append(_bits(pts) + _bits(low) + _bits(high))
        assert runs[0] == runs[1] and runs[0].endswith(_bits(lower) + _bits(upper))
        for i in range(len(a)):             # the truth: a lower bound of the dense minimum
            dense = scene.distance(a[i] + np.linspace(0.0, 1.0, 2001)[:, None] * (b[i] - a[i]))
            assert lower[i] <= max(dense.min(), 0.0) + 1e-12 and upper[i] >= dense.min()
            gap = np.linalg.norm(b[i] - a[i]) / 2000
            assert lower[i] >= dense.min() - 0.05 / 2 - gap / 2 - 1e-9


def _sweep_paths():
    """Planned paths of the family scenes, and random polylines with hairpins and kinks."""
    rng = np.random.default_rng(19)
    paths = []
    for scene in _family_scenes()[:8]:
        result = plan(PlanningProblem.from_scene(scene, variant='ES3', time_budget=3600.0,
                                                 fallback=False, complete_stage=False))
        if result.path is not None:
            paths.append(np.asarray(result.path))
    for count in (2, 3, 6, 12):
        steps = rng.normal([1.5, 0.0, 0.0], 1.2, (count, 3))
        paths.append(np.vstack([[0.0, 0.0, 0.0], [7.0, 0.0, 0.0], 7.0 + np.cumsum(steps, 0)]))
    return paths


def test_chord_sweep_rules_are_bit_identical_three_ways(impl):
    """The deflections and preimages of the sweep: compiled, as Python loops and numpy."""
    py = kernels.python_functions()
    arm = follow.ArmModel()
    for path in _sweep_paths():
        ext = follow._ExtendedPath(path, arm)
        chords = sweep._Chords(ext)
        s = np.unique(np.concatenate([np.linspace(0.0, ext.total, 301), ext.cum[1:-1]]))
        inside = (s > 3.0) & (s < ext.total - 1.0)
        first_end = 0.5 * ext.total
        l2 = arm.link_length ** 2
        args = (first_end, chords.marks, ext._cum_ext, ext._skip, ext._verts, ext._segs, l2)
        runs = []
        for fn in (impl.chord_deflections, py.chord_deflections):
            out = np.empty((9, len(s)))
            fn(s, inside, *args, out)
            runs.append(_bits(out))
        with kernels.numpy_path():
            key, at_h, p, s1, p1 = sweep._deflections(chords, s, [(3.0, ext.total - 1.0)],
                                                      first_end)
        # (the open interval of ``inside`` and the closed one of the parts differ only at
        # their ends, which no sample hits)
        runs.append(_bits(np.vstack([key, at_h, p, s1, p1])))
        assert runs[0] == runs[1] == runs[2]
        feeds = np.linspace(0.0, ext.total + 3.0, 41)
        with kernels.numpy_path():
            want = [ext.params_at(f) for f in feeds] + [ext.rail_feed_at_goal()]
        assert [ext.params_at(f) for f in feeds] + [ext.rail_feed_at_goal()] == want
        assert np.array_equal(np.array(want[:-1]), ext.chain(feeds)[0])  # the chain's own
        targets = ext.cum[1:-1]
        found = []
        for fn in (impl.chord_preimages, py.chord_preimages):
            out = np.empty(2 * len(targets) * chords.nseg)
            found.append(_bits(out[:fn(targets, chords.nseg, chords.marks, ext._cum_ext,
                                       ext._skip, ext._verts, ext._segs, l2,
                                       sweep._EVENT_TOL, out)]))
        with kernels.numpy_path():
            pre = chords.preimages(targets)
        assert found[0] == found[1] == _bits(pre)
        # The truth of the preimages: each maps onto a target, and every crossing of a
        # target by n(s) on a fine grid (n is increasing between jumps) has one nearby.
        with kernels.numpy_path():
            image = chords.follow(pre, chords.point(pre)[1])[0]
            grid = np.linspace(0.0, ext.total, 20001)
            n_grid = chords.follow(grid, chords.point(grid)[1])[0]
        assert np.all(np.min(np.abs(image[:, None] - targets[None, :]), axis=1)
                      <= 1e-9 * np.maximum(1.0, np.abs(image)))
        for target in targets:
            cross = np.nonzero((n_grid[:-1] < target) & (n_grid[1:] >= target)
                               & (n_grid[1:] - n_grid[:-1] < 0.1))[0]
            for i in cross:
                assert np.any((pre >= grid[i] - 1e-9) & (pre <= grid[i + 1] + 1e-9)), \
                    (target, grid[i])


def test_clearance_levels_are_bit_identical_three_ways(impl, monkeypatch):
    """The body clearance's branch and bound: compiled, as Python and numpy, every scene."""
    py = kernels.python_functions()
    checked = 0
    for scene in _family_scenes()[:8]:
        problem = PlanningProblem.from_scene(scene, variant='ES3', time_budget=3600.0,
                                             fallback=False, complete_stage=False)
        path = plan(problem).path
        if path is None or len(path) < 2:
            continue
        arm = evaluation.arm_model(problem)
        try:
            motion = follow.compute_motion(path, arm, scene.straight_length, None)
        except ValueError:          # the arm cannot follow this path to its end
            continue
        runs = []
        for run in ('compiled', 'python', 'numpy'):
            with contextlib.ExitStack() as stack:
                if run == 'python':
                    stack.enter_context(monkeypatch.context()).setattr(
                        kernels, 'compiled', lambda: py)
                    stack.enter_context(np.errstate(divide='ignore', invalid='ignore'))
                elif run == 'numpy':
                    stack.enter_context(kernels.numpy_path())
                runs.append([float(v).hex() for v in (
                    sweep_limits(path, arm, scene.straight_length, scene).min_body_clearance,
                    follow.body_clearance(scene, motion.joints),
                    follow.body_clearance(scene, motion.joints, threshold=0.5,
                                          set_distance=False))])
        assert runs[0] == runs[1] == runs[2], scene
        checked += 1
    assert checked >= 3


def test_piece_bound_is_a_lower_bound_on_segments(impl):
    """kernels.piece_bound lies below the distance along segments, above the Lipschitz one."""
    rng = np.random.default_rng(17)
    scene = load_scene(PAPER)
    a = _points(scene, rng, 300)
    b = a + rng.normal(0.0, 0.7, a.shape)
    t = np.linspace(0.0, 1.0, 201)
    true = scene.distance((a[:, None] + t[None, :, None] * (b - a)[:, None]).reshape(-1, 3))
    true = true.reshape(len(a), -1).min(axis=1)
    da, db, length = scene.distance(a), scene.distance(b), np.linalg.norm(b - a, axis=1)
    bound = kernels.piece_bound(da, db, length, True)
    assert np.all(bound <= true + 1e-12)
    assert np.all(bound >= kernels.piece_bound(da, db, length, False))
    assert np.any(bound > kernels.piece_bound(da, db, length, False) + 1e-3)


def _result_bits(result):
    metrics = None if result.metrics is None else [
        float(getattr(result.metrics, key)).hex()
        for key in ('P_long', 'max_psi_deg', 'min_d_obs', 'J')]
    return (result.status.value, result.reason, result.steps, _bits(np.asarray(result.path)),
            metrics)


@pytest.mark.parametrize('variant', ['ES3', 'VS3', 'AUTO'])
def test_plans_are_bit_identical_both_ways(impl, variant):
    """ES3, VS3 and AUTO plan the same paths and metrics compiled and numpy."""
    for scene in _family_scenes()[:7]:
        problem = PlanningProblem.from_scene(scene, variant=variant, time_budget=3600.0,
                                             fallback=False, complete_stage=False)
        got = _result_bits(plan(problem))
        with kernels.numpy_path():
            want = _result_bits(plan(problem))
        assert got == want


def test_plans_compile_nothing_beyond_the_warm_up(impl, paper_scene):
    """Every variant, the motion and the sweep call the one signature loaded ahead."""
    # (Loaded ahead: what the warm-up compiled or loaded from the cache.)
    loaded = {name: len(getattr(impl, name).signatures) for name in kernels._ENTRY}
    assert all(loaded.values()), loaded
    for variant in ('ES1', 'ES3', 'VS1', 'VS3', 'AUTO', 'APF1'):
        result = plan(PlanningProblem.from_scene(paper_scene, variant=variant))
    arm = follow.ArmModel()
    ext = follow._ExtendedPath(result.path, arm)
    frozen = np.array(result.path[1:4])
    frozen.setflags(write=False)
    ext.next_joint(np.zeros(1), frozen[:1])
    selection.frames_from_axes(frozen)
    follow.compute_motion(result.path, arm, paper_scene.straight_length, paper_scene)
    for scene in _family_scenes()[1:6]:
        for variant in ('ES1', 'VS3', 'AUTO'):
            plan(PlanningProblem.from_scene(scene, variant=variant, time_budget=0.3))
    for name in kernels._ENTRY:
        signatures = getattr(impl, name).signatures
        assert len(signatures) == loaded[name] == 1, (name, signatures)


def test_c_array_copies_only_what_the_compiled_signature_does_not_take():
    """A C, aligned, writable float64 array is passed as it is; anything else is copied."""
    good = np.arange(12.0).reshape(4, 3)
    assert kernels.c_array(good) is good
    frozen = good.copy()
    frozen.setflags(write=False)
    unaligned = np.frombuffer(bytearray(8 * 12 + 1), np.float64, 12, 1).reshape(4, 3)
    for other in (frozen, np.asfortranarray(good), good[:, :2], good.astype(np.int64),
                  good.tolist(), unaligned):
        got = kernels.c_array(other)
        assert got is not other and got.dtype == np.float64
        assert got.flags.c_contiguous and got.flags.aligned and got.flags.writeable
        np.testing.assert_array_equal(got, np.asarray(other, np.float64))


def _rule_inputs(rng, rows, count):
    """Return random inputs of the cap search's rules, with ties, NaN and empty rows."""
    energy = rng.choice([0.5, 1.0, 2.0, np.nan], (rows, count), p=[0.3, 0.3, 0.38, 0.02])
    energy[::3] = rng.normal(size=(len(energy[::3]), count))
    d_obs = rng.uniform(0.0, 2.0, (rows, count))
    free = d_obs > 0.6
    free[1::4] = False                         # rows without a free candidate
    points, dirs = rng.normal(size=(rows, count, 3)), rng.normal(size=(rows, count, 3))
    return points, dirs, energy, d_obs, free


def test_cap_search_rules_are_bit_identical_three_ways(impl):
    """The row rules give the same bits compiled, as Python loops and as numpy."""
    py = kernels.python_functions()
    rng = np.random.default_rng(11)

    def same(name, *args):
        outs = [getattr(ns, name)(*args) for ns in (impl, py, kernels)]
        for got in outs[:2]:
            assert len(got) == len(outs[2])
            for a, b in zip(got, outs[2]):
                assert a.dtype == b.dtype and a.shape == b.shape, name
                assert np.asarray(a).tobytes() == np.asarray(b).tobytes(), name
        return outs[2]

    for rows, count in ((1, 7), (5, 3), (9, 40)):
        points, dirs, energy, d_obs, free = _rule_inputs(rng, rows, count)
        origin, axis = rng.normal(size=(rows, 3)), rng.normal(size=(rows, 3))
        length, cos_limit = rng.uniform(0.5, 2.0, rows), rng.uniform(-1.0, 1.0, rows)
        assert impl.cap_points(origin, dirs, length).tobytes() == \
            kernels.cap_points(origin, dirs, length).tobytes()
        any_free, masked, best, *grid, grid_free = same('cap_grid_choice', points, dirs,
                                                        energy, d_obs, free)
        for speculate in (False, True):
            inside, ppoints, request = same('cap_patch', origin, axis, length, dirs,
                                            cos_limit, grid[0], speculate)
        npatch = count
        penergy = np.concatenate([energy, rng.normal(size=(rows, request.shape[1] - count))],
                                 axis=1)
        pd_obs = rng.uniform(0.5, 2.0, (rows, request.shape[1]))
        same('cap_refine', inside, ppoints, dirs, penergy, pd_obs, npatch, 0.6, *grid,
             grid_free)
        flags = rng.random((2, rows)) < 0.5
        same('cap_checked', any_free, flags[0], flags[1], *grid, grid_free, *grid[::-1][::-1])
        same('cap_speculated', inside, ppoints, dirs, penergy, pd_obs, npatch, 0.6, any_free,
             *grid, grid_free)
        # The numpy path against an independent reading of its reductions.
        for r in range(rows):
            row = [k for k in range(count) if free[r, k]] or list(range(count))
            values = [energy[r, k] for k in row]
            nan = [k for k, v in zip(row, values) if v != v]
            want = nan[0] if nan else row[int(np.argmin(values))] if values else 0
            if not nan and all(v == math.inf for v in values):
                want = 0
            assert best[r] == want


def _motion_joints(rng, frames):
    """Return joint sets (F, 9, 3): random arms, and arms with the singular link axes."""
    arms = [np.cumsum(rng.normal(size=(frames, 9, 3)), axis=1)]
    links = rng.normal(size=(frames, 8, 3))
    links[:, 0] = [0.0, 0.0, 1.0]              # link 1 along +Z (frame 0 = I): rho = 0
    arms.append(np.concatenate([np.zeros((frames, 1, 3)), np.cumsum(links, axis=1)], axis=1))
    tiny = np.zeros((frames, 9, 3))
    tiny[:, 1] = [1e-150, 2e-150, 1.0]          # rho < 1e-140: the hypot branch
    tiny[:, 2:] = tiny[:, 1:2] + np.cumsum(rng.normal(size=(frames, 7, 3)), axis=1)
    return arms + [tiny]


def test_motion_rules_are_bit_identical_three_ways(impl, paper_problem):
    """The chain, the frames of Eq. 1, the peak key, the link cosines: all three ways."""
    py = kernels.python_functions()
    rng = np.random.default_rng(5)
    # The helpers' scalar forms against numpy's (ties, NaN last, the underflow branch).
    values = np.array([0.0, 1.0, 1.0, 2.5, 4.0])
    for v in (-1.0, 0.0, 1.0, 1.5, 4.0, 9.0, math.nan):
        assert kernels._scalar_search_left(values, v) == kernels.search_left(values, v)
    for a, b in ((3e-150, 4e-150), (0.6, 0.8), (0.0, 0.0), (1e-160, 1.0)):
        want = kernels.unit_hypot(np.array([a]), np.array([b]))[0]
        assert kernels._scalar_unit_hypot(a, b).hex() == want.hex()
    for arm, joints in enumerate(_motion_joints(rng, 40)):
        runs = []
        for ns in (impl, py):
            u = np.empty((4, 40, 8))
            with np.errstate(divide='ignore', invalid='ignore'):   # rho = 0 (Python run)
                assert ns.motion_frames(joints, u)
            key, lengths, cosines = np.empty(40), np.empty((40, 8)), np.empty((40, 8))
            ns.peak_key(joints, key)
            ns.link_cosines(joints, lengths, cosines)
            runs.append((u.tobytes(), key.tobytes(), lengths.tobytes(), cosines.tobytes()))
        assert runs[0] == runs[1]
        # The singular arms take the branches they are made for: alpha = 0, np.hypot.
        assert (u[3, :, 0] == 0.0).all() if arm == 1 else arm != 2 or (u[3, :, 0] < 1e-140).all()
        with kernels.numpy_path():
            want = invariants._link_cosines(joints)
        assert [lengths.tobytes(), cosines.tobytes()] == [a.tobytes() for a in want]
        want = follow._frame_axes(joints)
        assert u.tobytes() == np.stack([a.T for a in want]).tobytes()
        got = follow._frames(joints)
        with kernels.numpy_path():
            assert [_bits(a) for a in follow._frames(joints)] == [_bits(a) for a in got]
            # np.einsum's sums, to the bit but for the sign of a zero (a key compares only).
            assert np.array_equal(follow._peak_key(joints), key)
    flat = np.zeros((1, 9, 3))
    flat[0, :, 0] = np.arange(9.0)
    flat[0, 4] = flat[0, 3]
    for ns in (impl, py):
        assert not ns.motion_frames(flat, np.empty((4, 1, 8)))
        lengths, cosines = np.empty((2, 1, 8))
        ns.link_cosines(flat, lengths, cosines)
        with kernels.numpy_path():
            want = invariants._link_cosines(flat)
        assert [lengths.tobytes(), cosines.tobytes()] == [a.tobytes() for a in want]
        assert np.isnan(cosines[0, 3:5]).all() and not np.isnan(cosines[0, :3]).any()
    for numpy_path in (False, True):
        with kernels.numpy_path() if numpy_path else contextlib.nullcontext():
            with pytest.raises(ValueError, match='coincide'):
                follow.yaw_pitch(flat)
    # The chain: joint 0 on its rail and beyond the path's straight run, and past the goal.
    ext = follow._ExtendedPath(plan(paper_problem).path, evaluation.arm_model(paper_problem))
    feeds = np.concatenate([np.linspace(0.0, ext.total + 3.0, 300), rng.uniform(0, 30, 50)])
    got = ext.chain(feeds)
    with kernels.numpy_path():
        want = ext.chain(feeds)
    assert [_bits(a) for a in got] == [_bits(a) for a in want]
    nl = ext.arm.arm_length
    s = np.minimum(feeds, nl + ext.straight_run)
    m = ext._start(s)
    off = feeds > nl + ext.straight_run
    m[off] = np.searchsorted(ext.cum[1:-1], s[off], side='right') + 1
    runs = []
    for ns in (impl, py):
        params, joints = np.empty_like(got[0]), np.empty_like(got[1])
        params[:, 0], joints[:, 0] = got[0][:, 0], got[1][:, 0]
        x, y, z = (np.array(joints[:, 0, k]) for k in range(3))
        ns.follow_chain(m.copy(), x, y, z, ext._verts, ext._segs, ext._cum_ext, ext._skip,
                        ext.arm.link_length ** 2, params, joints, np.empty((4, len(feeds))))
        runs.append([_bits(params), _bits(joints)])
    assert runs[0] == runs[1] == [_bits(a) for a in want]


def _run(code, **env):
    full = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''),
                **env)
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          env=full, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return done


_PLAN_CODE = """
import json, sys
import numpy as np
%s
from mpemda_ros import kernels
from mpemda_ros.pipeline import plan
from mpemda_ros.problem import PlanningProblem
from mpemda_ros.scene import load_scene
scene = load_scene('config/paper_scene.yaml')
pts = np.random.default_rng(1).uniform(-5, 25, (300, 3))
d = scene.distance(pts)
result = plan(PlanningProblem.from_scene(scene, variant='ES3'))
kernels.load()      # waits for a loading thread, if any
d2 = scene.distance(pts)
print(json.dumps({'status': kernels.status(), 'd': d.tobytes().hex(), 'd2': d2.tobytes().hex(),
                  'plan': result.status.value,
                  'path': np.asarray(result.path).tobytes().hex()}))
"""


def test_without_numba_the_package_plans_and_says_so_once(paper_scene):
    """Without numba (unimportable): the same distances and path, the numpy path, one log line."""
    block = "sys.modules['numba'] = None   # import numba raises ImportError"
    done = _run(_PLAN_CODE % block, MPEMDA_COMPILED='wait')
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out['status'][0] == 'off' and 'numba' in out['status'][1]
    assert done.stderr.count('compiled kernels unavailable') == 1, done.stderr
    pts = np.random.default_rng(1).uniform(-5, 25, (300, 3))
    result = plan(PlanningProblem.from_scene(paper_scene, variant='ES3'))
    assert out['d'] == out['d2'] == paper_scene.distance(pts).tobytes().hex()
    assert out['plan'] == 'SUCCEEDED'
    assert out['path'] == np.asarray(result.path).tobytes().hex()


def test_disable_jit_runs_the_same_functions_as_python(paper_scene):
    """NUMBA_DISABLE_JIT=1: the compiled functions run as Python, with the same results."""
    code = """
import json
import numpy as np
from mpemda_ros import kernels
from mpemda_ros.scene import load_scene
scene = load_scene('config/paper_scene.yaml')
assert kernels.load() is not None
pts = np.random.default_rng(1).uniform(-5, 25, (60, 3))
print(json.dumps({'status': kernels.status(), 'd': scene.distance(pts).tobytes().hex()}))
"""
    done = _run(code, NUMBA_DISABLE_JIT='1', MPEMDA_COMPILED='wait')
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out['status'][0] == 'python'
    pts = np.random.default_rng(1).uniform(-5, 25, (60, 3))
    with kernels.numpy_path():
        assert out['d'] == paper_scene.distance(pts).tobytes().hex()


@pytest.mark.parametrize('locators, cached', [('IPythonCacheLocator', False),
                                              ('UserProvidedCacheLocator', True)])
def test_a_cache_that_cannot_be_written_leaves_the_compiled_path(paper_scene, tmp_path,
                                                                 locators, cached):
    """
    No writable cache folder next to the source or in the user cache (a read-only install).

    numba's locators are limited to one that finds nothing (IPython's, outside IPython) or
    to NUMBA_CACHE_DIR left unset: the loader then caches in the temp dir, else compiles
    without a cache; the compiled path works either way.
    """
    code = _PLAN_CODE % ''
    env = {'MPEMDA_COMPILED': 'wait', 'NUMBA_CACHE_LOCATOR_CLASSES': locators,
           'TMPDIR': str(tmp_path)}
    env.pop('NUMBA_CACHE_DIR', None)
    done = _run(code, **env)
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out['status'][0] == 'compiled'
    assert ('no cache folder' not in out['status'][1]) == cached
    assert done.stderr.count('no writable numba cache folder') == (0 if cached else 1)
    written = [name for _, _, files in os.walk(tmp_path) for name in files]
    assert bool([n for n in written if n.endswith('.nbi')]) == cached
    pts = np.random.default_rng(1).uniform(-5, 25, (300, 3))
    with kernels.numpy_path():
        assert out['d'] == paper_scene.distance(pts).tobytes().hex()


def test_background_loading_switches_without_changing_results(paper_scene):
    """The default mode plans with numpy until numba is ready, then compiled: same results."""
    done = _run(_PLAN_CODE % '', MPEMDA_COMPILED='auto')
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out['status'][0] == 'compiled'
    pts = np.random.default_rng(1).uniform(-5, 25, (300, 3))
    with kernels.numpy_path():
        want = paper_scene.distance(pts).tobytes().hex()
        path = np.asarray(plan(PlanningProblem.from_scene(paper_scene,
                                                          variant='ES3')).path)
    assert out['d'] == out['d2'] == want
    assert out['path'] == path.tobytes().hex()


def test_background_loading_compiles_in_a_child_and_loads_the_cache():
    """Left alone, the background loading fills the cache in a child, then loads it here."""
    code = """
import json, os, subprocess
from mpemda_ros import kernels
calls, real = [], subprocess.run
def spy(args, **kw):
    calls.append([args[0], kw['env'].get('MPEMDA_COMPILED'),
                  kw['env']['PYTHONPATH'].split(os.pathsep)[0]])
    done = real(args, **kw)
    calls[-1].append(done.returncode)
    return done
subprocess.run = spy
kernels.compiled()                  # starts the background loading
kernels._state['thread'].join(600)  # no load(): the delay runs out
print(json.dumps({'status': kernels.status(), 'calls': calls}))
"""
    done = _run(code, MPEMDA_COMPILED='auto')
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out['status'][0] == 'compiled', out
    assert out['calls'] == [[sys.executable, 'wait', ROOT, 0]]


def test_mode_off_never_loads(paper_scene):
    """MPEMDA_COMPILED=off: numba is not imported, the numpy path serves."""
    code = _PLAN_CODE % '' + "\nassert 'numba' not in sys.modules\n"
    done = _run(code, MPEMDA_COMPILED='off')
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out['status'][0] == 'off' and out['plan'] == 'SUCCEEDED'

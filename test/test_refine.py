"""J-optimal refinement: better than its input, honest, deterministic, cancellable."""

import importlib
import json
import math

from mpemda_ros import cli, follow
from mpemda_ros.evaluation import evaluate_path
from mpemda_ros.pipeline import MPE_MDA, plan, variants
from mpemda_ros.problem import PlanStatus
from mpemda_ros.refine import _single_blas_thread, plot_J_vs_time, refine_path
from mpemda_ros.scene import HalfSpace, Pose, Scene, Sphere
import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

FLAGS = ('psi_ok', 'clearance_ok', 'length_ok', 'platform_ok')


@pytest.fixture(scope='module')
def planned(paper_scene, problem_for):
    """Each MPE-MDA variant at its default n, unrefined (computed once for the module)."""
    return {variant: plan(problem_for(paper_scene, variant=variant))
            for variant in variants(MPE_MDA)}


def independent_metrics(scene, path):
    """P_long, min d_obs, max psi, whole-body clearance, 100 J: recomputed from scratch."""
    path = np.asarray(path, float)
    P_long = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    samples = [a + np.linspace(0.0, 1.0, max(int(np.linalg.norm(b - a) / 0.002), 2))[:, None]
               * (b - a) for a, b in zip(path[:-1], path[1:])]
    min_d = float(np.min(scene.distance(np.vstack(samples))))
    motion = follow.compute_motion(path, follow.ArmModel(), 7.0, scene=scene)
    psi = float(motion.max_psi_deg)
    J100 = 100.0 * (42.5 - psi) * (min_d - 0.6) ** 3 / (P_long - 20.0) ** 3
    return P_long, min_d, psi, float(motion.min_body_clearance), J100


def test_auto_refined_beats_bit_star_on_the_paper_scene(paper_scene, problem_for):
    """AUTO + refinement: J x 100 >= 300 (BIT* + smoothing: 283), all constraints met."""
    # A claim about the quality of the refined path, not its speed: a budget that a loaded
    # machine cannot exhaust, and scipy.optimize imported beforehand, as a process that has
    # refined once has it (the refinement imports it lazily, inside its own 0.5 s limit: as
    # the first test of a run, on a loaded machine, the import alone can spend that limit).
    importlib.import_module('scipy.optimize')
    result = plan(problem_for(paper_scene, variant='AUTO', refine=True, time_budget=600.0))
    assert result.status is PlanStatus.SUCCEEDED
    assert result.info['refined'], result.info['refine_reason']
    assert result.info['J_after'] == pytest.approx(result.metrics.J100)
    assert result.info['J_after'] >= 300.0 > result.info['J_before']
    assert 0.0 < result.info['refine_ms'] <= result.planning_ms
    P_long, min_d, psi, body, J100 = independent_metrics(paper_scene, result.path)
    assert 20.0 < P_long < 23.0
    assert min_d > 0.6
    assert psi < 42.5
    assert body > 0.6
    assert J100 >= 300.0
    # The evaluation's min d_obs is a lower bound within 0.01: J agrees to that precision.
    assert result.metrics.J100 == pytest.approx(J100, rel=0.05)
    assert np.array_equal(result.path[:2], [[0.0, 0.0, 0.0], [7.0, 0.0, 0.0]])
    assert np.array_equal(result.path[-1], paper_scene.goal)


@pytest.mark.parametrize('variant', variants(MPE_MDA))
def test_never_worse_and_keeps_every_constraint(paper_scene, planned, variant, problem_for):
    problem = problem_for(paper_scene, variant=variant)
    result = planned[variant]
    before = evaluate_path(problem, result.path, body=True)
    refined = refine_path(problem, result.path, before=before)
    after = evaluate_path(problem, refined.path, body=True)   # the same honest evaluation
    assert after.J >= before.J
    assert after.J == pytest.approx(refined.metrics.J)
    for flag in FLAGS:
        assert getattr(after, flag) or not getattr(before, flag), flag
    if before.feasible:
        assert after.min_body_clearance > 0.6 or \
            after.min_body_clearance >= before.min_body_clearance
    if not refined.improved:
        assert np.array_equal(refined.path, result.path)


def test_es3_refinement_is_large_and_deterministic(paper_scene, planned, problem_for):
    problem = problem_for(paper_scene)
    path = planned['ES3'].path
    runs = [refine_path(problem, path, time_limit_ms=math.inf) for _ in range(2)]
    assert runs[0].improved and runs[0].metrics.J100 >= 300.0
    assert np.array_equal(runs[0].path, runs[1].path)
    assert runs[0].metrics == runs[1].metrics
    assert runs[0].iterations == runs[1].iterations


def test_a_bad_feasible_path_is_improved(paper_scene, problem_for):
    """A feasible detour far above the obstacles (many sharp-ish corners)."""
    problem = problem_for(paper_scene)
    path = np.array([[0, 0, 0], [7, 0, 0], [8.5, 0.2, 0.6], [10, 0.2, 1.5], [12, 0.4, 1.9],
                     [14, 0.5, 1.9], [16, 0.3, 1.7], [18, 0.1, 1.0], [20, 0, 0]], float)
    before = evaluate_path(problem, path, body=True)
    refined = refine_path(problem, path, before=before)
    after = refined.metrics
    assert refined.metrics_before == before
    if before.feasible:
        assert after.feasible and after.J >= before.J
    else:
        assert not refined.improved
        assert np.array_equal(refined.path, path)


@pytest.mark.parametrize('bad', [
    None, np.zeros((0, 3)), np.zeros((1, 3)), np.zeros((4, 2)),
    np.array([[0, 0, 0], [7, 0, 0], [np.nan, 0, 0], [20, 0, 0]]),
    np.array([[0, 0, 0], [7, 0, 0], [13, -2, -1], [20, 0, 0]]),   # through Obs1's region
    np.array([[0, 0, 0], [7, 0, 0], [12, 0, 0]]),                 # does not reach the goal
    np.array([[0, 0, 0], [20, 0, 0]]),                            # straight: P_long = 20
])
def test_never_raises_and_keeps_infeasible_inputs(paper_scene, bad, problem_for):
    problem = problem_for(paper_scene)
    refined = refine_path(problem, bad)
    assert not refined.improved
    assert refined.reason.startswith('not refined')
    if bad is not None:
        assert refined.path is not None and np.array_equal(
            np.asarray(refined.path), np.asarray(bad, float), equal_nan=True)


def test_an_infeasible_plan_stays_reported_honestly(paper_scene, problem_for):
    plain = plan(problem_for(paper_scene, variant='APF1', fallback=False))
    refined = plan(problem_for(paper_scene, variant='APF1', refine=True, fallback=False))
    assert plain.status is not PlanStatus.SUCCEEDED
    assert refined.status is plain.status
    assert refined.reason == plain.reason
    for key, value in plain.metrics.as_dict().items():    # NaN-aware: nan == nan here
        assert refined.metrics.as_dict()[key] == pytest.approx(value, nan_ok=True), key
    assert np.array_equal(refined.path, plain.path)
    assert refined.info['refined'] is False
    assert refined.info['J_before'] == refined.info['J_after'] == plain.metrics.J100


def test_cancel_returns_the_input(paper_scene, planned, problem_for):
    problem = problem_for(paper_scene)
    path = planned['ES3'].path
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 5
    for callback in (lambda: True, cancel):
        refined = refine_path(problem, path, cancel=callback)
        assert not refined.improved
        assert 'cancel' in refined.reason
        assert np.array_equal(refined.path, path)
    assert len(calls) == 6


def test_time_and_iteration_caps_are_honoured(paper_scene, planned, problem_for):
    problem = problem_for(paper_scene)
    path = planned['ES3'].path
    before = evaluate_path(problem, path, body=True)
    for kwargs in ({'time_limit_ms': 0.0}, {'max_iter': 1}):
        refined = refine_path(problem, path, before=before, **kwargs)
        assert refined.iterations <= 1
        assert refined.metrics.J >= before.J
        assert refined.metrics.feasible


def test_plan_without_refine_has_no_refine_info(paper_scene, planned):
    assert 'J_after' not in planned['ES3'].info


def test_cli_refine_json(capsys):
    code = cli.main(['--refine', '--json'])
    data = json.loads(capsys.readouterr().out)
    assert code == 0
    assert data['status'] == 'SUCCEEDED'
    metrics = data['metrics']
    assert metrics['feasible'] and metrics['J100'] >= 300.0
    assert metrics['min_body_clearance'] > 0.6
    assert data['path'][-1] == [20.0, 0.0, 0.0]


def test_plot_J_vs_time(tmp_path):
    pytest.importorskip('matplotlib')
    out = plot_J_vs_time([('BIT* 1 s', 1000.0, 283.0), ('ES3', 30.0, 28.7),
                          ('AUTO + refine', 95.0, 845.0), ('APF1', 40.0, 0.0)],
                         str(tmp_path / 'J_vs_time.png'))
    with open(out, 'rb') as image:
        assert image.read(8) == b'\x89PNG\r\n\x1a\n'


def test_other_scenes(problem_for):
    """One sphere and a floor: a refinement beyond the paper's scene; no obstacle: J = inf."""
    one = Scene(obstacles=(Sphere(radius=1.0, pose=Pose.from_xyz_rpy([13, 0.3, 0], [0, 0, 0]),
                                  name='ball'),),
                walls=(HalfSpace(point=np.array([0, 0, -3.0]), normal=np.array([0, 0, 1.0]),
                                 name='floor'),),
                start=np.zeros(3), straight_length=7.0, goal=np.array([20.0, 0, 0]))
    path = np.array([[0, 0, 0], [7, 0, 0], [10, 0, 1.2], [13, 0, 1.9], [16, 0, 1.2],
                     [20, 0, 0]], float)
    problem = problem_for(one)
    before = evaluate_path(problem, path, body=True)
    assert before.feasible
    refined = refine_path(problem, path, before=before)
    assert refined.improved and refined.metrics.feasible
    assert refined.metrics.J > 2.0 * before.J
    assert refined.metrics.min_body_clearance > 0.6
    empty = one.replace(obstacles=(), walls=())
    kept = refine_path(problem_for(empty), path)
    assert not kept.improved and np.array_equal(kept.path, path)


def test_single_blas_thread_limits_and_restores_even_when_overlapping():
    """
    Inside every guard BLAS has one thread; the last guard to end restores the original.

    Independent truth: threadpoolctl's own report of the loaded BLAS libraries. Two guards
    that overlap (as two refinements in two threads do) must not leave the limit at 1.
    """
    def blas_threads():
        return [lib['num_threads'] for lib in threadpool_info() if lib['user_api'] == 'blas']

    if not blas_threads():
        pytest.skip('no BLAS library that threadpoolctl controls')
    with threadpool_limits(2, user_api='blas'):    # a known original, whatever the machine
        original = blas_threads()
        first, second = _single_blas_thread(), _single_blas_thread()
        first.__enter__()
        assert set(blas_threads()) == {1}
        second.__enter__()
        first.__exit__(None, None, None)
        assert set(blas_threads()) == {1}       # the second refinement still runs
        second.__exit__(None, None, None)
        assert blas_threads() == original

"""
The node's inputs, pipeline and worker without DDS: no rclpy context, no node.

An :class:`Output` that records what the pipeline hands over stands in for the node's
publishers and logger; the results are checked against the planning core called directly
(the same problem), the cable model, the motion's own timing and the preemption rule.
"""

import dataclasses
import itertools
import time

from mpemda_ros import cables, follow, invariants, pipeline, resources
from mpemda_ros import scene as scene_mod
from mpemda_ros.node import core, parameters, planning, worker as worker_mod
from mpemda_ros.node.inputs import IDLE, InputStore
from mpemda_ros.problem import PlanningProblem, PlanResult, PlanStatus
from node_output import Recorder
import numpy as np
import pytest


def paper_scene():
    return scene_mod.load_scene(resources.default_scene_path())


def make(settings=None):
    """Return (store, recorder, pipeline) with the default parameters and a fake clock."""
    settings = dict(parameters.DEFAULTS, **(settings or {}))
    clock = itertools.count(1_000_000_000, 1_000)
    store = InputStore(settings, paper_scene(), lambda: next(clock))
    output = Recorder(store)
    return store, output, planning.Pipeline(store, output)


def take(store):
    """Return the pending request (kinds, snapshot); the worker's side of the store."""
    work = store.next_request(0.0)
    assert work not in (None, IDLE)
    return work


def run(store, pipeline, kind='startup'):
    store.request(kind)
    kinds, snap = take(store)
    pipeline.handle(kinds, snap)
    store.finish()
    return snap


def sphere(xyz, radius, name='blocker'):
    return scene_mod.Sphere(radius=radius, pose=scene_mod.Pose.from_xyz_rpy(xyz, [0, 0, 0]),
                            name=name)


def point_at_x(path, x):
    k = int(np.searchsorted(path[:, 0], x))
    a, b = path[k - 1], path[k]
    return a + (b - a) * (x - a[0]) / (b[0] - a[0])


@pytest.fixture(scope='module')
def planned():
    """Return (store, recorder, snapshot) after the startup plan of the default settings."""
    store, output, pipeline = make()
    snap = run(store, pipeline)
    return store, output, snap


def test_startup_plan_is_the_core_plan_of_the_same_problem(planned):
    store, output, snap = planned
    kinds = [c[0] for c in output.calls]
    # The path first, then the trajectory and markers, the summary, then the status.
    assert kinds == ['path', 'plan', 'log', 'status']
    _, path, frame_id, stamp = output.calls[0]
    problem = PlanningProblem.from_scene(paper_scene(), parameters.planner_config(
        parameters.DEFAULTS))
    expected = pipeline.plan(problem)
    assert expected.status is PlanStatus.SUCCEEDED
    assert np.array_equal(path, expected.path)
    assert frame_id == 'world' and stamp == snap.input_stamp_ns
    assert output.calls[2][1] == 'info'
    assert output.calls[2][2].startswith('plan SUCCEEDED: variant ES3, n 1.5, P_long ')
    level, message, values = output.calls[3][1:]
    assert (level, message) == ('OK', 'SUCCEEDED')
    assert values['status'] == 'SUCCEEDED' and values['plan_published'] is True
    assert values['plan_input_seq'] == snap.version == store.version
    assert values['J100'] == pytest.approx(expected.metrics.J100)
    stages = [item.rpartition(' ')[0] for item in values['stages_ms'].split(', ')]
    assert stages == ['wake', 'prepare', 'plan', 'motion', 'invariants', 'path',
                      'after_path']


def test_published_plan_payloads(planned):
    """Timing, cables and body clearance of the plan agree with their own models."""
    store, output, _ = planned
    plan = output.of('plan')[0][1]
    assert store.plan is plan
    motion = follow.compute_motion(plan.result.path, follow.ArmModel(), 7.0,
                                   feed_step=planning.FEED_STEP)
    assert np.array_equal(motion.positions, plan.motion.positions)
    assert np.allclose(plan.times * parameters.DEFAULTS['feed_speed'], plan.motion.feeds)
    assert np.array_equal(plan.displacements, np.asarray(cables.slider_displacements(
        motion.alpha, motion.theta, cables.CableModel())))
    assert plan.displacements.shape == (len(plan.times), 8, 3)
    # The arm's clearance kept for the validity check is a lower bound: no point of a link
    # in any frame (21 per link) is nearer to an obstacle.
    joints = np.asarray(motion.joints)
    t = np.linspace(0.0, 1.0, 21)[None, None, :, None]
    points = joints[:, :-1, None, :] + t * (joints[:, 1:] - joints[:, :-1])[:, :, None, :]
    sampled = float(paper_scene().distance(points.reshape(-1, 3)).min())
    assert 0.0 < plan.body_clearance <= sampled + 1e-9
    assert invariants.check_plan(plan.problem, plan.result, plan.motion) == []


def test_setpoint_index_is_the_last_frame_started():
    times = np.array([0.0, 0.5, 0.5, 1.0, 2.0])
    for elapsed in np.linspace(-1.0, 3.0, 81):
        started = [k for k, t in enumerate(times) if t <= elapsed]
        assert planning.setpoint_index(times, elapsed) == (started[-1] if started else 0)


def test_obstacles_off_the_path_keep_the_plan_on_it_replan():
    store, output, pipeline = make()
    run(store, pipeline)
    plan = store.plan
    del output.calls[:]
    store.set_markers({('t', 1): sphere((3.0, 3.0, 3.0), 0.5)}, 0)
    pipeline.handle(*take(store))
    store.finish()
    assert [c[0] for c in output.calls] == ['status']
    assert output.calls[0][2] == 'SUCCEEDED: plan still valid for the new obstacles'
    assert store.plan is plan
    # On the path: replanned, the reason logged once the new path is out.
    del output.calls[:]
    store.set_markers({('t', 1): sphere(point_at_x(plan.result.path, 16.0), 0.3)}, 0)
    pipeline.handle(*take(store))
    store.finish()
    kinds = [c[0] for c in output.calls]
    assert kinds[0] == 'path'
    assert output.calls[1][:2] == ('log', 'info')
    assert output.calls[1][2].startswith('replanning: new obstacles: path clearance')
    assert store.plan is not plan


def test_goal_inside_an_obstacle_is_rejected_and_forgotten():
    store, output, pipeline = make()
    run(store, pipeline)
    del output.calls[:]
    store.set_goal(np.array([10.0, -2.0, -1.0]), None, 0)  # the centre of Obs1
    pipeline.handle(*take(store))
    store.finish()
    assert [c[:2] for c in output.calls] == [('log', 'warning'), ('status', 'ERROR')]
    assert 'inside an obstacle' in output.calls[0][2]
    assert output.calls[1][3]['input_warning'] in output.calls[0][2]
    goal, direction = store.goal
    assert np.allclose(goal, [20.0, 0.0, 0.0]) and direction is None


def test_preemption_rule():
    """Goals preempt any plan; obstacles only a plan not started for obstacles."""
    store, _, _ = make()
    store.request('startup')
    kinds, snap = take(store)
    assert not store.stale(snap.preempt)
    store.set_markers({}, 0)
    assert store.stale(snap.preempt), 'a startup plan answers no obstacle change'
    store.finish()
    kinds, snap = take(store)
    assert kinds == {'obstacles'}
    for _ in range(3):
        store.set_markers({}, 0)
    assert not store.stale(snap.preempt), 'an obstacle plan runs on through obstacles'
    assert store.changed_since(snap.version)
    store.set_goal(np.array([19.0, 0.0, 0.0]), None, 123)
    assert store.stale(snap.preempt)
    store.finish()
    kinds, snap = take(store)
    assert kinds == {'obstacles', 'goal'} and snap.input_stamp_ns == 123
    assert store.cancel() and store.stale(snap.preempt)
    store.finish()
    assert not store.cancel(), 'nothing runs'


def test_newer_goal_drops_the_running_plan(monkeypatch):
    store, output, pipeline = make()
    real = core.plan

    def newer_goal_meanwhile(problem, cancel):
        assert not cancel()
        store.set_goal(np.array([19.0, 0.5, 0.0]), None, 0)
        assert cancel(), 'the running plan is stale at once'
        return real(problem, cancel)
    monkeypatch.setattr(core, 'plan', newer_goal_meanwhile)
    run(store, pipeline)
    assert output.calls == [] and store.plan is None
    kinds, snap = take(store)   # requeued: planned again with the newest goal
    assert kinds == {'startup', 'goal'} and np.allclose(snap.goal, [19.0, 0.5, 0.0])


def test_obstacles_that_arrive_while_planning_are_checked(monkeypatch):
    store, output, pipeline = make()
    run(store, pipeline)
    old = store.plan
    del output.calls[:]
    real = core.plan
    blocker = {}

    def obstacle_meanwhile(problem, cancel):
        result = real(problem, cancel)
        blocker['at'] = point_at_x(result.path, 12.0)
        store.set_markers({('t', 2): sphere(blocker['at'], 0.3)}, 0)
        assert not cancel(), 'a plan for obstacles is not preempted by obstacles'
        return result
    monkeypatch.setattr(core, 'plan', obstacle_meanwhile)
    store.set_markers({('t', 1): sphere(point_at_x(old.result.path, 16.0), 0.3)}, 0)
    pipeline.handle(*take(store))
    store.finish()
    assert output.of('path') == [] and store.plan is old
    assert output.calls[-1][:2] == ('log', 'info')
    assert output.calls[-1][2].startswith('replanning: the plan violates obstacles that '
                                          'arrived while planning')
    kinds, snap = take(store)
    assert 'obstacles' in kinds and len(snap.markers) == 1


def test_cancel_and_failure_keep_the_last_plan(monkeypatch):
    store, output, pipeline = make()
    run(store, pipeline)
    plan = store.plan
    del output.calls[:]

    def cancelled(problem, cancel):
        store.cancel()
        assert cancel()
        return PlanResult(status=PlanStatus.CANCELLED, reason='cancelled')
    monkeypatch.setattr(core, 'plan', cancelled)
    run(store, pipeline, 'replan')
    assert [c[:3] for c in output.calls] == [
        ('log', 'warning', 'plan cancelled; the last plan stays published'),
        ('status', 'WARN', 'CANCELLED: cancelled by ~/cancel')]
    del output.calls[:]
    monkeypatch.setattr(core, 'plan', lambda problem, cancel: PlanResult(
        status=PlanStatus.NO_PATH, reason='no candidate left'))
    store.set_goal(np.array([19.0, 0.5, 0.5]), None, 0)
    pipeline.handle(*take(store))
    store.finish()
    assert output.calls[-1][1:3] == ('ERROR', 'NO_PATH: no candidate left')
    assert output.calls[-1][3]['plan_published'] is True
    assert store.plan is plan
    goal, _ = store.goal
    assert np.allclose(goal, [20.0, 0.0, 0.0]), 'a goal that failed is forgotten'
    assert not pipeline.last_attempt_ok


def test_a_result_breaking_its_claims_is_not_published(monkeypatch):
    store, output, pipeline = make()
    real = core.plan

    def falsified(problem, cancel):
        result = real(problem, cancel)
        path = result.path.copy()
        path[int(np.searchsorted(path[:, 0], 10.0))] = [10.0, -2.0, -1.0]  # Obs1's centre
        return dataclasses.replace(result, path=path)
    monkeypatch.setattr(core, 'plan', falsified)
    run(store, pipeline)
    assert output.of('path') == [] and store.plan is None
    level, message, values = output.calls[-1][1:]
    assert level == 'ERROR' and message.startswith('INVARIANT_VIOLATED: ')
    assert 'claimed min d_obs' in message and values['plan_published'] is False


def test_diagnostic_values_of_a_refined_result_and_the_timing(planned):
    _, output, _ = planned
    plan = output.of('plan')[0][1]
    refined = dataclasses.replace(plan.result, info={'J_before': 25.0, 'J_after': 28.0,
                                                     'refine_ms': 3.0})
    values = planning.diagnostic_values(refined, plan, True, 'scene gone', 'bad marker',
                                        {'wake': 0.1, 'input_to_path': 2.0, 'plan': 1.5})
    assert values['J100_before_refine'] == 25.0 and values['J100_after_refine'] == 28.0
    assert values['refine_ms'] == 3.0 and values['refine_reason'] == ''
    assert values['cloud_stale'] is True and values['scene_warning'] == 'scene gone'
    assert values['input_warning'] == 'bad marker'
    assert values['input_to_path_ms'] == 2.0 and values['stages_ms'] == 'wake 0.10, plan 1.50'
    empty = planning.diagnostic_values(None, None, False)
    assert empty['status'] == '' and empty['plan_published'] is False
    assert 'scene_warning' not in empty and 'stages_ms' not in empty


def test_worker_survives_an_exception_and_collects_garbage_when_idle(monkeypatch):
    store, output, pipeline = make()
    calls = []
    real = core.plan

    def raises_once(problem, cancel):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError('injected planner fault')
        return real(problem, cancel)
    monkeypatch.setattr(core, 'plan', raises_once)
    imported = []
    monkeypatch.setattr(worker_mod.importlib, 'import_module',
                        lambda name: imported.append((name, worker.gc_due)))
    worker = worker_mod.Worker(store, pipeline, name='test_worker')
    worker.start()
    try:
        store.request('startup')
        deadline = time.monotonic() + 30.0
        while not output.of('status') and time.monotonic() < deadline:
            time.sleep(0.01)
        assert output.of('status')[0][1:3] == (
            'ERROR', 'internal error: %r' % (RuntimeError('injected planner fault'),))
        assert worker.alive()
        store.request('replan')
        while len(output.of('status')) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert output.of('path'), 'the worker planned the next request'
        # Idle after the plan: a full collection; then none while nothing happens.
        while worker.gc_due and time.monotonic() < deadline:
            time.sleep(0.01)
        assert worker.full_collections >= 1 and not worker.gc_due
        collections = worker.full_collections
        time.sleep(3 * worker_mod.IDLE_GC_AFTER)
        assert worker.full_collections == collections
        # Idle after a plan, the lazily imported modules were imported once, after the
        # collection: the cloud's KD-tree module, not the refinement's (refine is off).
        assert imported == [('scipy.spatial', False)]
        assert worker.preloaded == {'scipy.spatial'}
    finally:
        worker.stop(5.0)
    assert not worker.alive()

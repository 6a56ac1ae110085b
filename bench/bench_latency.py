"""
End-to-end replanning latency over DDS, with the planner node in its own process.

Run: ``python bench/bench_latency.py [--quick] [--updates N] [--planner EXE] [--json PATH]``
(needs the venv's ``.venv/bin/planner``: ``bash scripts/bootstrap.sh``; ``--planner`` runs
another tree's installed node instead, e.g. a base commit's, and ``--json`` writes the
results elsewhere than ``bench/results/latency.json``). Uses ROS_DOMAIN_ID (150-199 from
the pid when unset) and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.

The node runs as ``planner --ros-args -p variant:=ES3 -p stream_setpoints:=false -p
execution.auto_start:=false`` (the default replan policy ``on_invalid``): the arm at rest,
so that every update is planned from the start as ``plan()`` is (the moving arm:
bench_motion.py). A client node in this process

1. publishes ``goal_pose`` alternating between two goals and measures the time from the
   publish call to the arrival of the new ``planned_path``;
2. publishes ``obstacles`` (a MarkerArray with one SPHERE, same (ns, id) each time, so it
   replaces the previous one) alternating between two spheres A and B chosen so that A
   invalidates the plan made for B and B the plan made for A (found in-process before the
   run): every update makes the node check the current plan, find it invalid, replan and
   publish. The new path is matched by content (it differs from the previous one and keeps
   the clearance of the current obstacle set).

Every input is stamped with the client's clock at publish; the node stamps the new path
with the stamp of the input it answers, so the path is matched by its stamp (by content
when a node does not echo stamps). ``plan()`` is the node's own planning_ms from
``/diagnostics``; the rest is DDS, callbacks, the worker, the validity check, the motion
and the invariant check. The node's /diagnostics also split its part (``input_to_path_ms``
from accepting the input to the published path, and ``stages_ms``), over all updates and
per obstacle set (one set may need the fallback, a long plan, the other not); an
in-process table repeats the same calls. The next update is sent only after the
/diagnostics of this plan (matched by ``plan_input_stamp_ns``), i.e. once the node is idle
again. Writes ``bench/results/latency.json``.
"""

import contextlib
import gc
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import time  # noqa: E402

import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)
import numpy as np  # noqa: E402

VARIANT = 'ES3'
CLEARANCE = 0.6
SPHERE_RADIUS = 0.15
GOAL_P95_MS = 30.0
#: Goals tried for the goal_pose test (the first two that ES3 plans feasibly are used).
GOALS = ((20.0, 0.0, 0.0), (19.5, 0.5, 0.5), (19.5, -0.5, 0.5), (20.0, 0.5, 0.0),
         (19.0, 0.0, 0.5), (20.0, 0.0, 0.5))


def _with_sphere(scene, center):
    from mpemda_ros.scene import Pose, Sphere
    sphere = Sphere(radius=SPHERE_RADIUS, pose=Pose.from_xyz_rpy(center, [0.0, 0.0, 0.0]),
                    name='bench')
    return scene.replace(obstacles=tuple(scene.obstacles) + (sphere,))


def _near_path(path, rng, count):
    """Return ``count`` random points 0.45-0.7 m from the planned part of ``path``."""
    q = path[path[:, 0] >= 7.0 - 1e-9]
    out = []
    for _ in range(count):
        i = rng.integers(0, len(q) - 1)
        p = q[i] + rng.uniform() * (q[i + 1] - q[i])
        d = rng.normal(size=3)
        out.append(p + d / np.linalg.norm(d) * rng.uniform(0.45, 0.7))
    return out


def obstacle_pair(scene, seed: int = 0):
    """
    Return sphere centres (A, B): A invalidates B's plan and B invalidates A's plan.

    Both plans (paper scene plus one sphere of radius SPHERE_RADIUS, ES3 n = 1.5) succeed.
    """
    from mpemda_ros.evaluation import path_min_distance
    from mpemda_ros.pipeline import plan
    cfg = {'variant': VARIANT, 'n': 1.5}
    rng = np.random.default_rng(seed)
    p0 = plan(common.problem_for(scene, **cfg)).path
    for _attempt in range(5):
        for ca in _near_path(p0, rng, 40):
            sa = _with_sphere(scene, ca)
            if path_min_distance(sa, p0) >= CLEARANCE:
                continue
            ra = plan(common.problem_for(sa, **cfg))
            if not ra.succeeded:
                continue
            for cb in _near_path(ra.path, rng, 15):
                sb = _with_sphere(scene, cb)
                if path_min_distance(sb, ra.path) >= CLEARANCE:
                    continue
                rb = plan(common.problem_for(sb, **cfg))
                if rb.succeeded and path_min_distance(sa, rb.path) < CLEARANCE:
                    return np.asarray(ca), np.asarray(cb), ra, rb
    raise RuntimeError('no pair of mutually invalidating spheres found')


def goal_pair(scene):
    """Return two goals that ES3 plans feasibly to (with different paths)."""
    from mpemda_ros.pipeline import plan
    found = []
    for goal in GOALS:
        problem = common.problem_for(scene.replace(goal=np.asarray(goal, float)),
                                     variant=VARIANT, n=1.5)
        if plan(problem).succeeded:
            found.append(np.asarray(goal, float))
        if len(found) == 2:
            return found
    raise RuntimeError('fewer than two feasible goals in %s' % (GOALS,))


def goal_msg(goal):
    """Return a PoseStamped goal in the planning frame."""
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in goal)
    msg.pose.orientation.w = 1.0
    return msg


@contextlib.contextmanager
def no_full_collections():
    """
    Keep this (client) process from full garbage collections meanwhile.

    Measured: a few 20-45 ms full collections of the client per 200 updates, which were
    timed as the node's latency. The node does the same (docs/interface.md, Timers).
    """
    from mpemda_ros.node.worker import GC_NO_AUTOMATIC_FULL
    thresholds = gc.get_threshold()
    gc.collect()
    gc.set_threshold(thresholds[0], thresholds[1], GC_NO_AUTOMATIC_FULL)
    try:
        yield
    finally:
        gc.set_threshold(*thresholds)


def measure(client, messages, publish, accept, count: int, warmup: int = 3,
            timeout: float = 10.0) -> dict:
    """
    Publish ``messages`` alternately and time each until the matching new path arrives.

    ``accept(index, path)`` says whether a received path answers update ``index``.
    """
    total, rest_ms, plan_ms, missed, by_stamp = [], [], [], 0, 0
    node_ms, outside_ms, stages = [], [], {}
    # (latency, plan()) of each message: one obstacle set may need the fallback (a plan of
    # 100-200 ms) and the other not (5-20 ms), so medians over both would mix two modes.
    pairs = [[] for _ in messages]
    # The node's split of each message's updates: (input_to_path, {stage: ms}) per update.
    splits = [[] for _ in messages]
    legs = {'in': [], 'out': [], 'client': []}
    for k in range(warmup + count):
        msg = messages[k % len(messages)]
        with client.cond:
            seen = len(client.paths)
            seen_diag = len(client.diagnostics)
        time.sleep(0.02)  # let the node go idle (diagnostics, post-processing)
        wall0 = time.time()
        stamp0 = _set_stamp(msg, wall0)
        t0 = time.perf_counter()
        publish(msg)

        def matches(p):
            # The node stamps the path with the stamp of the input it answers (when it
            # echoes stamps); else match by content.
            return abs(p[3] - stamp0) < 1e-6 or accept(k, p[2])
        if not client.wait_for(lambda: any(matches(p) for p in client.paths[seen:]), timeout):
            missed += k >= warmup
            continue
        with client.cond:
            hit = next(p for p in client.paths[seen:] if matches(p))
        t_recv = hit[0]
        # The diagnostics of this plan follow the path from the same worker thread: the
        # status whose published plan answers this input (plan_input_stamp_ns); the 1 Hz
        # repeat of the previous status must not count, else the next update would be
        # sent while the node still post-processes this plan.
        header = msg.markers[0].header if hasattr(msg, 'markers') else msg.header
        stamp_ns = str(header.stamp.sec * 1000000000 + header.stamp.nanosec)

        def ours(d):
            return d[2].startswith('SUCCEEDED') and d[1].get('planning_ms') and \
                d[1].get('plan_input_stamp_ns') == stamp_ns
        client.wait_for(lambda: any(ours(d) for d in client.diagnostics[seen_diag:]), 1.0)
        with client.cond:
            diag = [d for d in client.diagnostics[seen_diag:] if ours(d)]
        if k < warmup:
            continue
        by_stamp += abs(hit[3] - stamp0) < 1e-6
        total.append((t_recv - t0) * 1e3)
        with client.cond:
            info = client.path_infos.get(int(stamp_ns))
        if diag:
            plan_ms.append(float(diag[0][1]['planning_ms']))
            rest_ms.append(total[-1] - plan_ms[-1])
            pairs[k % len(messages)].append((total[-1], plan_ms[-1]))
            if diag[0][1].get('input_to_path_ms'):
                # The node's own time from accepting the input (its callback) to the
                # published path; the rest is DDS both ways, the executors and this client.
                node_ms.append(float(diag[0][1]['input_to_path_ms']))
                outside_ms.append(total[-1] - node_ms[-1])
                split = {}
                for item in diag[0][1].get('stages_ms', '').split(', '):
                    name, _, value = item.rpartition(' ')
                    if name:
                        stages.setdefault(name, []).append(float(value))
                        split[name] = float(value)
                splits[k % len(messages)].append((node_ms[-1], split))
                if info is not None:
                    # The path's DDS sample times (system clock, as the input's stamp):
                    # written by the node, received by this client's DDS layer.
                    source_ns, received_ns = info
                    # input_to_path ends when publish() returns, a little after the
                    # sample's source time: 'in' is a lower bound.
                    legs['in'].append((source_ns - int(stamp_ns)) * 1e-6 - node_ms[-1])
                    legs['out'].append((received_ns - source_ns) * 1e-6)
                    legs['client'].append(hit[1] * 1e3 - received_ns * 1e-6)
    return {'count': count, 'missed': missed, 'latency_ms': common.stats(total),
            'rest_ms': common.stats(rest_ms), 'plan_ms': common.stats(plan_ms),
            'node_input_to_path_ms': common.stats(node_ms),
            'outside_node_ms': common.stats(outside_ms),
            'outside_split_ms': {k: common.stats(v) for k, v in legs.items()},
            'node_stages_ms': {k: common.stats(v) for k, v in stages.items()},
            'matched_by_stamp': by_stamp, 'samples_ms': total,
            'per_message': [{'latency_ms': common.stats([a for a, _ in pair]),
                             'plan_ms': common.stats([b for _, b in pair]),
                             'node_input_to_path_ms': common.stats([a for a, _ in split]),
                             'node_stages_ms': {name: common.stats([s[name] for _, s in split
                                                                    if name in s])
                                                for name in stages}}
                            for pair, split in zip(pairs, splits)],
            # The time-weighted ratio: the mean latency over the mean plan() of all updates.
            'pairs_mean_ms': [float(np.mean([v[i] for pair in pairs for v in pair]))
                              if any(pairs) else float('nan') for i in (0, 1)]}


def _set_stamp(msg, wall: float) -> float:
    """Stamp a PoseStamped or every marker of a MarkerArray with ``wall``; return it."""
    from builtin_interfaces.msg import Time
    sec = int(wall)
    stamp = Time(sec=sec, nanosec=int(round((wall - sec) * 1e9)) % 1000000000)
    headers = [m.header for m in msg.markers] if hasattr(msg, 'markers') else [msg.header]
    for header in headers:
        header.stamp = stamp
    return stamp.sec + stamp.nanosec * 1e-9


def run(updates: int) -> dict:
    """Start the node, run the goal and obstacle tests; return the results."""
    from mpemda_ros.evaluation import path_min_distance
    scene = common.paper_scene()
    ca, cb, ra, rb = obstacle_pair(scene)
    goals = goal_pair(scene)
    domain = common.ros_domain_id()
    print('ROS_DOMAIN_ID=%d; spheres A %s B %s; goals %s %s' % (
        domain, np.round(ca, 3).tolist(), np.round(cb, 3).tolist(), goals[0].tolist(),
        goals[1].tolist()), flush=True)
    # The arm at rest (no stream, no motion): a base tree without the parameter ignores it.
    params = {'variant': VARIANT, 'n': 1.5, 'stream_setpoints': False,
              'execution.auto_start': False}
    out = {'domain_id': domain, 'params': params, 'sphere_radius': SPHERE_RADIUS,
           'sphere_A': ca.tolist(), 'sphere_B': cb.tolist(),
           'goals': [g.tolist() for g in goals],
           'in_process_plan_ms': {'A': ra.planning_ms, 'B': rb.planning_ms}}
    client = _Client('bench_latency_client')
    try:
        with common.PlannerProcess(params, 'latency_planner') as node:
            t0 = time.perf_counter()
            if not client.wait_for(lambda: len(client.paths) > 0, 60.0):
                raise RuntimeError('no startup plan from the node (log: %s)' % node.log_path)
            out['startup_to_first_path_s'] = time.perf_counter() - t0
            if not client.wait_for_subscribers():
                raise RuntimeError('the node does not subscribe to our topics')
            last = {'path': client.paths[-1][2]}

            # Start with the second goal: the node already planned to the first one.
            order = [goals[1], goals[0]]

            def new_goal_path(k, path):
                goal = order[k % 2]
                return np.allclose(path[-1], goal, atol=1e-6) and not _same(path, last)

            def publish_goal(msg):
                last['path'] = client.paths[-1][2]
                client.pub_goal.publish(msg)
            with no_full_collections():
                out['goal'] = measure(client, [goal_msg(g) for g in order], publish_goal,
                                      new_goal_path, updates)
            print('goal_pose -> planned_path: p50 %.1f ms p95 %.1f ms (missed %d)' % (
                out['goal']['latency_ms']['median'], out['goal']['latency_ms']['p95'],
                out['goal']['missed']), flush=True)
            # Back to the scene's goal, then the obstacle updates.
            client.pub_goal.publish(goal_msg(scene.goal))
            time.sleep(0.5)
            scenes = [_with_sphere(scene, ca), _with_sphere(scene, cb)]

            def new_obstacle_path(k, path):
                return not _same(path, last) and \
                    path_min_distance(scenes[k % 2], path) >= CLEARANCE - 1e-6

            def publish_obstacles(msg):
                last['path'] = client.paths[-1][2]
                client.pub_obstacles.publish(msg)
            messages = [common.sphere_marker_array(ca, SPHERE_RADIUS),
                        common.sphere_marker_array(cb, SPHERE_RADIUS)]
            with no_full_collections():
                out['obstacles'] = measure(client, messages, publish_obstacles,
                                           new_obstacle_path, updates)
            print('obstacles -> planned_path: p50 %.1f ms p95 %.1f ms (missed %d)' % (
                out['obstacles']['latency_ms']['median'],
                out['obstacles']['latency_ms']['p95'], out['obstacles']['missed']), flush=True)
            out['node_alive'] = node.alive()
    finally:
        client.close()
    return out


class _Client(common.RosClient):
    """
    The bench client, whose planned_path callback also gets the DDS message info.

    ``path_infos`` maps a path's stamp (ns) to its (source_timestamp, received_timestamp)
    in ns (system clock): when the node wrote it and when this client's DDS layer received
    it. No second subscription: the node's publisher serves exactly the readers it would.
    """

    def __init__(self, name: str) -> None:
        self.path_infos = {}
        super().__init__(name)

    def _on_path(self, msg, info) -> None:
        super()._on_path(msg)
        stamp = msg.header.stamp.sec * 1000000000 + msg.header.stamp.nanosec
        with self.cond:
            self.path_infos[stamp] = (int(info['source_timestamp']),
                                      int(info['received_timestamp']))


def node_stages(scene, ca, cb, repeats: int) -> dict:
    """
    Time, in this process, the steps the node takes for one obstacle update (A -> B).

    The same calls as the node's Pipeline.handle (mpemda_ros.node.planning), in its
    order. Before the path is published: the validity check of the current plan (path
    clearance; the whole-body clearance on <= 120 frames only when the path itself is
    clear, as in the node), plan(), the published motion (feed step 0.02), the invariant
    check and the path message. After it: the cable displacements, the body clearance of
    the new motion and the trajectory and marker messages. The garbage collector is
    frozen as in the node's process (``mpemda_ros.node.main``).
    """
    from mpemda_ros import cables, conversions, evaluation, follow, invariants, sweep
    from mpemda_ros.node import planning as node_planning
    from mpemda_ros.pipeline import plan
    sa, sb = _with_sphere(scene, ca), _with_sphere(scene, cb)
    # As the node plans: without the whole-body clearance, which follows the path.
    pa = common.problem_for(sa, variant=VARIANT, n=1.5, body_clearance=False)
    pb = common.problem_for(sb, variant=VARIANT, n=1.5, body_clearance=False)
    arm = follow.ArmModel()
    ra = plan(pa)
    motion_a = follow.compute_motion(ra.path, arm, pa.straight_length,
                                     feed_step=node_planning.FEED_STEP)
    holder = {}

    def check():
        if evaluation.path_min_distance(sb, ra.path) >= CLEARANCE:
            node_planning.body_clearance(sb, motion_a)

    def planning():
        holder['r'] = plan(pb)

    def motion():
        holder['m'] = follow.compute_motion(holder['r'].path, arm, pb.straight_length,
                                            feed_step=node_planning.FEED_STEP)

    def invariant():
        assert not invariants.check_plan(pb, holder['r'], holder['m'])

    def path_message():
        conversions.path_to_msg(holder['r'].path, 'world')

    def cable():
        m = holder['m']
        cables.slider_displacements(m.alpha, m.theta, cables.CableModel())

    def body():
        node_planning.body_clearance(sb, holder['m'])
        sweep.sweep_limits(holder['r'].path, arm, pb.straight_length, scene=sb)

    def messages():
        m, r = holder['m'], holder['r']
        conversions.joint_trajectory_msg(m.joint_names, m.positions, m.time_from_start(0.5),
                                         'world')
        conversions.planner_markers_msg(sb.obstacles, r.path, m.joints[-1], 'world')
    out = {}
    gc.collect()
    gc.freeze()
    try:
        for name, fn in (('validity check', check), ('plan()', planning), ('motion', motion),
                         ('invariant check', invariant), ('path message', path_message),
                         ('after the path: cables', cable),
                         ('after the path: body clearances (validity, diagnostics)', body),
                         ('after the path: trajectory + markers', messages)):
            out[name] = common.stats(common.time_ms(fn, repeats))
    finally:
        gc.unfreeze()
    return out


def stages_markdown(stages: dict) -> str:
    """Return the in-process table of the node's steps for one obstacle update."""
    total = sum(v['median'] for v in stages.values())
    before = sum(v['median'] for k, v in stages.items() if not k.startswith('after'))
    rows = [[k, common.fmt(v['median'], 1), common.fmt(v['p95'], 1),
             '%.0f%%' % (100.0 * v['median'] / total)] for k, v in stages.items()]
    rows.append(['sum before the path is published', common.fmt(before, 1), '-',
                 '%.0f%%' % (100.0 * before / total)])
    rows.append(['sum', common.fmt(total, 1), '-', '100%'])
    return common.table(['node step (in-process, same calls)', 'median ms', 'p95 ms', 'share'],
                        rows)


def node_split_markdown(data: dict) -> str:
    """Return the node's own split of each update (from its /diagnostics), p50 / p95 ms."""
    names = []
    for key in ('obstacles', 'goal'):
        for name in data[key].get('node_stages_ms', {}):
            if name not in names:
                names.append(name)
    rows = []
    labels = {'input_to_path': 'node: input accepted -> path published',
              'outside': 'outside the node (DDS both ways, executors, client)',
              'in': '- client publish -> node accepted (DDS, node executor, callback; '
                    'a lower bound)',
              'out': '- node writes the path -> client DDS receives it',
              'client': '- client DDS receipt -> client callback (client executor)'}
    for name in names + ['input_to_path', 'outside', 'in', 'out', 'client']:
        row = [labels.get(name, name)]
        for key in ('obstacles', 'goal'):
            r = data[key]
            v = {'input_to_path': r.get('node_input_to_path_ms'),
                 'outside': r.get('outside_node_ms')}.get(name) or \
                r.get('outside_split_ms', {}).get(name) or \
                r.get('node_stages_ms', {}).get(name)
            row.append('-' if not v or not v['n'] else '%s / %s' % (
                common.fmt(v['median'], 1), common.fmt(v['p95'], 1)))
        rows.append(row)
    return common.table(['node stage (its /diagnostics, over DDS)', 'obstacles p50 / p95 ms',
                         'goal p50 / p95 ms'], rows)


def per_set_markdown(data: dict) -> str:
    """Return the obstacle updates per obstacle set (A: the sphere A arrives), p50 ms."""
    per = data['obstacles']['per_message']
    names = []
    for m in per:
        names += [n for n in m.get('node_stages_ms', {}) if n not in names]
    rows = []
    for label, m in zip('AB', per):
        latency, planned = m['latency_ms']['median'], m['plan_ms']['median']
        stages = m.get('node_stages_ms', {})
        rows.append([label, m['latency_ms']['n'], common.fmt(latency, 1),
                     common.fmt(planned, 1), '%.2f' % (latency / planned),
                     common.fmt(m.get('node_input_to_path_ms', {}).get('median'), 1)] +
                    [common.fmt(stages[n]['median'], 2) if n in stages else '-'
                     for n in names])
    return common.table(['obstacle set', 'updates', 'latency p50 ms', 'plan() p50 ms',
                         'latency / plan()', 'node: input -> path p50 ms'] +
                        ['%s p50 ms' % n for n in names], rows)


def _same(path, last) -> bool:
    ref = last['path']
    return ref is not None and path.shape == ref.shape and np.allclose(path, ref)


def markdown(data: dict) -> str:
    """Return the latency table."""
    headers = ['update', 'updates', 'missed', 'p50 ms', 'p95 ms', 'max ms', 'plan() p50 ms',
               'plan() p95 ms', 'rest p50 ms', 'matched by stamp']
    rows = []
    for key, label in (('obstacles', 'obstacles (MarkerArray) -> planned_path'),
                       ('goal', 'goal_pose -> planned_path')):
        r = data[key]
        rows.append([label, r['count'], r['missed'], common.fmt(r['latency_ms']['median'], 1),
                     common.fmt(r['latency_ms']['p95'], 1), common.fmt(r['latency_ms']['max'], 1),
                     common.fmt(r['plan_ms']['median'], 1), common.fmt(r['plan_ms']['p95'], 1),
                     common.fmt(r['rest_ms']['median'], 1),
                     '%d / %d' % (r['matched_by_stamp'], r['count'] - r['missed'])])
    return common.table(headers, rows)


def main() -> None:
    """Run the benchmark, print the table and write the JSON."""
    parser = common.base_parser(__doc__)
    parser.add_argument('--updates', type=int, default=None,
                        help='updates per test (default 100, 30 with --quick)')
    parser.add_argument('--planner', default=common.PLANNER_EXE,
                        help="the node's executable (default: this tree's); another tree's "
                             '.venv/bin/planner measures that tree (the in-process table '
                             'is always this tree)')
    parser.add_argument('--json', default=None,
                        help='write the results here instead of bench/results/latency.json')
    args = parser.parse_args()
    updates = args.updates or (30 if args.quick else 100)
    common.PLANNER_EXE = os.path.abspath(args.planner)
    data = run(updates)
    data['planner'] = common.PLANNER_EXE
    scene = common.paper_scene()
    data['node_stages'] = node_stages(scene, np.asarray(data['sphere_A']),
                                      np.asarray(data['sphere_B']), 20 if not args.quick else 5)
    text = markdown(data) + '\n\n' + per_set_markdown(data) + '\n\n' + \
        node_split_markdown(data) + '\n\n' + stages_markdown(data['node_stages'])
    p95 = data['obstacles']['latency_ms']['p95']
    notes = (
        'Node: `.venv/bin/planner --ros-args -p variant:=%s -p n:=1.5 -p '
        'stream_setpoints:=false -p execution.auto_start:=false` (the arm at rest; '
        'replan_policy on_invalid), Fast DDS, localhost, '
        'ROS_DOMAIN_ID %d. %d updates per test after 3 warm-ups, alternating between two '
        'obstacle sets (or two goals) so that every update invalidates the current path. '
        'plan() = the planning_ms the node reports on /diagnostics for that plan; rest = '
        'latency - plan() (DDS both ways, callbacks, worker wake-up, validity check, motion, '
        'invariant check, path message). The node reports on /diagnostics its own time '
        'from accepting the input (its callback) to the published path and the stages of it '
        '(second '
        'table; "after_path" is the trajectory, cables and markers that follow the path); '
        'the in-process table repeats the same calls in this process. A path is '
        'matched by its header stamp when the node echoes the input stamp, else by content '
        '(it differs from the previous path and keeps the clearance of the current set).\n\n'
        '- Goal "obstacle update -> new planned_path p95 <= %.0f ms": p95 %.1f ms: **%s**.'
        % (VARIANT, data['domain_id'], updates, GOAL_P95_MS, p95,
           'met' if p95 <= GOAL_P95_MS else 'not met'))
    title = '3. End-to-end replanning latency over DDS'
    if args.json is None:
        common.report('latency', title, text, data, notes)
        return
    machine = common.machine_info()
    print('\n## %s\n\nMachine: %s\n\n%s\n\n%s' % (
        title, common.machine_line(machine), text, notes))
    with open(args.json, 'w') as fh:
        json.dump({'name': 'latency', 'title': title, 'machine': machine, 'markdown': text,
                   'notes': notes, 'data': data}, fh, indent=2, default=common._json_default)
    print('\nwritten %s' % args.json)


if __name__ == '__main__':
    main()

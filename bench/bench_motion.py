"""
The moving arm: how events end, and the obstacle-to-new-path latency while moving.

Run: ``python bench/bench_motion.py [--quick] [--events N]`` (needs the venv's
``.venv/bin/planner``: ``bash scripts/bootstrap.sh``). Uses ROS_DOMAIN_ID (150-199 from the
pid when unset) and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.

Each run starts the planner node (paper scene, ES3, ``feed_speed`` 3 m/s, ``time_budget``
0.4 s, ``execution.margin`` 0.3 s: a stopping distance of 2.1 m, ``execution.auto_start``
false) and the simulated arm of test/arm_sim.py as processes. The sim first measures the
idle replanning latency: with the arm at rest, it publishes an obstacle (a SPHERE marker
or a PointCloud2 blob, radius 0.3-0.7 m) on the planned part of the path and times the
new ``planned_path`` (IDLE_PROBES per run, each removed again). Then it calls ``~/resume``
and, at seeded random moments while the arm moves, publishes obstacles of the same kinds on
the current path 0.6-3 stopping distances ahead of the played tip (one at a time, the next
one after the node answered). When the node holds or retracts, the sim removes the
obstacles after 1.5 s so that the motion resumes. ``execution.on_blocked`` is ``hold`` in
two runs of three and ``retract`` in the third.

Reported: the share of events that end at the goal, in a hold or in a retract (the first of
these after the event, as test/test_moving_arm.py reads it), and the obstacle-to-new-path
latency while moving (publish to receipt of the new path, for the events answered by a new
path) against the idle latency of the same run: p50 and p95 and their ratios. Writes
``bench/results/motion.json``.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                'test'))
import time  # noqa: E402

import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)
import numpy as np  # noqa: E402

import arm_sim  # noqa: E402,I100  (test/, on the path above)

FEED_SPEED = 3.0
TIME_BUDGET = 0.4
MARGIN = 0.3
STOP = FEED_SPEED * (TIME_BUDGET + MARGIN)
EVENTS_PER_RUN = 5
IDLE_PROBES = 3
OUTCOMES = ('goal', 'holding', 'retracting', 'open')


def run_once(seed: int) -> dict:
    """Run the planner and the sim once; return the log."""
    on_blocked = 'retract' if seed % 3 == 2 else 'hold'
    params = {'feed_speed': FEED_SPEED, 'time_budget': TIME_BUDGET,
              'execution.margin': MARGIN, 'execution.auto_start': False,
              'execution.on_blocked': on_blocked, 'cloud.timeout': 0.0}
    args = ['--seed', str(1000 + seed), '--feed-speed', str(FEED_SPEED), '--stop-distance',
            str(STOP), '--events', str(EVENTS_PER_RUN), '--idle-probes', str(IDLE_PROBES),
            '--resume', '--timeout', '60']
    log, output = arm_sim.run_scenario(common.PLANNER_EXE, params, args, timeout=120.0)
    if 'no_planner' in log['marks']:
        raise RuntimeError('the sim never heard the planner:\n' + output)
    log['on_blocked'] = on_blocked
    return log


def summarise(logs: list) -> dict:
    """Return the outcome counts and the two latency samples (ms) of the runs."""
    counts = dict.fromkeys(OUTCOMES, 0)
    moving, idle = [], []
    for log in logs:
        motion = log['marks'].get('motion', float('inf'))
        for event in log['events']:
            counts[arm_sim.event_outcome(log, event)[0]] += 1
            if event['new_path'] is not None and event['t'] >= motion:
                moving.append(1e3 * (event['new_path'] - event['t']))
        idle += [1e3 * (p['new_path'] - p['t']) for p in log['idle']
                 if p['new_path'] is not None]
    return {'counts': counts, 'moving_ms': moving, 'idle_ms': idle}


def percentile(samples: list, q: float) -> float:
    """Return the q-th percentile of the samples (nan without any)."""
    return float(np.percentile(samples, q)) if samples else float('nan')


def main() -> None:
    """Run the events, print the tables, write bench/results/motion.json."""
    parser = common.base_parser(__doc__)
    parser.add_argument('--events', type=int, default=None,
                        help='events in all (default 60, 20 with --quick)')
    args = parser.parse_args()
    target = args.events or (20 if args.quick else 60)
    domain = common.ros_domain_id()
    print('ROS_DOMAIN_ID=%d; %d events, %d per run' % (domain, target, EVENTS_PER_RUN))
    logs = []
    started = time.monotonic()
    seed = 0
    while sum(len(log['events']) for log in logs) < target and seed < 4 * target:
        log = run_once(seed)
        logs.append(log)
        print('run %d (%s): %d events, %d idle probes' % (
            seed, log['on_blocked'], len(log['events']), len(log['idle'])))
        seed += 1
    s = summarise(logs)
    total = sum(s['counts'].values())
    moving, idle = s['moving_ms'], s['idle_ms']
    p50m, p95m = percentile(moving, 50), percentile(moving, 95)
    p50i, p95i = percentile(idle, 50), percentile(idle, 95)
    rows = [[name, str(s['counts'][name]), '%.0f%%' % (100.0 * s['counts'][name] / total)]
            for name in OUTCOMES if name != 'open' or s['counts'][name]]
    markdown = common.table(['event ends', 'events', 'share'], rows, 'lrr')
    markdown += '\n\n' + common.table(
        ['obstacle -> new `planned_path`', 'samples', 'p50', 'p95'],
        [['idle (arm at rest)', str(len(idle)), '%.0f ms' % p50i, '%.0f ms' % p95i],
         ['while moving', str(len(moving)), '%.0f ms' % p50m, '%.0f ms' % p95m],
         ['ratio moving / idle', '', '%.2f' % (p50m / p50i), '%.2f' % (p95m / p95i)]],
        'lrrr')
    notes = ('%d runs, %d events (%d per run at most), %.0f s; stopping distance %.1f m '
             '(feed_speed %g m/s, time_budget %g s, execution.margin %g s).' % (
                 len(logs), total, EVENTS_PER_RUN, time.monotonic() - started, STOP,
                 FEED_SPEED, TIME_BUDGET, MARGIN))
    data = {'events': total, 'runs': len(logs), 'counts': s['counts'],
            'shares': {k: v / total for k, v in s['counts'].items()},
            'moving_ms': moving, 'idle_ms': idle,
            'moving_p50_ms': p50m, 'moving_p95_ms': p95m, 'idle_p50_ms': p50i,
            'idle_p95_ms': p95i, 'ratio_p50': p50m / p50i, 'ratio_p95': p95m / p95i,
            'feed_speed': FEED_SPEED, 'time_budget': TIME_BUDGET, 'margin': MARGIN}
    common.report('motion', 'Moving arm: how events end, obstacle-to-path latency',
                  markdown, data, notes)


if __name__ == '__main__':
    main()

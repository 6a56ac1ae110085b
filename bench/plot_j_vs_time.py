"""
Plot J x 100 against planning time for ours and the OMPL peers.

Reads bench/results/peers.json (written by bench_peers.py) and draws one point per planner
(median time, median and best J x 100 of its runs) with mpemda_ros.refine.plot_J_vs_time.

    python bench/plot_j_vs_time.py [--out docs/images/J_vs_time.png]
"""

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from mpemda_ros.refine import plot_J_vs_time  # noqa: E402


def entries_from_peers(data: dict) -> list:
    """
    Return [(name, ms, J100)]: ours, each OMPL configuration's median, BIT*'s best run.

    Medians of J x 100 at 0 (infeasible in most runs) are drawn once per planner, so that
    their labels do not pile up on the axis.
    """
    entries = [(name, row['planning_ms']['median'], row['metrics']['J100'])
               for name, row in data['ours'].items()]
    zero_drawn = set()
    best = None
    for peer in data['peers']:
        label = peer['planner'] + ('' if peer['planner'] == 'RRTConnect'
                                   else ' %gs' % peer['budget_s'])
        label += ' c=%.2f' % peer['clearance']
        stats = peer.get('J100', {})
        median = stats.get('median') or 0.0
        ms = peer['total_ms']['median']
        if median > 0.0 or peer['planner'] not in zero_drawn:
            entries.append((label + ' (median)', ms, median))
            if median <= 0.0:
                zero_drawn.add(peer['planner'])
        if best is None or (stats.get('max') or 0.0) > best[2]:
            best = (label + ' (best of %d runs)' % peer['runs'], ms, stats.get('max') or 0.0)
    if best is not None:
        entries.append(best)
    return entries


def main() -> int:
    """Write the figure; return 0, or 1 when the peers results are missing."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--results', default=os.path.join(ROOT, 'bench', 'results',
                                                          'peers.json'))
    parser.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results',
                                                      'J_vs_time.png'))
    args = parser.parse_args()
    if not os.path.exists(args.results):
        print('plot_j_vs_time: %s missing (run bench/bench_peers.py)' % args.results)
        return 1
    data = json.load(open(args.results))['data']
    path = plot_J_vs_time(entries_from_peers(data), args.out,
                          title='J x 100 (Eq. 8) against planning time, paper scene')
    print('written %s' % path)
    return 0


if __name__ == '__main__':
    sys.exit(main())

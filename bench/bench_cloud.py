"""
Point clouds of 1e3 .. 1e6 points: time from the cloud message to the new plan, by stage.

Run: ``python bench/bench_cloud.py [--quick] [--repeats R] [--no-dds]``.

The cloud samples the surfaces of the paper's five obstacles (points within 3 cm outside
each solid, plus 1 cm Gaussian noise), so the cloud-only scene (the paper's walls plus the
cloud, inflation 0.1 as the node's default ``cloud.inflation``) looks like the paper scene
to the planner. In-process, with the same pure functions as the node:

1. ``conversion``: ``conversions.pointcloud2_to_xyz`` of a FLOAT32 PointCloud2;
2. ``scene``: ``scene.PointCloud(points, inflation, voxel_size)`` (voxel downsampling when
   asked, then the cKDTree build) and the Scene;
3. ``plan``: ``plan()`` with ES3, n = 1.5 (distance queries go to the KD-tree).

Rows with voxel_size 0.05 show what the node's ``cloud.voxel_size`` buys. Then, unless
``--no-dds``, the same clouds go over DDS (``obstacle_cloud``, best effort as the contract
says) to the node in its own process (walls-only scene, ``replan_policy:=always``) and the
time from publish to the new ``planned_path`` is measured twice:

* ``DDS``: Fast DDS defaults on both sides. Its shared-memory transport (the one used on
  one host) gives each participant a 512 KB segment; a best-effort sample larger than that
  (a 1e5-point cloud is 1.2 MB) is dropped by the writer in most tries, whatever the
  subscriber's QoS (reliable QoS on both sides would retransmit it);
* ``DDS, publisher SHM segment``: the publishing participant (this client) loads a Fast
  DDS XML profile with a shared-memory segment of 4x the largest message (the setting a
  sensor driver that publishes large best-effort clouds on the same host needs). Only the
  publisher needs it; the node keeps its defaults. This runs in a child process
  (``--dds-child``), since Fast DDS reads its profiles once per process.

Writes ``bench/results/cloud.json``.
"""

import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,I100  (first: pins BLAS threads before numpy)
import numpy as np  # noqa: E402

SIZES = (1000, 10000, 100000, 1000000)
INFLATION = 0.1
GOAL_MS = 100.0
VARIANT = 'ES3'


def surface_points(scene, count: int, seed: int = 0, base: int = 50000) -> np.ndarray:
    """
    Return ``count`` points within 3 cm outside the scene's obstacles, plus 1 cm noise.

    Each obstacle gets points in proportion to its bounding-sphere area; candidates are
    drawn in the bounding cube and kept when 0 < distance <= 0.03. At most ``base`` points
    are sampled so; more are noisy copies (1 cm) of them (a denser scan of the same
    surfaces).
    """
    rng = np.random.default_rng(seed)
    if count > base:
        pts = surface_points(scene, base, seed, base)
        extra = pts[rng.integers(0, base, count - base)]
        extra = extra + rng.normal(scale=0.01, size=extra.shape)
        return np.concatenate([pts, extra])[rng.permutation(count)]
    obstacles = list(scene.obstacles)
    radii = np.array([o.bounding_radius() + 0.05 for o in obstacles])
    share = radii ** 2 / np.sum(radii ** 2)
    parts = []
    for o, r, w in zip(obstacles, radii, share):
        want = int(round(count * w))
        got = []
        have = 0
        centre = o.pose.translation
        while have < want:
            cand = rng.uniform(-r, r, size=(max(4 * want, 10000), 3)) + centre
            d = o.distance(cand)
            keep = cand[(d > 0.0) & (d <= 0.03)]
            got.append(keep)
            have += len(keep)
        parts.append(np.concatenate(got)[:want])
    pts = np.concatenate(parts)
    pts = pts + rng.normal(scale=0.01, size=pts.shape)
    if len(pts) < count:
        pts = np.concatenate([pts, pts[rng.integers(0, len(pts), count - len(pts))]])
    return pts[rng.permutation(len(pts))[:count]]


def cloud_scene(scene, points, voxel_size: float):
    """Return the paper's walls with the cloud as the only obstacle."""
    from mpemda_ros.scene import PointCloud
    cloud = PointCloud(points=points, inflation=INFLATION, voxel_size=voxel_size,
                       name='obstacle_cloud')
    return scene.replace(obstacles=(cloud,))


def in_process(scene, points, voxel_size: float, repeats: int) -> dict:
    """Time conversion, scene (KD-tree) and planning for one cloud; return the row."""
    from mpemda_ros import conversions
    from mpemda_ros.pipeline import plan
    msg = conversions.xyz_to_pointcloud2(points, 'world')
    conv, build, planning, total = [], [], [], []
    result = None
    kept = 0
    for k in range(repeats + 1):
        t0 = time.perf_counter()
        xyz, _dropped = conversions.pointcloud2_to_xyz(msg, 'world')
        t1 = time.perf_counter()
        sc = cloud_scene(scene, xyz, voxel_size)
        t2 = time.perf_counter()
        result = plan(common.problem_for(sc, variant=VARIANT, n=1.5))
        t3 = time.perf_counter()
        kept = len(sc.obstacles[0].world_points)
        if k == 0:
            continue  # warm-up
        conv.append((t1 - t0) * 1e3)
        build.append((t2 - t1) * 1e3)
        planning.append((t3 - t2) * 1e3)
        total.append((t3 - t0) * 1e3)
    m = result.metrics
    return {'points': len(points), 'voxel_size': voxel_size, 'kept_points': kept,
            'repeats': repeats, 'conversion_ms': common.stats(conv),
            'scene_ms': common.stats(build), 'plan_ms': common.stats(planning),
            'total_ms': common.stats(total), 'status': result.status.value,
            'metrics': None if m is None else m.as_dict(),
            'message_bytes': len(msg.data)}


#: Fast DDS XML profile of the publishing participant for the second DDS measurement: the
#: builtin transports with a larger shared-memory segment.
SHM_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>large_shm</transport_id>
      <type>SHM</type>
      <segment_size>%d</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="large_shm_publisher" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>large_shm</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def over_dds_large_shm(clouds: dict, repeats: int) -> dict:
    """
    Run :func:`over_dds` in a child process whose publisher has a larger SHM segment.

    The segment is 4x the largest message (>= 1 MB). Returns the rows of
    :func:`over_dds` with ``shm_segment_bytes``, or None when the child failed.
    """
    biggest = max(len(p) for p in clouds.values()) * 12
    segment = max(4 * biggest, 1 << 20)
    fd, profile = tempfile.mkstemp(suffix='.xml', prefix='bench_cloud_shm_')
    with os.fdopen(fd, 'w') as fh:
        fh.write(SHM_PROFILE % segment)
    fd, cloud_file = tempfile.mkstemp(suffix='.npz', prefix='bench_cloud_')
    os.close(fd)
    np.savez(cloud_file, **{str(n): p for n, p in clouds.items()})
    fd, out_file = tempfile.mkstemp(suffix='.json', prefix='bench_cloud_dds_')
    os.close(fd)
    try:
        subprocess.run([sys.executable, os.path.abspath(__file__), '--dds-child', cloud_file,
                        '--dds-out', out_file, '--publisher-profile', profile,
                        '--repeats', str(repeats)], check=True, timeout=1800)
        with open(out_file) as fh:
            out = {int(k): v for k, v in json.load(fh).items()}
    except (subprocess.SubprocessError, OSError, ValueError) as error:
        print('DDS with the publisher SHM profile failed: %s' % error, flush=True)
        return None
    finally:
        for path in (profile, cloud_file, out_file):
            os.unlink(path)
    for v in out.values():
        v['shm_segment_bytes'] = segment
    return out


def over_dds(clouds: dict, repeats: int, timeout: float = 5.0,
             publisher_profile: str = '') -> dict:
    """
    Publish each cloud to the node in its own process; time publish -> new path.

    ``publisher_profile``: a Fast DDS XML file for this process's participant only (the
    node starts without it); it must be the first ROS participant of the process.
    """
    from builtin_interfaces.msg import Time
    from mpemda_ros import conversions
    from mpemda_ros.scene import scene_from_dict, scene_to_dict
    import yaml
    walls_only = scene_to_dict(common.paper_scene().replace(obstacles=()))
    scene_from_dict(walls_only)  # validate
    fd, scene_file = tempfile.mkstemp(suffix='.yaml', prefix='bench_walls_')
    with os.fdopen(fd, 'w') as fh:
        yaml.safe_dump(walls_only, fh)
    params = {'variant': VARIANT, 'n': 1.5, 'stream_setpoints': False,
              'execution.auto_start': False,  # the arm at rest: plans from the start
              'replan_policy': 'always', 'scene_file': scene_file,
              'cloud.inflation': INFLATION}
    out = {}
    if publisher_profile:
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = publisher_profile
    client = common.RosClient('bench_cloud_client')
    # Fast DDS has read the profile; the node process must not inherit it.
    os.environ.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    try:
        with common.PlannerProcess(params, 'cloud_planner') as node:
            if not client.wait_for(lambda: len(client.paths) > 0, 60.0):
                raise RuntimeError('no startup plan from the node (log: %s)' % node.log_path)
            if not client.wait_for_subscribers():
                raise RuntimeError('the node does not subscribe to our topics')
            for size, points in clouds.items():
                msg = conversions.xyz_to_pointcloud2(points, 'world')
                times, outcomes, missed, tried = [], [], 0, 0
                earlier = set()  # stamps of the messages sent before this one
                count = repeats if size < 1000000 else max(3, repeats // 4)
                for k in range(count + 1):
                    with client.cond:
                        seen = len(client.paths)
                        seen_diag = len(client.diagnostics)
                        old = {d[1].get('planning_ms') for d in client.diagnostics}
                    time.sleep(0.05)
                    wall = time.time()
                    msg.header.stamp = Time(sec=int(wall),
                                            nanosec=int((wall - int(wall)) * 1e9))
                    stamp0 = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                    t0 = time.perf_counter()

                    def events():
                        # The path that answers this message (the node echoes the input
                        # stamp; a node that does not: any later path not answering an
                        # earlier message), or the diagnostics of a new failed plan (the
                        # 1 Hz republish repeats an old planning_ms).
                        paths = [p[0] for p in client.paths[seen:] if p[0] > t0 and (
                            abs(p[3] - stamp0) < 1e-6 or
                            not any(abs(p[3] - e) < 1e-6 for e in earlier))]
                        diags = [d[0] for d in client.diagnostics[seen_diag:]
                                 if d[0] > t0 and d[2].startswith(('ERROR', 'NO_PATH',
                                                                   'LIMIT', 'COLLISION',
                                                                   'ORBITING', 'LOCAL'))
                                 and d[1].get('planning_ms') not in old]
                        return paths, diags
                    client.pub_cloud.publish(msg)
                    earlier.add(stamp0)
                    tried += 1
                    if not client.wait_for(lambda: any(events()), timeout):
                        missed += 1
                        if missed >= 2 and not times:
                            break  # this size does not get through: do not wait more
                        continue
                    with client.cond:
                        paths, diags = events()
                    if k > 0:
                        times.append((min(paths + diags) - t0) * 1e3)
                        outcomes.append('path' if paths else 'failed plan')
                out[size] = {'count': tried, 'missed': missed, 'outcomes': outcomes,
                             'latency_ms': common.stats(times)}
                print('DDS%s %8d points: median %.0f ms (lost %d of %d)' % (
                    ' (publisher SHM profile)' if publisher_profile else '', size,
                    out[size]['latency_ms']['median'], missed, tried), flush=True)
    finally:
        client.close()
        os.unlink(scene_file)
    return out


def _dds_cells(d) -> list:
    """Return the median and 'p95 (lost)' cells of one DDS measurement (or dashes)."""
    if not d:
        return ['-', '-']
    return [common.fmt(d['latency_ms']['median'], 0),
            '%s (%d of %d lost)' % (common.fmt(d['latency_ms']['p95'], 0), d['missed'],
                                    d['count'])]


def markdown(rows: list, dds: dict, dds_shm: dict) -> str:
    """Return the in-process table (and the DDS columns when measured)."""
    headers = ['points', 'voxel', 'kept', 'conversion ms', 'scene + KD-tree ms', 'plan ms',
               'total median ms', 'total p95 ms', 'status', 'J x 100', 'DDS median ms',
               'DDS p95 ms', 'DDS, publisher SHM segment: median ms', 'p95 ms']
    out = []
    for r in rows:
        m = r['metrics'] or {}
        raw = r['voxel_size'] == 0.0
        out.append(['{:,}'.format(r['points']), common.fmt(r['voxel_size']),
                    '{:,}'.format(r['kept_points']),
                    common.fmt(r['conversion_ms']['median'], 1),
                    common.fmt(r['scene_ms']['median'], 1), common.fmt(r['plan_ms']['median'], 1),
                    common.fmt(r['total_ms']['median'], 1), common.fmt(r['total_ms']['p95'], 1),
                    r['status'], common.fmt(m.get('J100'))]
                   + _dds_cells((dds or {}).get(r['points']) if raw else None)
                   + _dds_cells((dds_shm or {}).get(r['points']) if raw else None))
    return common.table(headers, out, align='r' * 8 + 'lrrrrr')


def _dds_line(dds: dict, what: str) -> str:
    """Return the summary line of the 1e5-point cloud over DDS ('' when not measured)."""
    if not dds or 100000 not in dds:
        return ''
    d = dds[100000]
    if d['latency_ms']['n'] == 0:
        return ('- Over DDS (%s): no 1e5-point cloud (1.2 MB) reached the node (%d of %d '
                'best-effort messages lost).' % (what, d['missed'], d['count']))
    t = d['latency_ms']
    return ('- Over DDS (%s, node process, no voxel): median %.0f ms, p95 %.0f ms, %d of %d '
            'lost: **%s**.' % (what, t['median'], t['p95'], d['missed'], d['count'],
                               'met' if t['median'] <= GOAL_MS else 'not met'))


def dds_child(args) -> None:
    """``--dds-child``: measure over DDS with a publisher profile, write the JSON."""
    data = np.load(args.dds_child)
    clouds = {int(k): data[k] for k in sorted(data.files, key=int)}
    out = over_dds(clouds, common.repeats_of(args), publisher_profile=args.publisher_profile)
    with open(args.dds_out, 'w') as fh:
        json.dump({str(k): v for k, v in out.items()}, fh, default=common._json_default)


def main() -> None:
    """Run the benchmark, print the table and write the JSON."""
    parser = common.base_parser(__doc__)
    parser.add_argument('--no-dds', action='store_true', help='in-process stages only')
    parser.add_argument('--dds-child', default='', help=argparse_hidden())
    parser.add_argument('--dds-out', default='', help=argparse_hidden())
    parser.add_argument('--publisher-profile', default='', help=argparse_hidden())
    args = parser.parse_args()
    if args.dds_child:
        dds_child(args)
        return
    repeats = common.repeats_of(args)
    scene = common.paper_scene()
    sizes = SIZES[:3] if args.quick else SIZES
    t0 = time.perf_counter()
    points = surface_points(scene, max(sizes))
    clouds = {n: points[:n] for n in sizes}
    print('sampled %d surface points in %.1f s' % (len(points), time.perf_counter() - t0))
    rows = []
    for n in sizes:
        for voxel in (0.0, 0.05):
            reps = repeats if n < 1000000 else max(5, repeats // 2)
            row = in_process(scene, clouds[n], voxel, reps)
            rows.append(row)
            print('%8d points voxel %.2f: total median %.1f ms (%s)' % (
                n, voxel, row['total_ms']['median'], row['status']), flush=True)
    dds = dds_shm = None
    if not args.no_dds:
        dds = over_dds(clouds, repeats)
        dds_shm = over_dds_large_shm(clouds, repeats)
    text = markdown(rows, dds, dds_shm)
    hit = [r for r in rows if r['points'] == 100000]
    lines = []
    for r in hit:
        t = r['total_ms']
        lines.append('- Goal "1e5 points <= %.0f ms" (in-process, voxel %s): median %.0f ms, '
                     'p95 %.0f ms: **%s**.' % (GOAL_MS, common.fmt(r['voxel_size']),
                                               t['median'], t['p95'],
                                               'met' if t['median'] <= GOAL_MS else 'not met'))
    lines += [x for x in (_dds_line(dds, 'Fast DDS defaults'),
                          _dds_line(dds_shm, 'publisher SHM segment')) if x]
    segment = next(iter(dds_shm.values()))['shm_segment_bytes'] if dds_shm else 0
    notes = ('Cloud-only scene (paper walls + the cloud of the paper obstacle surfaces, '
             'inflation %.1f), ES3 n = 1.5; %d timed runs per row after one warm-up (1e6: '
             'half, >= 5); in-process stages use the pure functions of the node. DDS: the node '
             'in its own process (walls-only scene file, replan_policy always), publish -> '
             'new planned_path; best-effort messages that never arrive count as lost '
             '(5 s timeout; a size whose first two messages are lost is given up). The DDS '
             'time is until the new path or, when the plan fails, until its /diagnostics. '
             '"DDS": Fast DDS defaults (512 KB shared-memory segment: best-effort samples '
             'above it are dropped by the writer). "Publisher SHM segment": the publishing '
             'participant only loads a Fast DDS profile with a %.0f MB shared-memory segment; '
             'the node and the QoS (best effort, the contract) are unchanged.\n\n'
             % (INFLATION, repeats, segment / 2.0 ** 20)) + '\n'.join(lines)
    common.report('cloud', '4. Point clouds: message to new plan', text,
                  {'rows': rows, 'dds': dds, 'dds_publisher_shm': dds_shm,
                   'inflation': INFLATION}, notes)


def argparse_hidden() -> str:
    """Return argparse's marker for an option left out of ``--help``."""
    import argparse
    return argparse.SUPPRESS


if __name__ == '__main__':
    main()

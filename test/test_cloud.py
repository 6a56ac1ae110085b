"""
Point clouds against independent truth: brute-force distances, a per-point decoder.

The KD-tree of :class:`PointCloud` (sliding-midpoint splits, duplicate guard), the copy-free
PointCloud2 decode of ``conversions.pointcloud2_to_xyz`` and :func:`voxel_downsample` (dense
or sorted voxel labels) are fast paths; every result here is compared with a computation
that shares no code with them.
"""

import math
import struct
import time

from mpemda_ros import conversions as conv
from mpemda_ros import scene as scene_mod
from mpemda_ros.scene import PointCloud, Pose, voxel_downsample
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header


def brute_nearest(queries, points, chunk=256):
    """Return the exact nearest-point distance of each query, (M, 3) x (P, 3) -> (M,)."""
    out = np.empty(len(queries))
    for i in range(0, len(queries), chunk):
        q = queries[i:i + chunk]
        d2 = ((q[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
        out[i:i + chunk] = np.sqrt(d2.min(axis=1))
    return out


def shell_cloud(rng, count):
    """Return a sensed-surface-like cloud: a noisy sphere shell and a noisy plane patch."""
    half = count // 2
    u = rng.normal(size=(half, 3))
    sphere = u / np.linalg.norm(u, axis=1, keepdims=True) * 1.5 + [4.0, 1.0, 0.0]
    plane = np.column_stack([rng.uniform(-2, 2, count - half), rng.uniform(-3, 3, count - half),
                             np.full(count - half, -1.0)])
    pts = np.concatenate([sphere, plane])
    return pts + rng.normal(scale=0.01, size=pts.shape)


def random_pose(rng):
    """Return a random rigid pose."""
    return Pose.from_xyz_rpy(rng.uniform(-3, 3, 3), rng.uniform(-math.pi, math.pi, 3))


# ---------------------------------------------------------------------------------------
# Distances: exact against brute force
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize('count', [1, 50, 3000, 20000])
def test_surface_cloud_distance_is_exact(count):
    """Near, far and on-point queries of a surface cloud = brute force - inflation, at 0."""
    rng = np.random.default_rng(count)
    body = shell_cloud(rng, count)
    pose = random_pose(rng)
    cloud = PointCloud(body, inflation=0.1, pose=pose)
    world = pose.to_world(body)
    centre = world.mean(axis=0)
    near = world[rng.integers(0, count, 300)] + rng.normal(scale=0.3, size=(300, 3))
    far = centre + rng.uniform(-20, 20, size=(300, 3))
    on = world[rng.integers(0, count, 20)]
    queries = np.concatenate([near, far, on])
    got = cloud.distance(queries)
    want = np.maximum(brute_nearest(queries, world) - 0.1, 0.0)
    assert got.dtype == np.float64 and got.shape == (len(queries),)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.all(got[-20:] == 0.0) and got.max() > 5.0


@pytest.mark.parametrize('case', ['identical', 'two points', 'mostly duplicates', 'collinear',
                                  'coplanar', 'far outlier', 'tiny spread'])
def test_degenerate_cloud_distance_is_exact(case):
    """Clouds that strain a KD-tree (duplicates, flat, huge range) stay exact."""
    rng = np.random.default_rng(3)
    n = 5000
    if case == 'identical':
        pts = np.tile([1.0, -2.0, 0.5], (n, 1))
    elif case == 'two points':
        pts = np.repeat([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], n // 2, axis=0)
    elif case == 'mostly duplicates':  # a sensor reporting missing returns as the origin
        pts = np.concatenate([np.zeros((n - 200, 3)), rng.uniform(-3, 3, (200, 3))])
    elif case == 'collinear':
        pts = np.outer(rng.uniform(-5, 5, n), [1.0, 2.0, -0.5])
    elif case == 'coplanar':
        pts = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), np.zeros(n)])
    elif case == 'far outlier':
        pts = np.concatenate([rng.normal(scale=1e-3, size=(n - 1, 3)), [[1e12, -1e12, 3e11]]])
    else:
        pts = 7.0 + rng.normal(scale=1e-9, size=(n, 3))
    pts = pts[rng.permutation(len(pts))]
    cloud = PointCloud(pts, inflation=0.05)
    queries = np.concatenate([rng.uniform(-8, 8, (400, 3)), pts[:10],
                              [[1e12, -1e12, 3e11 + 1.0]]])
    want = np.maximum(brute_nearest(queries, pts) - 0.05, 0.0)
    np.testing.assert_allclose(cloud.distance(queries), want, rtol=1e-15, atol=1e-12)


def test_repeated_points_do_not_make_queries_slow():
    """1e5 copies of one point: the tree holds the distinct point, queries stay fast."""
    pts = np.tile([0.5, 0.5, 0.5], (100000, 1))
    cloud = PointCloud(pts, inflation=0.1)
    queries = np.random.default_rng(0).uniform(-3, 3, (2000, 3))
    started = time.perf_counter()
    got = cloud.distance(queries)
    elapsed = time.perf_counter() - started
    np.testing.assert_allclose(got, np.maximum(
        np.linalg.norm(queries - 0.5, axis=1) - 0.1, 0.0), rtol=0, atol=1e-12)
    # A scan of the one 1e5-point leaf per query took 0.5 s; the distinct point ~1 ms.
    assert elapsed < 0.2, elapsed
    assert len(cloud.world_points) == 100000   # the points themselves are kept


def test_tree_options_give_the_same_distances_as_a_default_tree():
    """The sliding-midpoint tree answers exactly like scipy's default tree."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(5)
    pts = shell_cloud(rng, 30000)
    queries = rng.uniform(-6, 10, (3000, 3))
    ref, _ = cKDTree(pts).query(queries)
    np.testing.assert_array_equal(PointCloud(pts).distance(queries), ref)
    assert scene_mod.CLOUD_TREE_OPTIONS['balanced_tree'] is False


# ---------------------------------------------------------------------------------------
# Frames, copies and read-only arrays
# ---------------------------------------------------------------------------------------

def test_identity_pose_shares_one_read_only_copy():
    """The cloud keeps its own read-only copy; an identity pose adds no second one."""
    rng = np.random.default_rng(2)
    given = rng.uniform(-1, 1, (1000, 3))
    cloud = PointCloud(given, inflation=0.0)
    assert not np.shares_memory(cloud.points, given)
    assert cloud.world_points is cloud.points
    assert not cloud.points.flags.writeable
    q = rng.uniform(-2, 2, (50, 3))
    before = cloud.distance(q)
    given += 100.0  # the caller's array changes: the cloud does not
    np.testing.assert_array_equal(cloud.distance(q), before)
    np.testing.assert_allclose(before, brute_nearest(q, given - 100.0), rtol=0, atol=1e-12)


@pytest.mark.parametrize('voxel', [0.0, 0.3])
def test_posed_cloud_world_points(voxel):
    """A posed (and downsampled) cloud: world points = the pose applied, read-only."""
    rng = np.random.default_rng(4)
    body = rng.uniform(-2, 2, (2000, 3))
    pose = random_pose(rng)
    cloud = PointCloud(body, inflation=0.2, voxel_size=voxel, pose=pose)
    world = pose.to_world(body)
    expect = voxel_downsample(world, voxel) if voxel else world
    np.testing.assert_allclose(cloud.world_points, expect, rtol=0, atol=1e-12)
    assert not cloud.world_points.flags.writeable and not cloud.points.flags.writeable
    assert cloud.world_points.flags.c_contiguous
    q = rng.uniform(-6, 6, (200, 3))
    np.testing.assert_allclose(cloud.distance(q),
                               np.maximum(brute_nearest(q, expect) - 0.2, 0.0),
                               rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------
# voxel_downsample against a reference grouping
# ---------------------------------------------------------------------------------------

def reference_voxels(points, size):
    """Return the centroids per voxel in lexicographic (ix, iy, iz) order (np.unique rows)."""
    keys = np.floor(points / size).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inv, points)
    return sums / np.bincount(inv)[:, None]


@pytest.mark.parametrize('case', ['dense', 'sparse', 'negative', 'on boundaries', 'huge',
                                  'single'])
@pytest.mark.parametrize('dense_ratio', [0, 8, 10 ** 9])
def test_voxel_downsample_matches_reference(case, dense_ratio, monkeypatch):
    """Centroids and their order equal a grouping by np.unique on rows (every path)."""
    monkeypatch.setattr(scene_mod, 'VOXEL_DENSE_RATIO', dense_ratio)
    rng = np.random.default_rng(11)
    size = 0.25
    if case == 'dense':
        pts = rng.uniform(0, 2, (20000, 3))
    elif case == 'sparse':
        pts = rng.uniform(-50, 50, (3000, 3))
    elif case == 'negative':
        pts = rng.uniform(-3, -1, (5000, 3))
    elif case == 'on boundaries':
        pts = rng.integers(-8, 8, (4000, 3)) * size
    elif case == 'huge':   # an extent beyond 2**62 voxels: the row fallback
        pts = np.concatenate([rng.uniform(-1, 1, (500, 3)), [[1e17, -1e17, 1e17]]])
    else:
        pts = np.array([[0.3, -0.7, 9.1]])
    got = voxel_downsample(pts, size)
    want = reference_voxels(pts, size)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-12)
    assert voxel_downsample(np.zeros((0, 3)), size).shape == (0, 3)


# ---------------------------------------------------------------------------------------
# PointCloud2 decode against a per-point struct decoder
# ---------------------------------------------------------------------------------------

_CODES = {PointField.FLOAT32: 'f', PointField.FLOAT64: 'd'}


def struct_decode(msg):
    """Return (finite points, dropped) by unpacking every point with struct (the truth)."""
    fields = {f.name: f for f in msg.fields}
    order = '>' if msg.is_bigendian else '<'
    data = bytes(msg.data)
    rows = []
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step
            rows.append([struct.unpack_from(order + _CODES[fields[a].datatype], data,
                                            base + fields[a].offset)[0] for a in 'xyz'])
    pts = np.array(rows, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(pts), axis=1)
    return pts[finite], int((~finite).sum())


def layout_message(points, layout, big_endian, height=1, row_pad=0):
    """Return a PointCloud2 of ``points`` packed by ``layout``: [(name, offset, type)]."""
    codes = {'f4': PointField.FLOAT32, 'f8': PointField.FLOAT64}
    step = max(off + int(t[1]) for _, off, t in layout) + 3
    order = '>' if big_endian else '<'
    rec = np.zeros(len(points), dtype=np.dtype({
        'names': [n for n, _, _ in layout], 'formats': [order + t for _, _, t in layout],
        'offsets': [o for _, o, _ in layout], 'itemsize': step}))
    for k, axis in enumerate('xyz'):
        rec[axis] = points[:, k]
    width = len(points) // height
    raw = rec.tobytes()
    data = b''.join(raw[r * width * step:(r + 1) * width * step] + b'\x07' * row_pad
                    for r in range(height))
    msg = PointCloud2(header=Header(frame_id='world'), height=height, width=width,
                      point_step=step, row_step=width * step + row_pad,
                      is_bigendian=big_endian, is_dense=False)
    msg.fields = [PointField(name=n, offset=o, datatype=codes[t], count=1)
                  for n, o, t in layout]
    msg.data = data
    return msg


LAYOUTS = {
    'xyz f4': [('x', 0, 'f4'), ('y', 4, 'f4'), ('z', 8, 'f4')],
    'xyz f8': [('x', 0, 'f8'), ('y', 8, 'f8'), ('z', 16, 'f8')],
    'xyz after intensity': [('intensity', 0, 'f4'), ('x', 4, 'f4'), ('y', 8, 'f4'),
                            ('z', 12, 'f4')],
    'zyx': [('z', 0, 'f4'), ('y', 4, 'f4'), ('x', 8, 'f4')],
    'gaps': [('x', 0, 'f4'), ('y', 6, 'f4'), ('z', 13, 'f4')],
    'mixed types': [('x', 0, 'f8'), ('y', 8, 'f4'), ('z', 12, 'f8')],
}


@pytest.mark.parametrize('layout', sorted(LAYOUTS))
@pytest.mark.parametrize('big_endian', [False, True])
@pytest.mark.parametrize('bad', [False, True])
def test_decode_matches_struct_decoder(layout, big_endian, bad):
    """Every layout, byte order and padded organised rows: the values a struct decode gives."""
    rng = np.random.default_rng(7)
    pts = rng.uniform(-100, 100, (24, 3))
    if bad:
        pts[[1, 5, 6], [0, 2, 1]] = [np.nan, np.inf, -np.inf]
    for height, pad in ((1, 0), (4, 5)):
        msg = layout_message(pts, LAYOUTS[layout], big_endian, height, pad)
        got, dropped = conv.pointcloud2_to_xyz(msg, 'world')
        want, want_dropped = struct_decode(msg)
        assert dropped == want_dropped == (3 if bad else 0)
        np.testing.assert_array_equal(got, want)
        assert got.dtype == np.float64 and got.flags.c_contiguous and got.flags.writeable


def test_decode_does_not_alias_the_message():
    """The decoded points are a new array: changing the message later does not move them."""
    pts = np.arange(30, dtype=float).reshape(10, 3)
    msg = conv.xyz_to_pointcloud2(pts, 'world')
    got, _ = conv.pointcloud2_to_xyz(msg, 'world')
    msg.data = bytes(len(msg.data))
    np.testing.assert_array_equal(got, pts)

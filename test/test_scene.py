"""Tests of mpemda_ros.scene against independent truth (dense surface sampling, brute force)."""

import math
import os

from hypothesis import given, settings
from hypothesis import strategies as st
from mpemda_ros.scene import (
    Cone, Cuboid, Cylinder, HalfSpace, IncompleteCylinder, load_scene, PointCloud, Pose,
    Scene, scene_from_dict, scene_to_dict, SceneError, Sphere, TriangleMesh,
)
import numpy as np
import pytest
from scipy.spatial import cKDTree
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, 'config', 'paper_scene.yaml')


# ---------------------------------------------------------------------------------------
# Independent surface samplers and membership predicates (body frame)
# ---------------------------------------------------------------------------------------

def _grid(u0, u1, nu, v0, v1, nv):
    u, v = np.meshgrid(np.linspace(u0, u1, nu), np.linspace(v0, v1, nv), indexing='ij')
    return u.ravel(), v.ravel()


def _disc(radius, z, n):
    """Polar grid of a disc at height z; spacing about radius / n."""
    pts = [np.array([[0.0, 0.0, z]])]
    for rr in np.linspace(radius / n, radius, n):
        k = max(8, int(2 * math.pi * rr / (radius / n)) + 1)
        t = np.linspace(0.0, 2 * math.pi, k, endpoint=False)
        pts.append(np.stack([rr * np.cos(t), rr * np.sin(t), np.full(k, z)], axis=1))
    return np.concatenate(pts)


def sample_sphere(r, n=400):
    """Points on the sphere, latitude/longitude grid (spacing about pi r / n)."""
    th, ph = _grid(0.0, math.pi, n, 0.0, 2 * math.pi, 2 * n)
    return r * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)


def sample_cuboid(a, b, c, n=150):
    """Grid on the six faces of the box centred at the origin."""
    h = np.array([a, b, c]) / 2.0
    faces = []
    for axis in range(3):
        o1, o2 = [k for k in range(3) if k != axis]
        u, v = _grid(-h[o1], h[o1], n, -h[o2], h[o2], n)
        for sgn in (-1.0, 1.0):
            p = np.zeros((u.size, 3))
            p[:, axis] = sgn * h[axis]
            p[:, o1] = u
            p[:, o2] = v
            faces.append(p)
    return np.concatenate(faces)


def sample_cylinder(r, h, n=200):
    """Lateral grid plus both caps of the cylinder z in [0, h]."""
    t, z = _grid(0.0, 2 * math.pi, 2 * n, 0.0, h, n)
    lat = np.stack([r * np.cos(t), r * np.sin(t), z], 1)
    return np.concatenate([lat, _disc(r, 0.0, n // 2), _disc(r, h, n // 2)])


def sample_cone(r, h, n=200):
    """Lateral grid (rho = r z / h) plus the base disc at z = h."""
    t, z = _grid(0.0, 2 * math.pi, 2 * n, 0.0, h, n)
    rho = r * z / h
    lat = np.stack([rho * np.cos(t), rho * np.sin(t), z], 1)
    return np.concatenate([lat, _disc(r, h, n // 2)])


def sample_incyl(r, h, a, n=200):
    """Arc face, flat face at x = -a and the two segment-shaped caps."""
    tmax = math.acos(-a / r)
    t, z = _grid(-tmax, tmax, 2 * n, 0.0, h, n)
    arc = np.stack([r * np.cos(t), r * np.sin(t), z], 1)
    s = math.sqrt(r * r - a * a)
    y, z = _grid(-s, s, n, 0.0, h, n)
    flat = np.stack([np.full(y.size, -a), y, z], 1)
    caps = []
    for zz in (0.0, h):
        d = _disc(r, zz, n // 2)
        caps.append(d[d[:, 0] >= -a])
        y = np.linspace(-s, s, n)
        caps.append(np.stack([np.full(n, -a), y, np.full(n, zz)], 1))
    return np.concatenate([arc, flat] + caps)


def inside_sphere(p, r):
    """Membership predicate of the sphere."""
    return np.linalg.norm(p, axis=1) <= r


def inside_cuboid(p, a, b, c):
    """Membership predicate of the box."""
    return np.all(np.abs(p) <= np.array([a, b, c]) / 2, axis=1)


def inside_cylinder(p, r, h):
    """Membership predicate of the cylinder."""
    return (np.hypot(p[:, 0], p[:, 1]) <= r) & (p[:, 2] >= 0) & (p[:, 2] <= h)


def inside_cone(p, r, h):
    """Membership predicate of the cone (apex at the origin, base at z = h)."""
    z = p[:, 2]
    return (z >= 0) & (z <= h) & (np.hypot(p[:, 0], p[:, 1]) <= r * z / h)


def inside_incyl(p, r, h, a):
    """Membership predicate of the incomplete cylinder (keeps x >= -a)."""
    return inside_cylinder(p, r, h) & (p[:, 0] >= -a)


# (obstacle factory, surface sampler, membership, box half size, resolution)
CASES = {
    'sphere': (lambda pose: Sphere(radius=1.5, pose=pose),
               lambda: sample_sphere(1.5), lambda p: inside_sphere(p, 1.5), 3.0),
    'cuboid': (lambda pose: Cuboid(size=(2.0, 1.0, 3.0), pose=pose),
               lambda: sample_cuboid(2.0, 1.0, 3.0), lambda p: inside_cuboid(p, 2, 1, 3), 3.0),
    'cylinder': (lambda pose: Cylinder(radius=1.0, height=5.0, pose=pose),
                 lambda: sample_cylinder(1.0, 5.0), lambda p: inside_cylinder(p, 1, 5), 4.0),
    'cone': (lambda pose: Cone(radius=1.5, height=4.0, pose=pose),
             lambda: sample_cone(1.5, 4.0), lambda p: inside_cone(p, 1.5, 4), 4.0),
    'incomplete_cylinder': (
        lambda pose: IncompleteCylinder(radius=2.0, height=3.0, cut=1.0, pose=pose),
        lambda: sample_incyl(2.0, 3.0, 1.0), lambda p: inside_incyl(p, 2, 3, 1), 4.0),
    'half_cylinder': (
        lambda pose: IncompleteCylinder(radius=1.0, height=2.0, cut=0.0, pose=pose),
        lambda: sample_incyl(1.0, 2.0, 0.0), lambda p: inside_incyl(p, 1, 2, 0), 3.0),
}


def random_pose(rng):
    """Return a random rigid pose (Eq. 2 angles in [-pi, pi], offsets in [-5, 5])."""
    return Pose.from_xyz_rpy(rng.uniform(-5, 5, 3), rng.uniform(-math.pi, math.pi, 3))


def _resolution(samples):
    """Largest nearest-neighbour gap of the samples: a bound on the sampling error."""
    d, _ = cKDTree(samples).query(samples, k=2)
    return float(d[:, 1].max())


@pytest.mark.parametrize('kind', sorted(CASES))
def test_primitive_against_dense_surface_sampling(kind):
    """Exact distance <= sampled surface distance, within the resolution; 0 inside."""
    make, sampler, member, half = CASES[kind]
    rng = np.random.default_rng(sum(map(ord, kind)))
    pose = random_pose(rng)
    obs = make(pose)
    surf = sampler()
    res = _resolution(surf)
    centre = 0.5 * (surf.min(axis=0) + surf.max(axis=0))
    body = centre + rng.uniform(-half, half, size=(3000, 3))
    d = obs.distance(pose.to_world(body))
    inside = member(body)
    assert 30 < inside.sum() < 2900, 'test points must probe both inside and outside'
    np.testing.assert_array_equal(d[inside], 0.0)
    ds, _ = cKDTree(surf).query(body[~inside])
    out = d[~inside]
    assert np.all(out > 0.0)
    assert np.all(out <= ds + 1e-9), 'exact distance larger than a sampled surface distance'
    assert np.max(ds - out) <= res, 'exact distance far below the sampled surface distance'
    # points near the surface (where sign errors would show) agree too
    near = surf[rng.choice(len(surf), 500)] + rng.normal(scale=0.05, size=(500, 3))
    dn = obs.distance(pose.to_world(near))
    inn = member(near)
    assert np.all(dn[inn] == 0.0)
    dsn, _ = cKDTree(surf).query(near[~inn])
    assert np.all(dn[~inn] <= dsn + 1e-9)
    assert np.max(dsn - dn[~inn]) <= res


@pytest.mark.parametrize('kind', sorted(CASES))
def test_rigid_motion_invariance(kind):
    """Moving point and obstacle by the same rigid motion keeps the distance."""
    make = CASES[kind][0]
    rng = np.random.default_rng(7)
    pose = random_pose(rng)
    motion = random_pose(rng)
    pts = rng.uniform(-8, 8, size=(2000, 3))
    d0 = make(pose).distance(pts)
    d1 = make(motion.compose(pose)).distance(motion.to_world(pts))
    np.testing.assert_allclose(d1, d0, atol=1e-9)
    assert np.ptp(d0) > 1.0


def test_paper_scene_loads():
    """The paper's Table 1 scene: five obstacles, four walls, start, goal, known values."""
    with_warnings = load_scene(PAPER)
    s = with_warnings
    assert [type(o).__name__ for o in s.obstacles] == [
        'Sphere', 'Cuboid', 'Cylinder', 'Cone', 'IncompleteCylinder']
    assert len(s.walls) == 4 and s.warnings == ()
    np.testing.assert_array_equal(s.start, [0, 0, 0])
    np.testing.assert_array_equal(s.goal, [20, 0, 0])
    assert s.straight_length == 7.0 and s.frame_id == 'world'
    d = s.distance(np.array([[0.0, 0.0, 0.0], [10.0, -2.0, -1.0], [0.0, 5.5, 0.0],
                             [0.0, 0.0, 10.0], [18.0, 3.0, 0.0]]))
    np.testing.assert_allclose(d, [3.0, 0.0, 0.5, 0.0, 0.0], atol=1e-12)
    # Obs4's pose (Eq. 2): the cone axis is R e_z from the apex
    cone = s.obstacles[3]
    axis = cone.pose.rotation[:, 2]
    c, sn = math.cos(math.pi / 6), math.sin(math.pi / 6)
    np.testing.assert_allclose(axis, [c * sn, sn * sn, c], atol=1e-9)


def test_fused_distance_matches_per_obstacle():
    """Scene.distance (fused, chunked) equals the min of each obstacle's own distance."""
    rng = np.random.default_rng(3)
    obs = []
    for i in range(3):
        for kind in sorted(CASES):
            obs.append(CASES[kind][0](random_pose(rng)))
    walls = (HalfSpace([0, 0, -6], [0, 0, 1]), HalfSpace([0, 7, 0], [0, -2, 0]))
    s = Scene(obstacles=tuple(obs), walls=walls, start=[0, 0, 0], straight_length=1.0,
              goal=[1, 0, 0])
    pts = rng.uniform(-9, 9, size=(20000, 3))
    by = s.distances_by_obstacle(pts)
    assert by.shape == (20000, len(obs) + 2)
    np.testing.assert_allclose(s.distance(pts), by.min(axis=1), atol=1e-12)
    assert np.mean(s.distance(pts) == 0) > 0.01
    for m in (0, 1, 17):
        np.testing.assert_allclose(s.distance(pts[:m]), by[:m].min(axis=1), atol=1e-12)
    with pytest.raises(ValueError):
        s.distance(np.zeros(3))
    with pytest.raises(ValueError):
        s.distance(np.zeros((4, 2)))


def _random_primitive(rng, kind, pose):
    """Return a primitive of ``kind`` with random sizes (0.2 to 3) at ``pose``."""
    size = rng.uniform(0.2, 3.0, 3)
    if kind == 'sphere':
        return Sphere(radius=size[0], pose=pose)
    if kind == 'cuboid':
        return Cuboid(size=tuple(size), pose=pose)
    if kind == 'cylinder':
        return Cylinder(radius=size[0], height=size[1], pose=pose)
    if kind == 'cone':
        return Cone(radius=size[0], height=size[1], pose=pose)
    return IncompleteCylinder(radius=size[0], height=size[1], cut=size[0] * rng.uniform(0, 0.95),
                              pose=pose)


@pytest.mark.slow
def test_body_boxes_hold_the_solids():
    """Each primitive's broad-phase box holds its surface samples and its inside point."""
    from mpemda_ros.scene import _cull_table
    rng = np.random.default_rng(11)
    for kind in sorted(CASES):
        for _ in range(5):
            obstacle = CASES[kind][0](random_pose(rng))
            table = _cull_table([obstacle])
            lo, hi, inside = table[0, 0, :3], -table[0, 0, 3:], table[1, 0, :3]
            world = obstacle.pose.to_world(CASES[kind][1]())
            assert np.all(world >= lo - 1e-9) and np.all(world <= hi + 1e-9), kind
            assert obstacle.distance(inside[None])[0] <= 1e-12, kind      # on or in it


def test_broad_phase_is_bit_identical_and_culls(monkeypatch):
    """
    Scene.distance with the broad phase equals it without, bit for bit.

    Random scenes of 2 to 40 primitives of every kind (so that groups are culled whole and
    in part), with and without walls; clusters of points of every width, inside and
    outside the obstacles; the truth is the evaluator without the broad phase and the
    minimum of each obstacle's own distance.  The broad phase must actually leave
    primitives out, some groups only in part.  (It runs from 2 primitives here; scenes
    turn it on from CULL_MIN_PRIMITIVES.)
    """
    from mpemda_ros import scene as scene_module
    from mpemda_ros.scene import _Evaluator
    monkeypatch.setattr(scene_module, 'CULL_MIN_PRIMITIVES', 2)
    rng = np.random.default_rng(5)
    kinds = sorted({'sphere', 'cuboid', 'cylinder', 'cone', 'incomplete_cylinder'})
    dropped = partial = 0
    for trial in range(40):
        count = int(rng.integers(2, 41))
        obs = [_random_primitive(rng, kinds[int(rng.integers(len(kinds)))],
                                 Pose.from_xyz_rpy(rng.uniform(-15, 15, 3),
                                                   rng.uniform(-math.pi, math.pi, 3)))
               for _ in range(count)]
        walls = () if trial % 3 == 0 else (HalfSpace([0, 0, -9], [0, 0, 1]),
                                           HalfSpace([0, 11, 0], [0, -1, 0]))
        s = Scene(obstacles=tuple(obs), walls=walls, start=[0, 0, 0], straight_length=1.0,
                  goal=[1, 0, 0])
        plain = _Evaluator(obs, walls, cull=False)
        assert plain.bounds is None and s._ev.bounds is not None
        for width in (0.05, 0.5, 2.0, 8.0, 40.0):
            centre = rng.uniform(-16, 16, 3) if width < 40 else np.zeros(3)
            pts = centre + rng.uniform(-width, width, (int(rng.integers(1, 600)), 3))
            got = s.distance(pts)
            np.testing.assert_array_equal(got, plain.distance(pts))
            np.testing.assert_allclose(got, s.distances_by_obstacle(pts).min(axis=1),
                                       atol=1e-12)
            hp = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
            loc = s._ev.wt @ hp.T
            walls_min = loc[s._ev.wall_start:s._ev.wall_start + len(walls)].min(axis=0) \
                if walls else None
            kept = s._ev._kept_groups(loc, walls_min)
            evaluated = sum(group[3] for group in kept)
            dropped += evaluated < count
            partial += any(not isinstance(group[2], slice) for group in kept)
    assert dropped > 20 and partial > 5, (dropped, partial)


# ---------------------------------------------------------------------------------------
# Lipschitz property (hypothesis)
# ---------------------------------------------------------------------------------------

_SCENE = load_scene(PAPER)
_coord = st.floats(-12.0, 25.0, allow_nan=False)
_point = st.tuples(_coord, _coord, _coord)


@settings(max_examples=300, deadline=None)
@given(_point, _point)
def test_lipschitz_paper_scene(p, q):
    """|d(p) - d(q)| <= |p - q| on the paper scene."""
    pts = np.array([p, q], dtype=np.float64)
    d = _SCENE.distance(pts)
    assert abs(d[0] - d[1]) <= np.linalg.norm(pts[0] - pts[1]) + 1e-9


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sorted(CASES)), _point,
       st.tuples(*[st.floats(-0.5, 0.5, allow_nan=False)] * 3))
def test_lipschitz_primitives_local(kind, p, step):
    """|d(p) - d(q)| <= |p - q| for every primitive, also for nearby points."""
    obs = CASES[kind][0](Pose.from_xyz_rpy([6.0, 1.0, 0.5], [0.3, -0.7, 1.1]))
    pts = np.array([p, np.add(p, step)], dtype=np.float64) * [0.5, 0.5, 0.5] + [3, 0, 0]
    d = obs.distance(pts)
    assert abs(d[0] - d[1]) <= np.linalg.norm(pts[0] - pts[1]) + 1e-9


# ---------------------------------------------------------------------------------------
# The paper's piecewise formulas as printed (Eq. 3 and Eq. 4-6)
# ---------------------------------------------------------------------------------------

def cone_areas(p, r, h):
    """Classify body points into the areas 4-1 .. 4-5 of Fig. 3(a)."""
    rho = np.hypot(p[:, 0], p[:, 1])
    z = p[:, 2]
    area = np.zeros(len(p), dtype=int)
    inside = inside_cone(p, r, h)
    rim = (rho > r) & (h * (z - h) + r * (rho - r) > 0)
    top = (rho <= r) & (z > h)
    apex = (r * rho + h * z < 0)
    side = ~inside & ~rim & ~top & ~apex
    area[top], area[rim], area[side], area[apex], area[inside] = 1, 2, 3, 4, 5
    assert np.all(area > 0)
    return area


def eq3(p, r, h, area):
    """Eq. 3 as printed, with area 4-1 read as z - h (paper_notes point 8)."""
    x, y, z = p.T
    rho = np.hypot(x, y)
    return np.select(
        [area == 1, area == 2, area == 3, area == 4, area == 5],
        [z - h, np.sqrt((rho - r) ** 2 + (z - h) ** 2),
         (h * rho - r * z) / math.sqrt(h * h + r * r), np.sqrt(x * x + y * y + z * z),
         np.zeros(len(p))])


def test_eq3_cone_as_printed():
    """Eq. 3 area by area agrees with the exact cone distance (each area is populated)."""
    r, h = 1.5, 4.0
    rng = np.random.default_rng(11)
    body = rng.uniform([-5, -5, -4], [5, 5, 8], size=(20000, 3))
    area = cone_areas(body, r, h)
    assert set(np.unique(area)) == {1, 2, 3, 4, 5}
    pose = random_pose(rng)
    d = Cone(radius=r, height=h, pose=pose).distance(pose.to_world(body))
    np.testing.assert_allclose(d, eq3(body, r, h, area), atol=1e-9)
    # the misprint as printed (d = h in area 4-1) does not agree
    top = area == 1
    assert not np.allclose(d[top], h)


# Table 2 (unreadable in the OCR copy), derived: k_xy5, k_a5, k_y5, k_b5, k_r5 per area.
TABLE2 = {
    1: (1, 0, 1, 0, 1),      # arc: (sqrt(x^2 + y^2) - r)^2
    2: (1, 1, 1, -1, 0),     # edge (-a, +s)
    3: (1, 1, 0, 0, 0),      # flat face x = -a
    4: (1, 1, 1, 1, 0),      # edge (-a, -s)
    5: (0, 0, 0, 0, 0),      # inside the cross-section: only the z term
}


def incyl_areas(p, r, a):
    """Classify body points into the areas 5-1 .. 5-5 of Fig. 3(b) (by x and y only)."""
    x, y = p[:, 0], p[:, 1]
    s = math.sqrt(r * r - a * a)
    inside = (np.hypot(x, y) <= r) & (x >= -a)
    area = np.zeros(len(p), dtype=int)
    upper = (s * x + a * y < 0) & (y > s)
    lower = (s * x - a * y < 0) & (y < -s)
    flat = (x < -a) & (np.abs(y) <= s)
    arc = ~inside & ~upper & ~lower & ~flat
    area[arc], area[upper], area[flat], area[lower], area[inside] = 1, 2, 3, 4, 5
    return area


def eq4(p, r, h, a, area):
    """Eq. 4 with Eq. 5 (k_z5), Eq. 6 (k_h5) and the derived Table 2, as printed."""
    x, y, z = p.T
    k = np.array([TABLE2[int(i)] for i in area], dtype=float)
    kxy, ka, ky, kb, kr = k.T
    kz = np.where(z > h, 1.0, np.where(z >= 0, 0.0, 1.0))        # Eq. 5
    kh = np.where(z > h, 1.0, 0.0)                                  # Eq. 6
    s = math.sqrt(r * r - a * a)
    d2 = (kxy * (np.sqrt((x + ka * a) ** 2 + ky * (y + kb * s) ** 2) - kr * r) ** 2
          + kz * (z - kh * h) ** 2)
    return np.sqrt(d2)


@pytest.mark.parametrize('r,h,a', [(2.0, 3.0, 1.0), (1.0, 2.0, 0.0), (1.0, 1.0, 0.9)])
def test_eq4_incomplete_cylinder_as_printed(r, h, a):
    """Eq. 4-6 with the derived k table agree with the exact form in every area."""
    rng = np.random.default_rng(5)
    body = rng.uniform([-3 * r, -3 * r, -2], [3 * r, 3 * r, h + 2], size=(20000, 3))
    area = incyl_areas(body, r, a)
    assert set(np.unique(area)) == {1, 2, 3, 4, 5}
    pose = random_pose(rng)
    d = IncompleteCylinder(radius=r, height=h, cut=a, pose=pose).distance(pose.to_world(body))
    np.testing.assert_allclose(d, eq4(body, r, h, a, area), atol=1e-9)


# ---------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------

def cube_mesh(a, b, c):
    """Return a closed box mesh (12 triangles, outward), centred at the origin."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)],
                 dtype=float) * np.array([a, b, c]) / 2
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    return v, np.array(f)


def test_cube_mesh_matches_cuboid():
    """A box as a triangle mesh gives the Cuboid primitive's distance (also inside: 0)."""
    rng = np.random.default_rng(2)
    pose = random_pose(rng)
    v, f = cube_mesh(2.0, 3.0, 1.0)
    mesh = TriangleMesh(vertices=v, faces=f, pose=pose, name='box')
    assert mesh.is_closed
    box = Cuboid(size=(2.0, 3.0, 1.0), pose=pose)
    pts = pose.to_world(rng.uniform(-3, 3, size=(4000, 3)))
    d = mesh.distance(pts)
    np.testing.assert_allclose(d, box.distance(pts), atol=1e-9)
    assert 0.02 < np.mean(d == 0) < 0.5
    # flipped faces (inward normals) give the same answer
    np.testing.assert_allclose(TriangleMesh(v, f[:, ::-1], pose).distance(pts), d, atol=1e-9)


def test_tetrahedron_against_brute_force():
    """Tetrahedron mesh vs dense sampling of its four triangles and a half-space test."""
    v = np.array([[0.0, 0.0, 0.0], [2.0, 0.2, 0.1], [0.3, 1.7, -0.2], [0.5, 0.4, 1.9]])
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    mesh = TriangleMesh(v, f)
    u, w = _grid(0, 1, 300, 0, 1, 300)
    keep = u + w <= 1
    u, w = u[keep], w[keep]
    surf = np.concatenate([v[a] + u[:, None] * (v[b] - v[a]) + w[:, None] * (v[c] - v[a])
                           for a, b, c in f])
    res = _resolution(surf)
    rng = np.random.default_rng(4)
    pts = rng.uniform(-1.5, 3.0, size=(3000, 3))
    cen = v.mean(axis=0)
    inside = np.ones(len(pts), dtype=bool)
    for tri in f:                                   # independent convex membership
        a, b, c = v[tri]
        n = np.cross(b - a, c - a)
        if n @ (cen - a) > 0:
            n = -n
        inside &= (pts - a) @ n <= 0
    d = mesh.distance(pts)
    assert 20 < inside.sum() < 2900
    np.testing.assert_array_equal(d[inside], 0.0)
    ds, _ = cKDTree(surf).query(pts[~inside])
    assert np.all(d[~inside] <= ds + 1e-9)
    assert np.max(ds - d[~inside]) <= res
    # exact vertex and edge regions: a point beyond vertex 1 along the outward direction
    p = v[1] + np.array([[3.0, 0.0, 0.0]])
    np.testing.assert_allclose(mesh.distance(p), 3.0, atol=1e-12)


def _write_stl(path, v, f):
    with open(path, 'w') as fh:
        fh.write('solid t\n')
        for tri in f:
            fh.write(' facet normal 0 0 0\n  outer loop\n')
            for i in tri:
                fh.write('   vertex %.17g %.17g %.17g\n' % tuple(v[i]))
            fh.write('  endloop\n endfacet\n')
        fh.write('endsolid t\n')


def _write_obj(path, v, f):
    with open(path, 'w') as fh:
        for p in v:
            fh.write('v %.17g %.17g %.17g\n' % tuple(p))
        for tri in f:
            fh.write('f %d/1 %d/1 %d/1\n' % tuple(tri + 1))


@pytest.mark.parametrize('ext', ['stl', 'obj', 'npz'])
def test_mesh_from_file(tmp_path, ext):
    """type: mesh with file: (relative to the scene file) loads the same box."""
    v, f = cube_mesh(2.0, 2.0, 2.0)
    sub = tmp_path / 'meshes'
    sub.mkdir()
    target = sub / f'box.{ext}'
    if ext == 'stl':
        _write_stl(target, v, f)
    elif ext == 'obj':
        _write_obj(target, v, f)
    else:
        np.savez(target, vertices=v, faces=f)
    scene_file = tmp_path / 'scene.yaml'
    scene_file.write_text(yaml.safe_dump({
        'start': [0, 0, 0], 'goal': [10, 0, 0], 'straight_length': 1.0,
        'obstacles': [{'name': 'm', 'type': 'mesh', 'file': f'meshes/box.{ext}',
                       'pose': {'xyz': [5, 0, 0], 'rpy': [0.1, 0.2, 0.3]}}]}))
    s = load_scene(str(scene_file))
    box = Cuboid(size=(2, 2, 2), pose=Pose.from_xyz_rpy([5, 0, 0], [0.1, 0.2, 0.3]))
    pts = np.random.default_rng(1).uniform([2, -3, -3], [8, 3, 3], size=(1000, 3))
    np.testing.assert_allclose(s.distance(pts), box.distance(pts), atol=1e-9)


# ---------------------------------------------------------------------------------------
# Clouds
# ---------------------------------------------------------------------------------------

def test_cloud_against_brute_force():
    """Cloud distance = brute-force nearest neighbour - inflation, clipped at 0."""
    rng = np.random.default_rng(9)
    cloud = rng.normal(size=(400, 3))
    pose = random_pose(rng)
    obs = PointCloud(cloud, inflation=0.2, pose=pose)
    pts = pose.to_world(rng.uniform(-3, 3, size=(500, 3)))
    world = pose.to_world(cloud)
    brute = np.sqrt(((pts[:, None, :] - world[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(obs.distance(pts), np.maximum(brute - 0.2, 0), atol=1e-12)
    assert np.any(obs.distance(pts) == 0) and np.any(obs.distance(pts) > 0.5)
    # voxel downsampling: fewer points, distance within one voxel diagonal
    vox = PointCloud(cloud, inflation=0.2, voxel_size=0.5, pose=pose)
    assert len(vox.world_points) < len(cloud)
    assert np.max(np.abs(vox.distance(pts) - obs.distance(pts))) <= 0.5 * math.sqrt(3)
    # empty cloud: far from everything
    assert np.all(np.isinf(PointCloud(np.zeros((0, 3))).distance(pts[:3])))


@pytest.mark.parametrize('ext', ['npy', 'xyz', 'csv'])
def test_cloud_from_file(tmp_path, ext):
    """type: cloud with file: (.npy/.xyz/.csv) in the scene, through the fused Scene."""
    rng = np.random.default_rng(8)
    cloud = rng.uniform(4, 6, size=(50, 3))
    target = tmp_path / f'c.{ext}'
    if ext == 'npy':
        np.save(target, cloud)
    elif ext == 'xyz':
        np.savetxt(target, cloud)
    else:
        np.savetxt(target, cloud, delimiter=',', header='x,y,z', comments='')
    scene_file = tmp_path / 'scene.yaml'
    scene_file.write_text(yaml.safe_dump({
        'start': [0, 0, 0], 'goal': [10, 0, 0], 'straight_length': 1.0,
        'walls': [{'point': [0, 0, -1], 'normal': [0, 0, 1]}],
        'obstacles': [{'name': 'c', 'type': 'cloud', 'file': f'c.{ext}', 'inflation': 0.1}]}))
    s = load_scene(str(scene_file))
    pts = rng.uniform(0, 10, size=(300, 3))
    brute = np.sqrt(((pts[:, None, :] - cloud[None]) ** 2).sum(-1)).min(1)
    expect = np.minimum(np.maximum(brute - 0.1, 0), pts[:, 2] + 1)
    np.testing.assert_allclose(s.distance(pts), expect, atol=1e-9)


# ---------------------------------------------------------------------------------------
# segment_distance
# ---------------------------------------------------------------------------------------

def test_segment_distance_lower_bound():
    """segment_distance is a lower bound of the dense-sampled minimum, within spacing."""
    rng = np.random.default_rng(12)
    p0 = rng.uniform([-1, -4, -3], [21, 6, 4], size=(300, 3))
    p1 = p0 + rng.normal(scale=1.5, size=(300, 3))
    p1[:5] = p0[:5]                                # degenerate segments
    for spacing in (0.02, 0.3):
        lb = _SCENE.segment_distance(p0, p1, spacing=spacing)
        t = np.linspace(0, 1, 2001)
        dense = np.array([_SCENE.distance(a + t[:, None] * (b - a)).min()
                          for a, b in zip(p0, p1)])
        assert np.all(lb <= dense + 1e-12)
        assert np.max(dense - lb) <= spacing
        assert np.max(dense - lb) > 0.0
    assert _SCENE.segment_distance(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)


# ---------------------------------------------------------------------------------------
# YAML errors, warnings and the round trip
# ---------------------------------------------------------------------------------------

def _paper_dict():
    with open(PAPER) as fh:
        return yaml.safe_load(fh)


def _obstacle(data, name):
    return next(o for o in data['obstacles'] if o['name'] == name)


def _set(name, key, value):
    def edit(d):
        _obstacle(d, name)[key] = value
    return edit


def _drop(name, key):
    def edit(d):
        del _obstacle(d, name)[key]
    return edit


def _pose(name, key, value):
    def edit(d):
        _obstacle(d, name)['pose'][key] = value
    return edit


def _wall_normal(d):
    d['walls'][2]['normal'] = [0.0, 0.0, 0.0]


def _unnamed_type(d):
    del d['obstacles'][2]['name']
    d['obstacles'][2]['type'] = 'torus'


ERRORS = [
    ('unknown type', _set('Obs3', 'type', 'torus'), ["'Obs3'", "'type'", 'torus']),
    ('unknown type, no name', _unnamed_type, ['obstacle #2', "'type'"]),
    ('missing field', _drop('Obs1', 'radius'), ["'Obs1'", "'radius'", 'missing']),
    ('negative size', _set('Obs1', 'radius', -1.5), ["'Obs1'", "'radius'", '> 0']),
    ('zero size', _set('Obs3', 'height', 0), ["'Obs3'", "'height'"]),
    ('non-finite size', _set('Obs2', 'size', [2.0, float('nan'), 2.0]), ["'Obs2'", "'size'"]),
    ('cuboid size length', _set('Obs2', 'size', [2.0, 2.0]), ["'Obs2'", "'size'", '3']),
    ('cut >= radius', _set('Obs5', 'cut', 2.0), ["'Obs5'", "'cut'", 'radius']),
    ('negative cut', _set('Obs5', 'cut', -0.5), ["'Obs5'", "'cut'"]),
    ('non-finite pose', _pose('Obs4', 'xyz', [15.0, float('inf'), -2.0]),
     ["'Obs4'", "'pose.xyz'", 'finite']),
    ('rpy length', _pose('Obs4', 'rpy', [0.0, 0.5]), ["'Obs4'", "'pose.rpy'", '3']),
    ('string size', _set('Obs1', 'radius', 'big'), ["'Obs1'", "'radius'", 'number']),
    ('zero wall normal', _wall_normal, ["wall 'wall_z_min'", "'normal'", 'zero']),
    ('unknown field', _set('Obs1', 'radus', 1.0), ["'Obs1'", "'radus'"]),
    ('start length', lambda d: d.__setitem__('start', [0, 0]), ["'start'", '3']),
    ('missing goal', lambda d: d.pop('goal'), ["'goal'", 'missing']),
]


@pytest.mark.parametrize('label,edit,needles', ERRORS, ids=[e[0] for e in ERRORS])
def test_scene_errors_name_file_obstacle_field(tmp_path, label, edit, needles):
    """Each kind of bad scene raises SceneError naming the file, obstacle and field."""
    data = _paper_dict()
    edit(data)
    path = tmp_path / 'bad_scene.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(SceneError) as err:
        load_scene(str(path))
    msg = str(err.value)
    assert str(path) in msg
    for needle in needles:
        assert needle in msg, f'{needle!r} not in {msg!r}'


def test_scene_error_top_level_and_yaml(tmp_path):
    """Non-mapping top level, broken YAML and missing files are SceneErrors naming the file."""
    path = tmp_path / 'list.yaml'
    path.write_text('- 1\n- 2\n')
    with pytest.raises(SceneError, match='list.yaml.*mapping'):
        load_scene(str(path))
    path.write_text('start: [0, 0\n')
    with pytest.raises(SceneError, match='list.yaml.*YAML'):
        load_scene(str(path))
    with pytest.raises(SceneError, match='nope.yaml'):
        load_scene(str(tmp_path / 'nope.yaml'))
    data = _paper_dict()
    data['obstacles'].append({'name': 'c', 'type': 'cloud', 'file': 'missing.npy'})
    with pytest.raises(SceneError, match=r"'c'.*'file'.*missing.npy"):
        scene_from_dict(data, source='here.yaml', base_dir=str(tmp_path))


def test_start_goal_overlap_warns():
    """Start or goal in (or touching) an obstacle is a warning, kept in scene.warnings."""
    data = _paper_dict()
    data['goal'] = [10.0, -2.0, -1.0]                      # centre of Obs1
    with pytest.warns(UserWarning, match='goal.*Obs1'):
        s = scene_from_dict(data, source='paper')
    assert len(s.warnings) == 1 and 'Obs1' in s.warnings[0]
    assert s.replace(goal=np.array([20.0, 0.0, 0.0])).warnings == ()
    data['start'] = [0.0, 0.0, -3.0]                       # on the wall z = -3
    with pytest.warns(UserWarning) as record:
        s = scene_from_dict(data)
    assert len(s.warnings) == 2 and len(record) == 2
    assert any('start' in str(r.message) and 'wall_z_min' in str(r.message) for r in record)


def test_round_trip(tmp_path):
    """scene_to_dict -> YAML -> load_scene reproduces every distance (mesh, cloud too)."""
    data = _paper_dict()
    v, f = cube_mesh(1.0, 1.0, 1.0)
    data['obstacles'].append({'name': 'box', 'type': 'mesh', 'vertices': v.tolist(),
                              'faces': f.tolist(), 'pose': {'xyz': [5, 3, 1],
                                                            'rpy': [0.3, 1.2, -2]}})
    data['obstacles'].append({'name': 'pc', 'type': 'cloud', 'points': [[3, -2, 0], [3, -2, 1]],
                              'inflation': 0.3, 'voxel_size': 0.1})
    s = scene_from_dict(data)
    path = tmp_path / 'rt.yaml'
    path.write_text(yaml.safe_dump(scene_to_dict(s)))
    s2 = load_scene(str(path))
    pts = np.random.default_rng(0).uniform([-2, -4, -3], [22, 6, 4], size=(5000, 3))
    np.testing.assert_allclose(s2.distance(pts), s.distance(pts), atol=1e-9)
    assert [o.name for o in s2.obstacles] == [o.name for o in s.obstacles]
    assert [w.name for w in s2.walls] == [w.name for w in s.walls]


def test_pose_eq2_and_quaternion():
    """from_xyz_rpy is Trans Rot(Z) Rot(Y) Rot(X); quaternions, inverse and rpy round trip."""
    rx, ry, rz = 0.3, -0.4, 1.2
    p = Pose.from_xyz_rpy([1, 2, 3], [rx, ry, rz])
    cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    np.testing.assert_allclose(p.rotation, rot_z @ rot_y @ rot_x, atol=1e-12)
    np.testing.assert_allclose(p.to_rpy(), [rx, ry, rz], atol=1e-12)
    q = Pose.from_xyz_quat([1, 2, 3], [0, 0, math.sin(0.6), math.cos(0.6)])
    np.testing.assert_allclose(q.matrix, Pose.from_xyz_rpy([1, 2, 3], [0, 0, 1.2]).matrix,
                               atol=1e-12)
    pts = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(p.to_body(p.to_world(pts)), pts, atol=1e-12)
    np.testing.assert_allclose(p.compose(p.inverse()).matrix, np.eye(4), atol=1e-12)
    for bad in ([0, 0, 0, 0], [0, 0, float('nan'), 1]):
        with pytest.raises(ValueError):
            Pose.from_xyz_quat([0, 0, 0], bad)
    with pytest.raises(ValueError):
        IncompleteCylinder(radius=1.0, height=1.0, cut=1.0)


def uv_sphere_mesh(r, n):
    """Return a closed UV-sphere mesh of about 2 n^2 triangles (independent of the library)."""
    th = np.linspace(0, math.pi, n + 1)[1:-1]
    ph = np.linspace(0, 2 * math.pi, 2 * n, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing='ij')
    v = np.concatenate([[[0, 0, r]], np.stack([r * np.sin(t) * np.cos(p), r * np.sin(t)
                        * np.sin(p), r * np.cos(t)], -1).reshape(-1, 3), [[0, 0, -r]]])
    m = 2 * n
    idx = lambda i, j: 1 + i * m + (j % m)            # noqa: E731
    f = [[0, idx(0, j), idx(0, j + 1)] for j in range(m)]
    for i in range(n - 2):
        for j in range(m):
            f += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)],
                  [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    last = len(v) - 1
    f += [[last, idx(n - 2, j + 1), idx(n - 2, j)] for j in range(m)]
    return v, np.array(f)


def test_large_mesh_tree_prefilter_is_exact(monkeypatch):
    """The KD-tree prefilter of big meshes gives the all-pairs distances exactly."""
    import mpemda_ros.scene as scene_mod
    v, f = uv_sphere_mesh(2.0, 24)
    assert len(f) > scene_mod.MESH_TREE_MIN
    pose = Pose.from_xyz_rpy([1, -2, 3], [0.4, 0.5, 0.6])
    mesh = TriangleMesh(v, f, pose)
    assert mesh.is_closed
    rng = np.random.default_rng(6)
    pts = pose.to_world(np.concatenate([rng.uniform(-5, 5, size=(1500, 3)),
                                        v[rng.choice(len(v), 300)] * 1.01]))
    fast = mesh.surface_distance(pts)
    monkeypatch.setattr(scene_mod, 'MESH_TREE_MIN', 10 ** 9)
    brute = mesh.surface_distance(pts)
    np.testing.assert_allclose(fast, brute, atol=1e-12)
    # against the sphere it approximates: inscribed polyhedron, chord error < 2 r (pi/n)^2
    d = mesh.distance(pts)
    ds = Sphere(radius=2.0, pose=pose).distance(pts)
    assert np.all(np.abs(d - ds) <= 2.0 * (math.pi / 24) ** 2)
    assert np.mean(d == 0) > 0.01


@settings(max_examples=100, deadline=None)
@given(_point, st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 3))
def test_lipschitz_mesh_and_cloud(p, step):
    """Meshes and clouds are 1-Lipschitz too (inside, outside and across the surface)."""
    v, f = cube_mesh(2.0, 1.0, 3.0)
    pose = Pose.from_xyz_rpy([5.0, 0.0, 1.0], [0.2, 0.4, -0.3])
    cloud = PointCloud(np.random.default_rng(0).normal(size=(50, 3)) + 5.0, inflation=0.3)
    pts = np.array([p, np.add(p, step)], dtype=np.float64) * 0.4 + [3.0, 0.0, 0.0]
    for obs in (TriangleMesh(v, f, pose), cloud):
        d = obs.distance(pts)
        assert abs(d[0] - d[1]) <= np.linalg.norm(pts[0] - pts[1]) + 1e-9


@pytest.mark.parametrize('make', [
    lambda: Sphere(radius=0.0), lambda: Sphere(radius=float('nan')),
    lambda: Cuboid(size=(1.0, -1.0, 1.0)), lambda: Cuboid(size=(1.0, 1.0)),
    lambda: Cylinder(radius=1.0, height=float('inf')), lambda: Cone(radius=-1.0, height=1.0),
    lambda: IncompleteCylinder(radius=1.0, height=1.0, cut=-0.1),
    lambda: HalfSpace([0, 0, 0], [0, 0, 0]), lambda: PointCloud(np.zeros((3, 2))),
    lambda: PointCloud(np.zeros((3, 3)), inflation=-1.0),
    lambda: TriangleMesh(np.zeros((4, 3)), np.array([[0, 1, 7]])),
    lambda: Pose(np.diag([1.0, 1.0, -1.0, 1.0])),
])
def test_constructors_validate(make):
    """Direct construction refuses bad sizes, normals, shapes and improper rotations."""
    with pytest.raises(ValueError):
        make()


def test_large_batches_equal_small_ones():
    """
    Scene.distance evaluates big batches in chunks (serial BLAS): same values.

    To rounding: the matrix product is not bit-identical across batch sizes.
    """
    scene = load_scene(PAPER)
    points = np.random.default_rng(5).uniform(-5.0, 22.0, (20000, 3))
    small = np.concatenate([scene.distance(points[i:i + 97])
                            for i in range(0, len(points), 97)])
    assert np.allclose(scene.distance(points), small, rtol=0.0, atol=1e-12)

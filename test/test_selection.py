"""Selection ranges: Eq. 9-17 and Table 3 agree with each other and with geometry."""

import math

from hypothesis import given, settings, strategies as st
from mpemda_ros import selection
from mpemda_ros.planners.mpemda.search import patch_local, REFINE_CANDIDATES, REFINE_ROUNDS
import numpy as np
import pytest

PSI = math.radians(40.0)
L = 2.0


def test_eq9_gives_42_5_degrees():
    assert math.degrees(selection.joint_deflection_bound(PSI)) == pytest.approx(42.5, abs=0.01)


@pytest.mark.parametrize('n', [1, 3, 5, 7, 9])
def test_eq12_odd_agrees_with_eq14(n):
    assert selection.small_link_length_by_sum(n, PSI, L) == pytest.approx(
        selection.small_link_length(n, PSI, L), rel=1e-12)


@pytest.mark.parametrize('n', [2, 4, 6, 8])
def test_eq13_needs_the_factor_two(n):
    corrected = selection.small_link_length_by_sum(n, PSI, L)
    printed = selection.small_link_length_by_sum(n, PSI, L, as_printed=True)
    assert corrected == pytest.approx(selection.small_link_length(n, PSI, L), rel=1e-12)
    assert printed == pytest.approx(2.0 * corrected, rel=1e-12)


@pytest.mark.parametrize('n', [1, 2, 3, 4, 5])
def test_table3_columns(n):
    gamma = selection.small_link_angle(n, PSI)
    beta = selection.link_to_small_link_angle(n, PSI)
    assert gamma == pytest.approx(PSI / n)
    assert beta == pytest.approx(PSI * (n - 1) / (2 * n))
    # Eq. 10 (polygon of the link and its n small links) and Eq. 11.
    assert 2 * beta + (n - 1) * (math.pi - gamma) == pytest.approx(math.pi * (n - 1))
    assert 2 * beta + gamma == pytest.approx(PSI)
    assert selection.small_link_length(n, PSI, L) == pytest.approx(
        L * math.sin(PSI / (2 * n)) / math.sin(PSI / 2))


@given(st.floats(min_value=1.0, max_value=12.0))
@settings(max_examples=100, deadline=None)
def test_eq14_is_the_chord_of_the_small_link_polygon(n):
    """
    For integer n, n small links of length l_n turning gamma_n each span a chord L.

    For real n the same identity holds for the circular arc through them: chord of an arc of
    n small chords = 2 R sin(n gamma / 2) with R = l_n / (2 sin(gamma / 2)).
    """
    ln = selection.small_link_length(n, PSI, L)
    gamma = selection.small_link_angle(n, PSI)
    radius = ln / (2.0 * math.sin(gamma / 2.0))
    assert 2.0 * radius * math.sin(n * gamma / 2.0) == pytest.approx(L, rel=1e-12)


@pytest.mark.parametrize('n', [1, 2, 3, 4])
def test_small_links_end_on_the_link_end(n):
    """Build the polygon of Fig. 7 explicitly: first small link at beta_n, turning gamma_n."""
    ln = selection.small_link_length(n, PSI, L)
    gamma = selection.small_link_angle(n, PSI)
    beta = selection.link_to_small_link_angle(n, PSI)
    angles = beta - gamma * np.arange(n)
    end = ln * np.array([np.sum(np.cos(angles)), np.sum(np.sin(angles))])
    assert end == pytest.approx([L, 0.0], abs=1e-12)


def test_first_point_and_eq17():
    for n in (1.0, 1.5, 1.9, 2.9, 4.0):
        first = selection.first_point_angle(n, PSI)
        assert first == pytest.approx(2 * PSI / (n + 1))
        # Eq. 17 with no small link before (n_w = 1) gives the first-point angle.
        assert selection.variable_step_angle(1.0, 0.0, n, PSI) == pytest.approx(first)
        # Equal steps in Eq. 17 give back gamma_n of ES.
        assert selection.variable_step_angle(n, PSI / n, n, PSI) == pytest.approx(PSI / n)
        # Eq. 15 itself.
        g = selection.variable_step_angle(2.0, PSI / 2.0, n, PSI)
        assert (2.0 - 1) / 2 * PSI / 2 + g + (n - 1) / 2 * g == pytest.approx(PSI)


def test_invalid_n_is_refused():
    for bad in (0.5, float('nan'), -1.0):
        with pytest.raises(ValueError):
            selection.small_link_length(bad, PSI, L)
    with pytest.raises(ValueError):
        selection.small_link_length_by_sum(1.5, PSI, L)


@given(st.floats(0.05, math.pi), st.integers(10, 400),
       st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)))
@settings(max_examples=100, deadline=None)
def test_cap_directions_stay_inside_the_cap(half_angle, count, axis):
    axis = np.array(axis)
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    dirs = selection.cap_directions(axis, half_angle, count)
    unit = axis / np.linalg.norm(axis)
    assert dirs.shape == (count + 1, 3)
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.all(dirs @ unit >= math.cos(half_angle) - 1e-9)
    assert np.allclose(dirs[0], unit)


def test_cap_directions_cover_the_cap_evenly():
    """Every direction of the cap is close to some candidate (covering radius)."""
    half = math.radians(20.0)
    dirs = selection.cap_directions([1, 0, 0], half, 240)
    rng = np.random.default_rng(1)
    probe = selection.cap_directions([1, 0, 0], half, 5000)[rng.permutation(5001)[:500]]
    worst = np.max(np.min(np.arccos(np.clip(probe @ dirs.T, -1, 1)), axis=1))
    area = 2 * math.pi * (1 - math.cos(half))
    assert worst < 2.0 * math.sqrt(area / 240)


@pytest.mark.parametrize('half', [math.radians(20.0), 0.7, math.pi])
def test_refinement_patches_cover_the_grid_cell_of_a_candidate(half):
    """
    The first refinement patch reaches every direction whose nearest candidate is +Z.

    So refining about the best grid candidate searches its whole Voronoi cell; the patches
    are unit directions about +Z, each round a third of the radius of the last.
    """
    count = 240
    patches = patch_local(half, count).reshape(REFINE_ROUNDS, REFINE_CANDIDATES, 3)
    assert np.allclose(np.linalg.norm(patches, axis=2), 1.0)
    reach = np.arccos(np.clip(patches[..., 2], -1.0, 1.0)).max(axis=1)
    assert np.allclose(reach[1:] * 3.0, reach[:-1], rtol=0.05)
    # The grid's covering radius, measured: the farthest direction of the cap from its
    # nearest candidate.
    grid = selection.cap_local(half, count)
    probe = selection.cap_local(half, 20000)
    worst = np.max(np.min(np.arccos(np.clip(probe @ grid.T, -1.0, 1.0)), axis=1))
    assert reach[0] >= worst

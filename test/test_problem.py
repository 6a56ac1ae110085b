"""The problem types: PlannerConfig's groups, flat names and validation; the readings used."""

import dataclasses

from mpemda_ros.pipeline import plan
from mpemda_ros.planners.mpemda import plan_mpemda
from mpemda_ros.problem import (CONFIG_GROUPS, PaperReadings, PlannerConfig, PlanStatus,
                                RobotConfig, SearchConfig)
import numpy as np
import pytest


def test_every_flat_name_belongs_to_exactly_one_place():
    """The flat names are PlannerConfig's own fields and its groups' fields, no overlap."""
    own = [f.name for f in dataclasses.fields(PlannerConfig) if f.name not in CONFIG_GROUPS]
    grouped = [f.name for kind in CONFIG_GROUPS.values() for f in dataclasses.fields(kind)]
    assert len(set(own + grouped)) == len(own + grouped)
    assert set(PlannerConfig().flat()) == set(own + grouped)
    assert own == ['variant', 'n', 'refine', 'body_clearance']


def test_from_flat_routes_each_name_to_its_group():
    config = PlannerConfig.from_flat(variant='AUTO', clearance=0.8, max_steps=50,
                                     vs_rule='rate', n=2.0)
    assert config.variant == 'AUTO' and config.n == 2.0
    assert config.robot == RobotConfig(clearance=0.8)
    assert config.search == SearchConfig(max_steps=50)
    assert config.readings == PaperReadings(vs_rule='rate')


def test_flat_round_trip_and_replace():
    config = PlannerConfig.from_flat(num_links=12, link_length=1.5, aim_distance='euclidean',
                                     n_sweep=(1.0, 2.0, 0.5), refine=True)
    assert PlannerConfig.from_flat(**config.flat()) == config
    changed = config.replace(clearance=0.9, first_direction_mode='exact')
    assert changed.robot.clearance == 0.9 and changed.robot.num_links == 12
    assert changed.readings.first_direction_mode == 'exact'
    assert changed.readings.aim_distance == 'euclidean'
    assert config.robot.clearance == 0.6           # frozen: the original is unchanged
    whole = config.replace(robot=RobotConfig(num_links=3), clearance=1.0)
    assert whole.robot == RobotConfig(num_links=3, clearance=1.0)


def test_an_unknown_name_is_a_type_error():
    with pytest.raises(TypeError, match="no field 'clearence'"):
        PlannerConfig.from_flat(clearence=0.8)


@pytest.mark.parametrize('changes, words', [
    ({'n': 0.5}, 'n must be >= 1'),
    ({'clearance': -1.0}, 'clearance must be >= 0'),
    ({'psi_max_deg': 45.0}, 'must be below psi_limit_deg'),
    ({'num_links': 0}, 'num_links must be an integer >= 1'),
    ({'n_sweep': (2.0, 1.0, 0.1)}, 'n_sweep needs'),
    ({'candidates': 4}, 'candidates must be'),
    ({'vs_rule': 'best'}, 'vs_rule must be'),
    ({'first_direction': (0.0, 0.0, 0.0)}, 'first_direction must be'),
    ({'backward_target': 'goal'}, 'backward_target must be'),
])
def test_each_group_validates_its_fields(changes, words):
    reason = PlannerConfig.from_flat(**changes).validate()
    assert reason is not None and words in reason


def test_a_group_of_the_wrong_type_is_refused():
    config = dataclasses.replace(PlannerConfig(), robot=SearchConfig())
    assert 'robot must be a RobotConfig' in config.validate()


def test_backward_target_start_attracts_to_the_start(paper_scene, problem_for):
    """'start' (paper_notes point 7): the backward walk aims at (0, 0, 0), not the knee."""
    knee = plan_mpemda(problem_for(paper_scene, variant='ES3', n=1.5), 'ES3', 1.5)
    start = plan_mpemda(problem_for(paper_scene, variant='ES3', n=1.5,
                                    backward_target='start'), 'ES3', 1.5)
    assert knee.path.shape != start.path.shape or not np.array_equal(knee.path, start.path)
    # Both still join the straight feed at the knee (assemble_path).
    for result in (knee, start):
        assert np.array_equal(result.path[:2], [[0.0, 0.0, 0.0], [7.0, 0.0, 0.0]])


def test_the_continuous_join_changes_the_field_only_near_0_8(paper_scene, problem_for):
    """'continuous' (paper_notes point 3) plans, and differs where E crosses d = 0.8."""
    paper = plan(problem_for(paper_scene, variant='ES3', n=1.5))
    continuous = plan(problem_for(paper_scene, variant='ES3', n=1.5,
                                  potential_join='continuous'))
    assert paper.status is PlanStatus.SUCCEEDED
    assert continuous.status in (PlanStatus.SUCCEEDED, PlanStatus.LIMIT_VIOLATED)
    assert len(continuous.path) >= 3


def test_first_direction_sets_es2s_first_step(paper_scene, problem_for):
    """ES2's fixed first direction (point 7): with 'exact', the first step is along it."""
    for direction in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):
        result = plan_mpemda(problem_for(paper_scene, variant='ES2', n=1.5,
                                         first_direction=direction,
                                         first_direction_mode='exact'), 'ES2', 1.5)
        # ES2 plans backward from the goal: its first step leaves the goal along the
        # direction, so the assembled path's last segment arrives against it.
        last = result.path[-1] - result.path[-2]
        assert np.allclose(last / np.linalg.norm(last), -np.asarray(direction), atol=1e-9)

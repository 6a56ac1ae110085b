"""mpemda-plan: JSON output, motion, report and plots, and errors."""

import json
import os

from mpemda_ros import cli
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, 'config', 'paper_scene.yaml')


def run(capsys, *args):
    code = cli.main(['--scene', PAPER] + list(args))
    return code, capsys.readouterr()


def test_json_object(capsys):
    code, out = run(capsys, '--variant', 'ES3', '--n', '1.5', '--json')
    data = json.loads(out.out)
    assert code == 0 and data['status'] == 'SUCCEEDED'
    assert data['variant'] == 'ES3' and data['n'] == 1.5
    assert set(data['metrics']) >= {'P_long', 'max_psi_deg', 'min_d_obs', 'J', 'J100',
                                    'feasible'}
    path = np.array(data['path'])
    assert np.allclose(path[0], [0, 0, 0]) and np.allclose(path[-1], [20, 0, 0])
    length = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
    assert data['metrics']['P_long'] == pytest.approx(length)
    assert data['metrics']['J100'] == pytest.approx(100 * data['metrics']['J'])
    assert data['planning_ms'] > 0


def test_json_motion(capsys):
    code, out = run(capsys, '--variant', 'ES3', '--json', '--motion', '--feed-speed', '0.25')
    motion = json.loads(out.out)['motion']
    names = motion['joint_names']
    assert names[:3] == ['base_feed', 'link1_yaw', 'link1_pitch'] and len(names) == 17
    positions = np.array(motion['positions'])
    times = np.array(motion['time_from_start'])
    assert positions.shape == (len(times), 17)
    assert np.all(np.diff(times) > 0)
    # Timed by the feed speed: base_feed travels feed_speed metres per second.
    assert (positions[-1, 0] - positions[0, 0]) / (times[-1] - times[0]) == \
        pytest.approx(0.25, rel=1e-6)
    assert np.array(motion['joint_points']).shape == (len(times), 9, 3)
    assert np.array(motion['cable_displacements']).shape == (len(times), 8, 3)
    assert motion['max_psi_deg'] < 42.5 and motion['min_body_clearance'] > 0.0


def test_sweep_keeps_the_best_feasible(capsys):
    code, out = run(capsys, '--variant', 'ES3', '--sweep', '--json')
    data = json.loads(out.out)
    single = json.loads(run(capsys, '--variant', 'ES3', '--n', '1.5', '--json')[1].out)
    assert data['metrics']['feasible']
    assert data['metrics']['J'] >= single['metrics']['J']


@pytest.mark.slow
def test_report_lists_ten_algorithms_beside_the_paper(capsys):
    code, out = run(capsys, '--report')
    lines = [line for line in out.out.splitlines() if line.startswith('| ')]
    names = [line.split('|')[1].strip() for line in lines[1:]]
    assert names == ['APF1', 'APF2', 'APF3', 'APF4', 'ES1', 'VS1', 'ES2', 'VS2', 'ES3', 'VS3']
    assert '74.84' in out.out and 'best MPE-MDA' in out.out


def test_plot_writes_an_image(capsys, tmp_path):
    pytest.importorskip('matplotlib')
    target = tmp_path / 'paths.png'
    code, out = run(capsys, '--variant', 'ES3', '--plot', str(target))
    assert code == 0 and target.stat().st_size > 10000
    assert target.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_bad_scene_is_refused_with_its_name(capsys, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('start: [0, 0, 0]\nstraight_length: 7\ngoal: [20, 0, 0]\n'
                   'obstacles:\n  - {name: B, type: sphere, radius: -1, '
                   'pose: {xyz: [1, 2, 3], rpy: [0, 0, 0]}}\n')
    code = cli.main(['--scene', str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and 'bad.yaml' in err and "'B'" in err and 'radius' in err


def test_infeasible_exit_code(capsys):
    code, out = run(capsys, '--variant', 'ES3', '--clearance', '3.0')
    assert code == 1 and not out.out.startswith('SUCCEEDED')


def test_refine_reports_before_and_after(capsys):
    code, out = run(capsys, '--variant', 'ES3', '--refine', '--json')
    data = json.loads(out.out)
    refine = data['refine']
    assert code == 0 and refine['J_after'] >= refine['J_before'] > 0
    assert data['metrics']['J100'] == pytest.approx(refine['J_after'])
    assert refine['refine_ms'] > 0

"""The ament layout that `ros2 run` relies on, from a real `colcon build` in a temp workspace."""
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from pd_teleop.experiment import ExperimentConfig

ROOT = Path(__file__).resolve().parents[1]
CONSOLE_SCRIPTS = ['controller', 'sim_device', 'phantom_device', 'demo', 'recorder',
                   'plot_session', 'experiment']


def colcon():
    exe = Path(sys.executable).with_name('colcon')
    return str(exe) if exe.exists() else shutil.which('colcon')


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    if colcon() is None:
        pytest.fail('colcon is not installed (it is in requirements.txt)')
    ws = tmp_path_factory.mktemp('ws')
    shutil.copytree(ROOT, ws / 'src' / 'pd_teleop', ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'runs', '__pycache__', '*.egg-info'))
    out = subprocess.run([colcon(), 'build', '--base-paths', 'src'], cwd=ws,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return ws / 'install'


def test_console_scripts_where_ros2_run_looks(workspace):
    for name in CONSOLE_SCRIPTS:
        script = workspace / 'pd_teleop' / 'lib' / 'pd_teleop' / name
        assert script.is_file() and os.access(script, os.X_OK), script


def test_share_layout(workspace):
    share = workspace / 'pd_teleop' / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'pd_teleop').is_file()
    pkg = share / 'pd_teleop'
    assert (pkg / 'package.xml').is_file()
    for rel in ('config/local.yaml', 'config/remote.yaml',
                'urdf/phantom_premium_1_5.urdf', 'urdf/phantom_premium_1_5_high_force.urdf',
                'models/scene_local.xml', 'models/scene_remote.xml',
                'models/phantom_premium_1_5.xml', 'models/phantom_premium_1_5_high_force.xml'):
        assert (pkg / rel).is_file(), rel


def test_installed_package_finds_its_data_through_the_ament_index(workspace):
    prefix = workspace / 'pd_teleop'
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site))
    code = ('from pd_teleop.resources import data_path; import pd_teleop; '
            "print(data_path('urdf', 'phantom_premium_1_5.urdf')); print(pd_teleop.__file__)")
    out = subprocess.run([sys.executable, '-c', code], env=env, cwd=workspace,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    urdf, module = out.stdout.split()
    assert urdf.startswith(str(prefix / 'share' / 'pd_teleop'))
    assert module.startswith(str(site))


def test_installed_experiment_runs(workspace):
    prefix = workspace / 'pd_teleop'
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site))
    out = subprocess.run([sys.executable, str(prefix / 'lib' / 'pd_teleop' / 'experiment'),
                          '--out', str(workspace / 'run'), '--t-end', '0.5', '--no-human'],
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert (workspace / 'run' / 'summary.json').is_file()


def test_package_xml_declares_run_and_test_dependencies():
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.find('export/build_type').text == 'ament_python'
    deps = {e.text for e in root if e.tag.endswith('depend')}
    for dep in ('rclpy', 'geometry_msgs', 'sensor_msgs', 'std_srvs', 'ament_index_python',
                'python3-numpy', 'pinocchio', 'python3-pytest'):
        assert dep in deps, dep


def test_config_files_hold_the_papers_gains():
    cfg = ExperimentConfig()
    for site, (k, d) in (('local', (cfg.k_l, cfg.d_l)), ('remote', (cfg.k_r, cfg.d_r))):
        params = yaml.safe_load((ROOT / 'config' / f'{site}.yaml').read_text())
        p = params[f'/{site}/controller']['ros__parameters']
        assert (p['role'], p['k'], p['d']) == (site, k, d)
        assert p['Lambda'] == [cfg.Lambda] * 7


def test_readme_documents_every_node_parameter_topic_and_service():
    from pd_teleop.ros.rows import sim_rows
    from pd_teleop.nodes.controller import live_rows, structural_rows
    from pd_teleop.nodes.sim_device import driver_rows
    readme = (ROOT / 'README.md').read_text()
    readme += ''.join(p.read_text() for p in sorted((ROOT / 'docs').glob('*.md')))  # its pages
    rows = (structural_rows('local') + live_rows('local', [1.0] * 6) + sim_rows('local')
            + driver_rows())
    for name in ['role'] + [r.name for r in rows]:
        assert f'| `{name}` |' in readme, name
    for name in CONSOLE_SCRIPTS:
        assert f'| `{name}` |' in readme, name
    for topic in ('`pose`', '`~/pose_error`', '`~/velocity_estimate`', '`~/joint_state`',
                  '`~/energy`', '`/diagnostics`', '`human_wrench`', '`joint_states`',
                  '`effort_command`', '`~/engage`'):
        assert f'| {topic}' in readme, topic
    for command in ('colcon build', 'ros2 run pd_teleop controller --ros-args',
                    '--params-file', 'ros2 param set /local/controller k 25.0'):
        assert command in readme, command

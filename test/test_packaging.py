"""The ament layout that `ros2 run` relies on, from a real `colcon build` in a temp workspace."""
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml


ROOT = Path(__file__).resolve().parents[1]
CONSOLE_SCRIPTS = ['controller', 'sim_device', 'phantom_device', 'demo', 'recorder',
                   'plot_session', 'experiment', 'stability_map', 'sweep', 'viewer']
#: what the launch files, RViz and Foxglove read from share/pd_teleop
VIEW_FILES = ('launch/site.launch.py', 'launch/teleop.launch.py', 'rviz/teleop.rviz',
              'config/foxglove_layout.json')


def colcon():
    exe = Path(sys.executable).with_name('colcon')
    return str(exe) if exe.exists() else shutil.which('colcon')


#: the build command of docs/install.md, run as written from the workspace folder
BUILD = ['build', '--packages-select', 'pd_teleop']


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    if colcon() is None:
        pytest.fail('colcon is not installed (it is in requirements.txt)')
    ws = tmp_path_factory.mktemp('ws')
    shutil.copytree(ROOT, ws / 'src' / 'pd_teleop', ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'runs', '__pycache__', '*.egg-info'))
    out = subprocess.run([colcon()] + BUILD, cwd=ws, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return ws / 'install'


def sourced(workspace, command):
    """Run ``command`` in bash after ``source install/setup.bash`` (docs/install.md), from the
    workspace folder, with this interpreter's folder first on PATH and no ament path yet."""
    env = {k: v for k, v in os.environ.items()
           if k not in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'PYTHONPATH')}
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env.get('PATH', '')
    return subprocess.run(['bash', '-c', f'source install/setup.bash && {command}'],
                          cwd=workspace.parent, env=env, capture_output=True, text=True,
                          timeout=120)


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
                'models/phantom_premium_1_5.xml', 'models/phantom_premium_1_5_high_force.xml',
                *VIEW_FILES):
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


def test_a_sourced_workspace_exposes_the_package_its_data_and_the_messages(workspace):
    prefix = workspace / 'pd_teleop'
    code = ('import os; from ament_index_python.packages import get_package_share_directory; '
            "print(os.environ['AMENT_PREFIX_PATH']); print(get_package_share_directory('pd_teleop')); "
            'import std_srvs.srv, geometry_msgs.msg, sensor_msgs.msg, diagnostic_msgs.msg; '
            'from std_srvs.srv import SetBool; print(SetBool.__module__)')
    out = sourced(workspace, f'python -c "{code}"')
    assert out.returncode == 0, out.stdout + out.stderr
    ament_path, share, module = out.stdout.split()
    assert str(prefix) in ament_path.split(os.pathsep)
    assert share == str(prefix / 'share' / 'pd_teleop')
    assert (Path(share) / 'config' / 'local.yaml').is_file()
    assert module.startswith('std_srvs.srv')


def test_a_sourced_workspace_keeps_the_underlay_it_was_built_on(tmp_path):
    """Built with an underlay sourced (as /opt/ros/jazzy is in docs/install.md), the
    workspace's install/setup.bash sources it again: its packages stay on the ament path."""
    under = tmp_path / 'underlay'
    under.mkdir()
    script = (f'export AMENT_PREFIX_PATH="{under}${{AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}}"\n'
              'export PD_TELEOP_TEST_UNDERLAY=sourced\n')
    for name in ('setup.bash', 'local_setup.bash', 'setup.sh', 'local_setup.sh'):
        (under / name).write_text(script)
    ws = tmp_path / 'ws'
    shutil.copytree(ROOT, ws / 'src' / 'pd_teleop', ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'runs', '__pycache__', '*.egg-info', 'docs'))
    env = {k: v for k, v in os.environ.items() if k not in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH')}
    build = subprocess.run(['bash', '-c', f'source {under}/setup.bash && {colcon()} ' + ' '.join(BUILD)],
                           cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    out = sourced(ws / 'install', 'echo "$AMENT_PREFIX_PATH $PD_TELEOP_TEST_UNDERLAY"')
    assert out.returncode == 0, out.stderr
    ament_path, marker = out.stdout.split()
    assert marker == 'sourced'
    assert ament_path.split(os.pathsep) == [str(ws / 'install' / 'pd_teleop'), str(under)]


@pytest.mark.parametrize('program', ['experiment', 'plot_session', 'demo', 'recorder'])
def test_the_installed_programs_start_in_a_sourced_workspace(workspace, program):
    """What ``ros2 run pd_teleop <program> --help`` runs: the script under lib/pd_teleop."""
    out = sourced(workspace, f'install/pd_teleop/lib/pd_teleop/{program} --help')
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith('usage:'), out.stdout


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


def test_config_files_hold_the_shipped_gains():
    """config/*.yaml hold the shipped gains per axis of defaults.py (the controller's defaults
    too)."""
    from pd_teleop.defaults import SHIPPED_GAINS, SHIPPED_LAMBDA
    from pd_teleop.site_params import controller_table
    for site in ('local', 'remote'):
        gains = dict(SHIPPED_GAINS[site])
        assert set(gains) == {'k_p', 'k_o', 'd_p', 'd_o'}
        params = yaml.safe_load((ROOT / 'config' / f'{site}.yaml').read_text())
        p = params[f'/{site}/controller']['ros__parameters']
        assert p['role'] == site and {g: p[g] for g in gains} == gains
        assert p['Lambda'] == [SHIPPED_LAMBDA] * 7
        rows = {n: r.default for n, r in controller_table(site, [1.0] * 6).rows.items()}
        assert {g: rows[g] for g in gains} == gains and rows['Lambda'] == (SHIPPED_LAMBDA,) * 7


def test_docs_document_every_node_parameter_topic_and_service():
    """docs/nodes.md names every executable, parameter row, topic and service; the README
    names every executable; docs/install.md gives the commands of the ROS-native path.
    (test_docs.py checks the tables' content against the rows and the live nodes.)"""
    from pd_teleop.nodes.phantom_device import phantom_device_table
    from pd_teleop.nodes.sim_device import sim_device_table
    from pd_teleop.nodes.viewer import viewer_table
    from pd_teleop.site_params import controller_table
    nodes = (ROOT / 'docs' / 'nodes.md').read_text()
    readme = (ROOT / 'README.md').read_text()
    install = (ROOT / 'docs' / 'install.md').read_text()
    tables = (controller_table('local', [1.0] * 6), sim_device_table('local'),
              phantom_device_table('local'), viewer_table())
    for name in [n for t in tables for n in t.rows]:
        assert f'| `{name}` |' in nodes, name
    for name in CONSOLE_SCRIPTS:
        assert f'| `{name}` |' in nodes, name
        assert f'`{name}`' in readme, name
    for topic in ('`pose`', '`~/pose_error`', '`~/velocity_estimate`', '`~/joint_state`',
                  '`~/energy`', '`/diagnostics`', '`human_wrench`', '`joint_states`',
                  '`effort_command`', '`~/engage`'):
        assert f'| {topic}' in nodes, topic
    for command in ('colcon build --packages-select pd_teleop', 'source install/setup.bash',
                    'rosdep install --from-paths src -y --ignore-src',
                    'ros2 run pd_teleop controller --ros-args -r __ns:=/local',
                    '--params-file "$(ros2 pkg prefix --share pd_teleop)/config/local.yaml"',
                    'ros2 param set /local/controller k 25.0',
                    '.venv/bin/python -m pd_teleop.nodes.controller --ros-args'):
        assert command in install, command
    assert ' '.join(BUILD) in install


def console_scripts():
    """{name: module} of the console_scripts entries of setup.py ('name = module:function')."""
    text = (ROOT / 'setup.py').read_text()
    return dict(re.findall(r"'(\w+) = ([\w.]+):\w+'", text))


def test_every_console_script_points_at_a_module():
    scripts = console_scripts()
    assert sorted(scripts) == sorted(CONSOLE_SCRIPTS)
    for name, module in scripts.items():
        assert importlib.util.find_spec(module) is not None, f'{name} = {module}: no such module'


#: run-time imports -> rosdep key of package.xml (None: no key, named in a comment there)
ROSDEP = {'rclpy': 'rclpy', 'ament_index_python': 'ament_index_python',
          'geometry_msgs': 'geometry_msgs', 'sensor_msgs': 'sensor_msgs', 'std_msgs': 'std_msgs',
          'std_srvs': 'std_srvs', 'diagnostic_msgs': 'diagnostic_msgs',
          'rcl_interfaces': 'rcl_interfaces', 'builtin_interfaces': 'builtin_interfaces',
          'visualization_msgs': 'visualization_msgs', 'foxglove': None,
          'numpy': 'python3-numpy', 'pinocchio': 'pinocchio',
          'matplotlib': 'python3-matplotlib', 'yaml': 'python3-yaml',
          'mujoco': None, 'mcap': None, 'mcap_ros2': None}


def runtime_imports():
    """Top-level modules imported anywhere in pd_teleop/ and pd_teleop_sim/ (not stdlib)."""
    import ast
    found = set()
    for package in ('pd_teleop', 'pd_teleop_sim'):
        for path in (ROOT / package).rglob('*.py'):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    found |= {a.name.split('.')[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0:
                    found.add(node.module.split('.')[0])
    return found - set(sys.stdlib_module_names) - {'pd_teleop', 'pd_teleop_sim'}


def test_package_xml_lists_every_runtime_import():
    text = (ROOT / 'package.xml').read_text()
    root = ET.parse(ROOT / 'package.xml').getroot()
    exec_deps = {e.text for e in root if e.tag in ('exec_depend', 'depend')}
    imports = runtime_imports()
    assert {'rclpy', 'numpy', 'pinocchio', 'mujoco', 'yaml'} <= imports   # the scan works
    for module in sorted(imports):
        assert module in ROSDEP, f'{module} is imported at run time: add it to package.xml and ROSDEP'
        key = ROSDEP[module]
        if key is None:
            assert re.search(rf'<!--[^>]*\b{module}\b[^>]*-->', text, re.S), \
                f'{module} has no rosdep key: say so in a package.xml comment'
        else:
            assert key in exec_deps, f'{module}: exec_depend {key} missing from package.xml'

"""The layers as the imports draw them: math below the site core below the devices and nodes."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / 'pd_teleop'
MATH = ('quaternion', 'filter', 'limits', 'control', 'kinematics', 'phantom_model', 'defaults',
        'params', 'site_params', 'pinning', 'plausibility', 'link', 'passivity', 'guard',
        'stability', 'site', 'experiment', 'servo', 'child', 'scene')


def imported_modules(path):
    """Top-level names of every module a file imports (absolute and relative, at any depth)."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


@pytest.mark.parametrize('name', MATH)
def test_the_math_and_the_site_core_import_no_ros(name):
    """Pure modules: numpy and pinocchio, never rclpy or a message package."""
    mods = imported_modules(PKG / f'{name}.py')
    ros = {m for m in mods if m.split('.')[0] in ('rclpy', 'geometry_msgs', 'sensor_msgs',
                                                 'std_msgs', 'std_srvs', 'diagnostic_msgs',
                                                 'rcl_interfaces')
           or m.startswith('pd_teleop.ros') or m.startswith('pd_teleop.nodes')}
    assert not ros, f'{name}.py imports {sorted(ros)}'


def test_nodes_holds_only_nodes():
    """Each file of pd_teleop/nodes is an executable: a Node class and a main()."""
    for path in sorted((PKG / 'nodes').glob('*.py')):
        if path.name == '__init__.py':
            continue
        tree = ast.parse(path.read_text())
        names = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
        assert 'main' in names, f'{path.name} has no main()'
        bases = [b for n in tree.body if isinstance(n, ast.ClassDef) for b in n.bases]
        assert any(getattr(b, 'id', None) == 'Node' for b in bases), f'{path.name} has no Node class'


def test_the_hardware_path_does_not_import_the_simulation():
    """The controller and phantom_device with device:=phantom need neither MuJoCo nor
    pd_teleop_sim, also once the guard has built the linear plants of both sites' models."""
    code = ('import sys\n'
            'import pd_teleop.nodes.controller, pd_teleop.nodes.phantom_device\n'
            'import pd_teleop.devices.openhaptics, pd_teleop.ros.devices, pd_teleop.site\n'
            'import pd_teleop.ros.site_io, pd_teleop.ros.site_process\n'
            'from pd_teleop import guard\n'
            'from pd_teleop.defaults import SHIPPED_GAINS, SHIPPED_LAMBDA, URDF\n'
            'from pd_teleop.resources import data_path\n'
            'for role in ("local", "remote"):\n'
            '    guard._plant(guard.SiteModel(role, URDF[role], guard.urdf_digest(data_path("urdf", '
            'URDF[role])), **SHIPPED_GAINS[role], Lambda=[SHIPPED_LAMBDA] * 7, rate_hz=1000.0))\n'
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('pd_teleop_sim', 'mujoco', 'matplotlib')))\n")
    out = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]'


def test_only_rclpy_api_reaches_into_rclpy():
    """rclpy's private attributes and its handles' calls appear in ``ros/rclpy_api.py`` only."""
    private = ('._parameter_overrides', '._parameters', '.handle.', 'take_message(',
               '_rclpy', 'rcl_take', 'callback_group=')
    for path in sorted(PKG.rglob('*.py')):
        if path.name == 'rclpy_api.py':
            continue
        text = path.read_text()
        found = [p for p in private if p in text]
        assert not found, f'{path.relative_to(ROOT)} uses rclpy internals {found}'

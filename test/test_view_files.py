"""The files that show the arms: launch files, the RViz configuration, the Foxglove layout.

On every machine: each executable a launch file starts exists (this package's console
scripts, or another package's that package.xml declares), each file it names is installed
by setup.py; the RViz configuration and the Foxglove layout name only topics the nodes
publish, frames as ``pd_teleop.scene`` names them, and fields and keys the messages have.
Where ``launch`` and ``launch_ros`` import (a sourced ROS 2 install, or their source trees on
PYTHONPATH), the launch descriptions are built and evaluated for every argument value.
"""
import ast
import importlib.util
import json
import re
from glob import glob
from pathlib import Path

import pytest
import yaml

from pd_teleop.defaults import BASE_IN_WORLD, ROLES, URDF
from pd_teleop.ros.scene import MADE

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = sorted((ROOT / 'launch').glob('*.launch.py'))
LAYOUT = json.loads((ROOT / 'config' / 'foxglove_layout.json').read_text())


def console_scripts():
    return set(re.findall(r"'(\w+) = [\w.]+:\w+'", (ROOT / 'setup.py').read_text()))


def installed():
    """{share-relative path: source file} of what setup.py's data_files install."""
    out = {}
    for folder, patterns in re.findall(r"^ *\('share/' \+ PACKAGE \+ '/(\w+)', (.*)\),$",
                                       (ROOT / 'setup.py').read_text(), re.M):
        for pattern in re.findall(r"glob\('([^']+)'\)", patterns):
            out |= {f'{folder}/{Path(f).name}': f for f in glob(str(ROOT / pattern))}
    return out


def calls(path, name):
    """The keyword arguments (constants, names resolved to module constants) of every call of
    ``name`` in a launch file."""
    tree = ast.parse(path.read_text())
    consts = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign)
              for t in n.targets if isinstance(t, ast.Name) and isinstance(n.value, ast.Constant)}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == name:
            out.append({k.arg: k.value.value if isinstance(k.value, ast.Constant) else
                        consts.get(getattr(k.value, 'id', None)) for k in node.keywords})
    return out


@pytest.mark.parametrize('path', LAUNCH, ids=lambda p: p.name)
def test_every_executable_a_launch_file_starts_exists(path):
    deps = {e.text for e in __import__('xml.etree.ElementTree').etree.ElementTree.parse(
        ROOT / 'package.xml').getroot() if e.tag.endswith('depend')}
    nodes = calls(path, 'Node')
    assert nodes, path.name
    for node in nodes:
        if node['package'] == 'pd_teleop':
            assert node['executable'] in console_scripts(), node
        else:
            assert node['package'] in deps, f'{node["package"]} is not in package.xml'
    assert {'launch', 'launch_ros'} <= deps


@pytest.mark.parametrize('path', LAUNCH, ids=lambda p: p.name)
def test_every_file_a_launch_file_names_is_installed(path):
    """Each os.path.join(share, folder, name) of a launch file, for each role (an f-string's
    field the role, the variable ``urdf`` the role's default URDF)."""
    files = installed()
    named = []

    def text(p, role):
        if isinstance(p, ast.Constant):
            return p.value
        if isinstance(p, ast.Name):
            return {'urdf': URDF[role]}[p.id]
        return ''.join(v.value if isinstance(v, ast.Constant) else role for v in p.values)
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, 'attr', None) == 'join' and \
                getattr(node.args[0], 'id', None) == 'share':
            named += ['/'.join(text(p, role) for p in node.args[1:]) for role in ROLES]
    assert named, path.name
    for rel in named:
        assert rel in files, f'{path.name} names share/pd_teleop/{rel}, which setup.py does not install'
    assert {f'launch/{p.name}' for p in LAUNCH} | {'rviz/teleop.rviz',
                                                   'config/foxglove_layout.json'} <= set(files)


def launch_modules():
    if importlib.util.find_spec('launch') is None or importlib.util.find_spec('launch_ros') is None:
        pytest.skip('launch and launch_ros are not importable (no sourced ROS 2 install, and '
                    'their source trees are not on PYTHONPATH): the launch descriptions are not '
                    'evaluated; the files they name are checked above')
    mods = {}
    for path in LAUNCH:
        spec = importlib.util.spec_from_file_location(path.stem.replace('.', '_'), path)
        mods[path.name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mods[path.name])
        mods[path.name].get_package_share_directory = lambda pkg: str(ROOT)   # the share layout
    return mods


def evaluate(function, args):
    from launch import LaunchContext
    context = LaunchContext()
    context.launch_configurations.update(args)
    return context, function(context)


@pytest.mark.parametrize('device', ['mujoco', 'topic'])
@pytest.mark.parametrize('rsp', ['true', 'false'])
@pytest.mark.parametrize('role', ROLES)
def test_the_site_launch_description(role, rsp, device):
    mod = launch_modules()['site.launch.py']
    from launch.utilities import perform_substitutions
    described = mod.generate_launch_description()
    assert {a.name for a in described.entities[:-1]} == set(mod.ARGUMENTS)
    context, nodes = evaluate(mod.site, dict(mod.ARGUMENTS, role=role, device=device,
                                             robot_state_publisher=rsp))
    want = [('pd_teleop', 'controller')] + [('pd_teleop', 'sim_device')] * (device == 'topic') \
        + [('robot_state_publisher', 'robot_state_publisher'),
           ('tf2_ros', 'static_transform_publisher')] * (rsp == 'true')
    assert [(n.node_package, n.node_executable) for n in nodes] == want
    if rsp == 'true':
        args = [perform_substitutions(context, c) for c in nodes[-1].cmd[1:]]
        assert args[:10] == ['--x', str(BASE_IN_WORLD[role][0]), '--y', str(BASE_IN_WORLD[role][1]),
                             '--z', str(BASE_IN_WORLD[role][2]), '--frame-id', 'world',
                             '--child-frame-id', f'{role}/base_link']
    with pytest.raises(ValueError, match='role must be one of'):
        evaluate(mod.site, dict(mod.ARGUMENTS, role='left'))


def test_the_teleop_launch_description():
    mod = launch_modules()['teleop.launch.py']
    _, out = evaluate(mod.teleop, dict(mod.ARGUMENTS, rviz='true'))
    includes = [e for e in out if type(e).__name__ == 'IncludeLaunchDescription']
    assert len(includes) == 2
    assert [(n.node_package, n.node_executable) for n in out[2:]] == [
        ('pd_teleop', 'recorder'), ('pd_teleop', 'viewer'), ('rviz2', 'rviz2')]


# --- RViz ---------------------------------------------------------------------------------
def test_the_rviz_configuration_shows_both_arms_and_the_peer_poses():
    cfg = yaml.safe_load((ROOT / 'rviz' / 'teleop.rviz').read_text())['Visualization Manager']
    assert cfg['Global Options']['Fixed Frame'] == 'world'
    models = [d for d in cfg['Displays'] if d['Class'] == 'rviz_default_plugins/RobotModel']
    assert [(d['Description Topic']['Value'], d['TF Prefix']) for d in models] == [
        (f'/{s}/robot_description', s) for s in ROLES]
    assert all(d['Description Topic']['Durability Policy'] == 'Transient Local' for d in models)
    markers = [d['Topic']['Value'] for d in cfg['Displays'] if d['Class'].endswith('/Marker')]
    assert markers == [f'/{s}/peer_pose_marker' for s in ROLES]
    assert set(markers) <= set(MADE)


# --- Foxglove -------------------------------------------------------------------------------
def panel_ids(node):
    return [node] if isinstance(node, str) else panel_ids(node['first']) + panel_ids(node['second'])


def field_type(cls, path):
    """The ROS type of ``path`` (``a.b[3]``, filters ``{key=="x"}`` skipped) in ``cls``."""
    import importlib
    typ = f'{cls.__module__.split(".")[0]}/{cls.__name__}'
    for part in filter(None, re.split(r'\.(?![^{]*})', path)):
        name = re.match(r'\w+', part).group(0)
        pkg, t = typ.split('/')
        fields = getattr(importlib.import_module(f'{pkg}.msg'), t).get_fields_and_field_types()
        assert name in fields, (typ, name, sorted(fields))
        typ = fields[name]
        if '[' in part:
            m = re.fullmatch(r'sequence<(.+)>', typ)
            assert m, (path, typ)
            typ = m.group(1)
    return typ


def test_the_foxglove_layout_shows_both_arms_and_plots_the_sites_topics():
    """Every panel placed once; the 3-D panel's URDF layers are both sites' descriptions with
    the scene's prefixes; every plotted path is a recorded topic's field, its index within
    the energy columns, its diagnostics status and key ones the controller publishes."""
    from pd_teleop.nodes.recorder import SITE_TOPICS
    from pd_teleop.site import ENERGY_COLUMNS
    diag_keys = set(re.findall(r"'(\w+)': ", (ROOT / 'pd_teleop/ros/diagnostics.py').read_text()))
    configs = LAYOUT['configById']
    assert sorted(panel_ids(LAYOUT['layout'])) == sorted(configs)
    three = configs['3D!arms']
    assert (three['followTf'], three['fixedFrame']) == ('world', 'world')
    urdf = [v for v in three['layers'].values() if v['layerId'] == 'foxglove.Urdf']
    assert [(v['sourceType'], v['topic'], v['framePrefix']) for v in urdf] == [
        ('topic', f'/{s}/robot_description', f'{s}/') for s in ROLES]
    assert {t for t, v in three['topics'].items() if v['visible']} == {
        f'/{s}/peer_pose_marker' for s in ROLES}
    recorded = set(SITE_TOPICS) | set(MADE)
    classes = {}
    for name in ('geometry_msgs.msg.PoseStamped', 'std_msgs.msg.Float64MultiArray',
                 'sensor_msgs.msg.JointState', 'diagnostic_msgs.msg.DiagnosticArray',
                 'std_msgs.msg.String'):
        mod, cls = name.rsplit('.', 1)
        classes[cls] = getattr(__import__(mod, fromlist=[cls]), cls)
    kinds = {'pose_error': 'PoseStamped', 'energy': 'Float64MultiArray',
             'joint_state': 'JointState', 'diagnostics': 'DiagnosticArray', 'model': 'String'}
    paths = [(pid, p.get('label', ''), p['value']) for pid, c in configs.items()
             for p in c.get('paths', [])]
    paths += [(pid, '', c['topicPath']) for pid, c in configs.items() if 'topicPath' in c]
    assert {pid.split('!')[0] for pid, _, _ in paths} >= {'Plot', 'StateTransitions', 'RawMessages'}
    for pid, label, path in paths:
        topic, _, fields = path.partition('.')
        assert topic in recorded, (pid, topic)
        typ = field_type(classes[kinds[topic.rsplit('/', 1)[-1]]], fields)
        assert typ in ('double', 'string') or pid.startswith('RawMessages'), (path, typ)
        if topic.endswith('/energy'):
            column = ENERGY_COLUMNS[int(re.search(r'\[(\d)\]', fields).group(1))]
            assert column in label, (label, column)
        for site_, key in re.findall(r'name=="pd_teleop: /(\w+)/controller"}.*key=="(\w+)"', path):
            assert site_ in ROLES and key in diag_keys, path
    titles = ' '.join(c.get('foxglovePanelTitle', '') for c in configs.values())
    for what in ('pose error', 'coupling', 'torques', 'energy', 'servo'):
        assert what in titles, what
    assert all(URDF[s] for s in ROLES)

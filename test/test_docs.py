"""docs/nodes.md against the code: the generated parameter tables and the nodes' endpoints.

The parameter tables are regenerated from the nodes' ``Param`` rows (``tools/gen_docs.py``)
and compared; the topics and services are read from live nodes (real rclpy, in-process,
a ROS domain of their own) and each must appear in the page's table for that node.
"""
import re
import sys
from pathlib import Path

import pytest
import rclpy
from rclpy.parameter import Parameter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'tools'))
import gen_docs  # noqa: E402
from ros_helpers import in_process  # noqa: E402

NODES_MD = ROOT / 'docs' / 'nodes.md'
#: endpoints every rclpy node has: the parameter services, /rosout, /parameter_events
ROS_BUILTIN = re.compile(r'/(rosout|parameter_events|describe_parameters|get_parameters|'
                         r'get_parameter_types|list_parameters|set_parameters|'
                         r'set_parameters_atomically|get_type_description)$')


def test_generated_parameter_tables_equal_the_code():
    stale = gen_docs.stale_blocks(NODES_MD.read_text(), gen_docs.tables())
    assert not stale, (f'docs/nodes.md: the parameter tables {stale} differ from the code\'s '
                       f'Param rows; regenerate them with {gen_docs.REGENERATE}')


def test_render_replaces_only_the_generated_blocks():
    text = ('intro\n<!-- generated: a -->\nold\n<!-- end generated -->\nmiddle\n'
            '<!-- generated: b -->\n<!-- end generated -->\nend\n')
    out = gen_docs.render(text, {'a': 'A', 'b': 'B'})
    assert out == ('intro\n<!-- generated: a -->\nA\n<!-- end generated -->\nmiddle\n'
                   '<!-- generated: b -->\nB\n<!-- end generated -->\nend\n')
    assert gen_docs.stale_blocks(out, {'a': 'A', 'b': 'B'}) == []
    assert gen_docs.stale_blocks(text, {'a': 'A', 'b': 'B', 'c': 'C'}) == ['a', 'b', 'c']


def section(text, node):
    """The part of the page under ``## `node` `` up to the next ``## `` heading."""
    m = re.search(rf'^## `{node}`\n(.*?)(?=^## |\Z)', text, re.S | re.M)
    assert m, f'docs/nodes.md has no section "## `{node}`"'
    return m.group(1)


def endpoints(node, also=None):
    """(topics, services) the node created, names relative to its namespace ('~' its own);
    also: the name of another node of the same namespace whose topics count as this one's
    (the controller's real-time process), read from the graph."""
    import time
    ns, fqn = node.get_namespace().rstrip('/'), node.get_fully_qualified_name()

    def relative(name):
        if name.startswith(fqn + '/'):
            return '~' + name[len(fqn):]
        if ns and name.startswith(ns + '/'):
            return name[len(ns) + 1:]
        return name
    topics = {relative(e.topic_name) for e in list(node.publishers) + list(node.subscriptions)
              if not ROS_BUILTIN.search(e.topic_name)}
    if also is not None:
        deadline, other = time.monotonic() + 20, set()
        while time.monotonic() < deadline and len(other) < 8:    # until discovery lists them
            try:
                other = {t for get in (node.get_publisher_names_and_types_by_node,
                                       node.get_subscriber_names_and_types_by_node)
                         for t, _ in get(also, ns or '/') if not ROS_BUILTIN.search(t)}
            except RuntimeError:                  # rcl: a node not discovered yet
                pass
            time.sleep(0.1)
        topics |= {relative(t) for t in other}
    services = {relative(s.srv_name) for s in node.services if not ROS_BUILTIN.search(s.srv_name)}
    return topics, services


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=101)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def documented(text, name):
    return f'| `{name}`' in text


def undocumented(node, name, also=None):
    """(topics, services) of a live ``node`` (closed after), and those of them that its
    section ``name`` of docs/nodes.md does not name."""
    try:
        topics, services = endpoints(node, also)
    finally:
        node.close()
        node.destroy_node()
    text = section(NODES_MD.read_text(), name)
    return topics, services, [n for n in sorted(topics | services) if not documented(text, n)]


@pytest.mark.parametrize('device', ['mujoco', 'topic'])
def test_every_controller_topic_and_service_is_in_its_table(context, device):
    from pd_teleop.nodes.controller import Controller
    node = Controller(namespace='/local', context=context, parameter_overrides=[
        *in_process(), Parameter('device', value=device)])
    topics, services, missing = undocumented(node, 'controller', also='controller_servo')
    assert {'pose', '/remote/pose', '~/energy', '~/engage'} <= topics | services
    assert missing == [], f'controller ({device}): {missing} not in docs/nodes.md'


def test_every_sim_device_topic_is_in_its_table(context):
    from pd_teleop.nodes.sim_device import SimDevice
    node = SimDevice(namespace='/local', context=context,
                     parameter_overrides=in_process(executor=False))
    topics, _, missing = undocumented(node, 'sim_device')
    assert {'joint_states', 'effort_command', 'human_wrench'} <= topics
    assert missing == [], f'sim_device: {missing} not in docs/nodes.md'

"""The parameter tables: rows, one validation, snapshots, descriptors, the docs' table, and
one row added reaching the site core through ``set_parameters``."""
import math
import time

import pytest
from ros_helpers import in_process

from pd_teleop.defaults import SHIPPED_GAINS
from pd_teleop.params import Row, Table
from pd_teleop.site import engage_scale
from pd_teleop.site_params import controller_table, role_row

LIMITS = (1.72, 1.44, 1.44, 0.188, 0.188, 0.048)


def table():
    return controller_table('local', LIMITS)


def test_defaults_pass_their_own_checks_and_have_descriptions():
    t = table()
    snap = t.snapshot()
    for r in t.rows.values():
        assert r.validate(r.default) == getattr(snap, r.name)
        assert r.description and r.text().startswith(r.description)


@pytest.mark.parametrize('name, value, words', [
    ('k_p', 0.0, 'k_p must be > 0'), ('k_o', math.nan, 'finite'),
    ('d_p', -1.0, 'd_p must be > 0'), ('d_o', 2e4, 'd_o must be <= 10000.0'),
    ('Lambda', [1.0, 2.0], '1 or 7 values'),
    ('Lambda', 'fast', 'numbers'), ('Lambda', [0.0] * 7, '> 0'),
    ('Lambda', [1000] * 7, 'write 1000.0, not 1000'), ('Lambda', 2, 'integers'),
    ('Lambda', [True] * 7, 'numbers'), ('Lambda', ['1000'] * 7, 'numbers'),
    ('tau_max', [1.0] * 5, '6 values'), ('tau_max', [2.0] * 6, 'must be <= [1.72, 1.44'),
    ('tau_max', [0.0] * 6, '> 0'), ('wall_normal', [1.0, 1.0, 0.0], 'unit vector'),
    ('q0', [0.0, math.inf, 0, 0, 0, 0], 'finite'), ('device', 'serial', 'one of'),
    ('gravity', 'none', 'one of'), ('engage_ramp', 11.0, 'in [0.0, 10.0]'),
    ('enabled', 1, 'must be a bool'), ('rate_hz', 'x', 'must be a double'),
])
def test_bad_values_are_refused_with_a_reason(name, value, words):
    with pytest.raises(ValueError) as err:
        table().check(name, value)
    assert words in str(err.value) and name in str(err.value)
    assert 'np.' not in str(err.value) and '(1.72' not in str(err.value)


def test_good_values_take_the_snapshot_form():
    t = table()
    assert t.check('Lambda', 500.0) == (500.0,) * 7
    assert t.check('Lambda', [500.0]) == (500.0,) * 7
    assert t.check('Lambda', [100.0] * 7) == (100.0,) * 7
    assert t.check('tau_max', [0.5] * 3 + [0.01] * 3) == (0.5,) * 3 + (0.01,) * 3
    assert t.check('k_p', 25) == 25.0 and isinstance(t.check('k_p', 25), float)


def test_rules_across_rows_refuse_a_snapshot():
    t = table()
    snap = t.snapshot()
    with pytest.raises(ValueError, match='stall_threshold must be > the servo period 0.01 s'):
        t.replace(snap, rate_hz=100.0, stall_threshold=0.005)
    with pytest.raises(ValueError, match='servo_spin_us 600 µs must be below the servo period, '
                                         '1/rate_hz = 500 µs'):
        t.replace(snap, servo_spin_us=600.0, rate_hz=2000.0)
    with pytest.raises(ValueError, match='is not a multiple of physics_dt'):
        t.replace(snap, physics_dt=3e-4)
    new = t.replace(snap, k_p=20.0)                                        # frozen: a new one
    assert new.k_p == 20.0 and snap.k_p == SHIPPED_GAINS['local']['k_p']


def test_a_snapshot_is_frozen_and_typed():
    from dataclasses import FrozenInstanceError, fields
    snap = table().snapshot()
    with pytest.raises(FrozenInstanceError):
        snap.k_p = 1.0
    types = {f.name: f.type for f in fields(snap)}
    assert types['k_o'] is float and types['enabled'] is bool and types['Lambda'] is tuple
    assert table().snapshot() == snap                # equal tables: equal snapshots


def test_a_missing_role_names_the_namespace():
    with pytest.raises(ValueError) as err:
        role_row('/').validate('')
    assert "namespace '/'" in str(err.value) and '__ns:=/local' in str(err.value)


def test_a_table_refuses_a_row_twice_and_an_unknown_name():
    with pytest.raises(ValueError, match="'a' twice"):
        Table('T', [Row('a', 1.0, 'a'), Row('a', 2.0, 'a')])
    with pytest.raises(ValueError, match="unknown parameter 'b'"):
        Table('T', [Row('a', 1.0, 'a')]).check('b', 1.0)


def test_params_files_missing_or_not_yaml_are_one_line(tmp_path):
    from pd_teleop.ros.startup import StartupError, check_params_files
    bad = tmp_path / 'bad.yaml'
    bad.write_text('k: [1.0, 2.0\n')
    text = tmp_path / 'text.yaml'
    text.write_text('just words\n')
    for path, words in ((tmp_path / 'none.yaml', 'not found'), (bad, 'is not YAML'),
                        (text, 'not a parameters file')):
        with pytest.raises(StartupError, match=words) as err:
            check_params_files(['prog', '--ros-args', '--params-file', str(path)])
        assert '\n' not in str(err.value)
    with pytest.raises(StartupError, match='the installed one is .*local.yaml'):
        check_params_files(['--params-file', 'nowhere/local.yaml'])


def test_the_process_wide_ros_args_are_picked_out_of_the_command_line():
    from pd_teleop.ros.startup import process_ros_args
    argv = ['prog', '--log-level', 'debug',                      # outside --ros-args: not rcl's
            '--ros-args', '-r', '__ns:=/local', '-p', '--enclave', '--log-level', 'warn',
            '--params-file', '-e', '--disable-rosout-logs', '--log-file-name', 'f',
            '--', 'x', '--enclave', '/outside',
            '--ros-args', '-e', '/site', '--log-level', 'rcl:=error', '--log-config-file', 'c']
    # '-e' after --params-file is that file's name; '--enclave' after the -p is its value
    assert process_ros_args(argv) == ['--log-level', 'warn', '--disable-rosout-logs', '-e', '/site',
                                      '--log-level', 'rcl:=error', '--log-config-file', 'c']
    assert process_ros_args(['prog', '--ros-args', '-r', '__ns:=/a']) == []


def test_structural_rows_are_read_only_and_gains_are_live():
    from pd_teleop.ros.parameters import descriptor
    r = table().rows
    for name in ('device', 'urdf', 'rate_hz', 'gravity', 'model', 'pose_topic'):
        assert descriptor(r[name]).read_only, name
    for name in ('k_p', 'k_o', 'd_p', 'd_o', 'Lambda', 'tau_max', 'enabled', 'peer_timeout', 'human', 'wall'):
        assert not descriptor(r[name]).read_only, name
    assert descriptor(r['Lambda']).dynamic_typing
    rng = descriptor(r['k_p']).floating_point_range[0]
    assert (rng.from_value, rng.to_value) == (0.0, 1e4)


def test_markdown_lists_every_row_with_its_consumer():
    t = table()
    text = t.markdown()
    for name, row in t.rows.items():
        assert f'| `{name}` |' in text
        line = next(ln for ln in text.splitlines() if ln.startswith(f'| `{name}` |'))
        assert f'| {row.consumer} |' in line


def test_engage_ramp_is_smooth_from_zero_to_one():
    assert engage_scale(0.0) == 0.0
    assert engage_scale(0.5) == pytest.approx(0.5)
    assert engage_scale(1.0) == 1.0 and engage_scale(3.0) == 1.0 and engage_scale(-1.0) == 0.0
    h = 1e-6                                                   # zero slope at both ends
    assert engage_scale(h) / h < 1e-4
    assert (1.0 - engage_scale(1.0 - h)) / h < 1e-4


def test_a_row_added_in_one_place_reaches_the_core_through_set_parameters(monkeypatch):
    """The claim of ``pd_teleop.params``: a live parameter is one row plus its use. A row added
    to the controller's table here (nothing else changed) is declared with its descriptor,
    validated, refused when out of range, and, accepted, is in the snapshot the site core of
    the real-time process runs its next sample with (asked back over the pipe)."""
    import rclpy
    from rclpy.parameter import Parameter

    from pd_teleop.nodes import controller as node_module
    from pd_teleop.ros.site_process import StatusQuery
    extra = Row('test_gain', 1.0, 'a parameter added by this test', 'N/m', lo=0.0, hi=5.0)
    original = node_module.controller_table
    monkeypatch.setattr(node_module, 'controller_table',
                        lambda *a, **kw: original(*a, **kw).with_rows([extra]))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=102)
    node = node_module.Controller(namespace='/local', context=ctx, parameter_overrides=[
        *in_process(), Parameter('enabled', value=False)])
    try:
        d = node.describe_parameter('test_gain')
        assert 'added by this test [N/m]' in d.description and not d.read_only
        bad = node.set_parameters([Parameter('test_gain', value=7.0)])[0]
        assert not bad.successful and 'test_gain out of range' in bad.reason   # the descriptor's
        assert node.set_parameters([Parameter('test_gain', value=2.5)])[0].successful
        deadline = time.monotonic() + 10
        while node.realtime.query(StatusQuery()).params['test_gain'] != 2.5:
            assert time.monotonic() < deadline, 'the core never ran with the new value'
            time.sleep(0.01)
        assert node.realtime.query(StatusQuery()).params['k_p'] == SHIPPED_GAINS['local']['k_p']
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)

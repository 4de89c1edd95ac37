"""The parameter table: rows, validation, descriptors and the README table."""
import math

import pytest

from pd_teleop.nodes.controller import live_rows, structural_rows
from pd_teleop.site import engage_scale
from pd_teleop.ros.rows import sim_rows
from pd_teleop.ros.parameters import Param, check_lambda, markdown, vector

LIMITS = [1.72, 1.44, 1.44, 0.188, 0.188, 0.048]


def rows():
    return {r.name: r for r in structural_rows('local') + live_rows('local', LIMITS) + sim_rows('local')}


def test_defaults_pass_their_own_checks_and_have_descriptions():
    for r in rows().values():
        r.validate(r.default)
        assert r.description and r.descriptor().description.startswith(r.description)


@pytest.mark.parametrize('name, value, words', [
    ('k', 0.0, 'k must be finite and > 0'), ('k', math.nan, 'finite'),
    ('d', -1.0, 'in [0.0, 10000.0]'), ('Lambda', [1.0, 2.0], '7 values'),
    ('Lambda', 'fast', 'number'), ('Lambda', [0.0] * 7, '> 0'),
    ('tau_max', [1.0] * 5, '6 values'), ('tau_max', [2.0] * 6, '<='),
    ('tau_max', [0.0] * 6, '>='), ('wall_normal', [1.0, 1.0, 0.0], 'unit vector'),
    ('q0', [0.0, math.inf, 0, 0, 0, 0], 'finite'), ('device', 'serial', 'one of'),
    ('gravity', 'none', 'one of'), ('engage_ramp', 11.0, 'in [0.0, 10.0]'),
])
def test_bad_values_are_refused_with_a_reason(name, value, words):
    with pytest.raises(ValueError, match=None) as err:
        rows()[name].validate(value)
    assert words in str(err.value) and name in str(err.value)


def test_good_values():
    r = rows()
    r['Lambda'].validate(500.0)
    r['Lambda'].validate([500.0])
    r['Lambda'].validate([100.0] * 7)
    r['tau_max'].validate([0.5] * 3 + [0.01] * 3)


def test_integer_lambda_is_refused_it_would_change_the_parameter_type():
    for bad in (2, [1000] * 7):
        with pytest.raises(ValueError, match=r'write 1000.0, not 1000\), got integers'):
            check_lambda(bad)


def test_refusals_show_plain_numbers():
    import numpy as np
    with pytest.raises(ValueError) as err:
        rows()['tau_max'].validate([9.0] * 6)
    assert 'np.' not in str(err.value) and '[1.72, 1.44, 1.44, 0.188, 0.188, 0.048]' in str(err.value)
    with pytest.raises(ValueError) as err:
        vector('x', 2, hi=np.array([1.0, 2.0]))([3.0, 3.0])
    assert 'np.' not in str(err.value)


def test_a_missing_role_names_the_namespace():
    from pd_teleop.ros.rows import role_rows

    class Bare:
        def get_namespace(self):
            return '/'
    with pytest.raises(ValueError) as err:
        role_rows(Bare())[0].validate('')
    assert "namespace '/'" in str(err.value) and '__ns:=/local' in str(err.value)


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
    r = rows()
    for name in ('device', 'urdf', 'rate_hz', 'gravity', 'model', 'pose_topic'):
        assert r[name].descriptor().read_only, name
    for name in ('k', 'd', 'Lambda', 'tau_max', 'enabled', 'peer_timeout', 'human', 'wall'):
        assert not r[name].descriptor().read_only, name
    assert r['Lambda'].descriptor().dynamic_typing
    rng = r['k'].descriptor().floating_point_range[0]
    assert (rng.from_value, rng.to_value) == (0.0, 1e4)


def test_markdown_lists_every_row():
    table = markdown(list(rows().values()))
    for name in rows():
        assert f'| `{name}` |' in table


def test_vector_check():
    vector('x', 3, lo=0.0, hi=[1.0, 2.0, 3.0])([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match='<='):
        vector('x', 3, hi=[1.0, 2.0, 3.0])([1.0, 2.5, 3.0])
    Param('a', 1.0, 'a', lo=0.0, hi=2.0).validate(2.0)


def test_engage_ramp_is_smooth_from_zero_to_one():
    assert engage_scale(0.0) == 0.0
    assert engage_scale(0.5) == pytest.approx(0.5)
    assert engage_scale(1.0) == 1.0 and engage_scale(3.0) == 1.0 and engage_scale(-1.0) == 0.0
    h = 1e-6                                                   # zero slope at both ends
    assert engage_scale(h) / h < 1e-4
    assert (1.0 - engage_scale(1.0 - h)) / h < 1e-4


def test_lambda_elements_must_be_numbers():
    for bad in ([True] * 7, ['1000'] * 7, [], [1000.0] * 6 + ['x']):
        with pytest.raises(ValueError, match='Lambda'):
            check_lambda(bad)

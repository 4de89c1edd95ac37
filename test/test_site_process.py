"""A site's two processes, with real rclpy over DDS: the controller and its real-time process.

The controller keeps its parameters, services and diagnostics; the real-time process has the
device, the core, the pose and link exchange and the state topics
(``pd_teleop.ros.site_process``). What must hold: the sites couple and converge, a parameter
change and ~/engage reach the real-time side, the pinned peer is the other site's servo
node, a frozen controller holds the coupling, and whichever of the two processes dies, the
site decouples and no real-time side is left running.
"""
import math
import os
import re
import signal
import time

import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from ros_helpers import (NodeProcess, controller, engage, pose_error_within, position_error,
                         realtime_refusal, site_coupled, wait_held)



@pytest.fixture(scope='module')
def domain():
    return 103 + 2 * (os.getpid() % 20)      # odd ids in [103, 141], apart from the others


coupled = site_coupled


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f'/proc/{pid}/stat') as f:               # a zombie is not running
        return f.read().rsplit(')', 1)[1].split()[0] != 'Z'


def scheduling(pid, tid):
    """(policy, real-time priority) of thread ``tid`` of ``pid`` (0: SCHED_OTHER, 1: FIFO)."""
    with open(f'/proc/{pid}/task/{tid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return int(fields[38]), int(fields[37])             # fields 41 and 40 of proc(5)


def children(pid):
    """The pids of the live processes whose parent is ``pid``."""
    out = []
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                with open(f'/proc/{entry}/stat') as f:
                    fields = f.read().rsplit(')', 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != 'Z':
                out.append(int(entry))
    return out


def thread_names(pid):
    """The names of the threads of process ``pid`` (/proc/<pid>/task/*/comm)."""
    names = []
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            with open(f'/proc/{pid}/task/{tid}/comm') as f:
                names.append(f.read().strip())
        except OSError:
            continue
    return names


def servo_pid(client, site, procs):
    client.wait_for(lambda: f'{site}/controller' in client.diag, 120, f'{site} diagnostics', procs)
    text = client.diag[f'{site}/controller']['realtime_process']
    assert text.startswith('pid '), text
    return int(text.split()[1])


def engaged(client, site, on=True):
    result = engage(client, site, on)
    assert result.success, result.message


def test_sites_in_servo_processes_couple_take_changes_and_decouple_when_either_process_dies(
        domain, client, tmp_path):
    """Engaged, every pose error over 2 s within 1 mm and 1 deg; the servo process's DDS
    transports as servo_transports says (/proc thread names); a parameter change, ~/engage
    and a frozen controller reach the real-time side; either process dying decouples the
    site and leaves no real-time side running."""
    local = controller(domain, tmp_path, 'local', 'enabled:=false')
    remote = controller(domain, tmp_path, 'remote', 'enabled:=false',
                        'servo_transports:=UDPv4')
    procs = (local, remote)
    try:
        client.subscribe(PoseStamped, '/local/controller/pose_error', keep=True, arrival=True)
        for site in ('local', 'remote'):
            client.subscribe(Float64MultiArray, f'/{site}/controller/energy')
        client.wait_for(lambda: '/local/controller/pose_error' in client.latest, 60,
                        'the first pose error (published by the servo process)', procs)
        assert position_error(client.latest['/local/controller/pose_error']) > 0.05
        pids = {site: servo_pid(client, site, procs) for site in ('local', 'remote')}
        assert pids['local'] not in (local.proc.pid, remote.proc.pid)
        for site in ('local', 'remote'):
            engaged(client, site)
        wait_held(client, '/local/controller/pose_error', pose_error_within(1e-3, math.radians(1.0)),
                  300, 'every pose error over 2 s within 1 mm and 1 deg', procs)
        client.wait_for(lambda: client.diag['local/controller'].get('coupled') == 'True', 60,
                        'coupled on /diagnostics', procs)
        assert '/remote/controller_servo' in client.diag['local/controller']['pinned_peer']
        # servo_transports: the remote's servo process has no shared-memory reception thread
        # (UDPv4), the local's (DEFAULT, the default) has
        names = {site: thread_names(pid) for site, pid in pids.items()}
        assert any(n.startswith('dds.udp.') for n in names['remote']), names['remote']
        assert not any(n.startswith('dds.shm.') for n in names['remote']), names['remote']
        assert any(re.fullmatch(r'dds\.shm\.\d+', n) for n in names['local']), names['local']

        # the servo node answers its parameter services (ros2 param list asks every node)
        names = client.call(lambda: client.params('/local/controller_servo').list_parameters())
        assert 'use_sim_time' in names.result.names and 'k' not in names.result.names, names

        # a parameter change reaches the servo process (the coupling off, then on by engage)
        pc = client.params('/local/controller')
        result = client.call(lambda: pc.set_parameters([Parameter('enabled', value=False)]))
        assert result.results[0].successful
        client.wait_for(lambda: not coupled(client, 'local'), 60, 'the local site to decouple', procs)
        engaged(client, 'local')
        client.wait_for(lambda: coupled(client, 'local'), 60, 'the local site to couple', procs)

        # the local controller freezes: its servo process, no longer asked anything, holds
        # the coupling off (no intruder check, no guard) until ~/engage
        local.proc.send_signal(signal.SIGSTOP)
        try:
            client.wait_for(lambda: not coupled(client, 'local'), 60,
                            'the local site to decouple while its controller is stopped', procs)
        finally:
            local.proc.send_signal(signal.SIGCONT)
        client.wait_for(lambda: 'no word from the controller' in local.output(), 30,
                        'the hold in the log', procs)
        client.spin_for(1.0)
        assert not coupled(client, 'local')                  # held: only engage lifts it
        engaged(client, 'local')
        client.wait_for(lambda: coupled(client, 'local'), 60, 'the local site to couple', procs)

        # the remote controller dies without a word: its servo process follows, the local
        # site decouples
        remote.stop(signal.SIGKILL)
        end = time.monotonic() + 60
        while alive(pids['remote']) and time.monotonic() < end:
            time.sleep(0.05)
        assert not alive(pids['remote']), 'the servo process outlived its controller'
        client.wait_for(lambda: not coupled(client, 'local'), 60, 'the local site to decouple',
                        (local,))
        # the servo side's events reach the controller's log with its next query (the graph
        # check, 10 Hz)
        client.wait_for(lambda: 'decoupled: peer pose' in local.output(), 30,
                        "the servo process's event in the controller's log", (local,))

        # the local servo process dies: its controller exits with a failure, naming it
        os.kill(pids['local'], signal.SIGKILL)
        local.proc.wait(60)
        out = local.output()
        assert local.proc.returncode == 1, out
        assert 'servo loop failed' in out and 'Traceback' not in out, out
    finally:
        for p in procs:
            p.stop()
        for pid in locals().get('pids', {}).values():
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_with_real_time_permission_each_process_runs_its_threads_at_its_priority(
        domain, client, tmp_path):
    """/proc says: the controller's executor (its main thread) and the servo process's main
    thread at SCHED_FIFO 10 (executor_priority), as their diagnostics say; the servo
    process's DDS reception threads at SCHED_FIFO 60 (its log names them, each transport's);
    a process the controller starts (the guard's analysis, once the peer model came) at
    normal scheduling (SCHED_RESET_ON_FORK). Without the permission there is nothing to
    check (the refusals: test_nodes, test_servo)."""
    refusal = realtime_refusal(60)
    if refusal is not None:
        pytest.skip(f'SCHED_FIFO needs root or CAP_SYS_NICE: {refusal}')
    local = controller(domain, tmp_path, 'local', 'enabled:=false', name='fifo_local')
    remote = controller(domain, tmp_path, 'remote', 'enabled:=false', 'servo_transports:=UDPv4',
                        name='fifo_remote')
    procs = (local, remote)
    try:
        pids = {site: servo_pid(client, site, procs) for site in ('local', 'remote')}
        for site, p in (('local', local), ('remote', remote)):
            d = client.diag[f'{site}/controller']
            assert d['executor_scheduling'] == 'SCHED_FIFO 10' == d['servo_main_scheduling'], d
            assert scheduling(p.proc.pid, p.proc.pid) == (1, 10)
            assert scheduling(pids[site], pids[site]) == (1, 10)
            client.wait_for(lambda p=p: re.search(r'controller_servo\]: DDS reception threads at '
                                                  r'SCHED_FIFO 60: ', p.output()), 60,
                            f'the {site} servo process naming its raised threads', procs)
            named = re.search(r'controller_servo\]: DDS reception threads at SCHED_FIFO 60: (.*)',
                              p.output()).group(1).split(', ')
            tids = {}
            for tid in os.listdir(f'/proc/{pids[site]}/task'):
                with open(f'/proc/{pids[site]}/task/{tid}/comm') as f:
                    tids.setdefault(f.read().strip(), []).append(int(tid))
            for name in named:
                assert tids.get(name) and all(scheduling(pids[site], t) == (1, 60)
                                              for t in tids[name]), (site, name, tids.get(name))
        client.wait_for(lambda: len(children(local.proc.pid)) >= 2, 120, "the guard's analysis",
                        procs)
        others = [c for c in children(local.proc.pid) if c != pids['local']]
        assert others and all(scheduling(c, c) == (0, 0) for c in others), [
            (c, scheduling(c, c)) for c in others]
    finally:
        for p in procs:
            assert p.stop() == 0, p.output()


def test_the_process_wide_ros_args_reach_the_servo_process(domain, client, tmp_path):
    """--enclave (and the log options) apply to both processes of a site: with SROS2 a servo
    node outside the controller's enclave would not get its permissions. The enclave is in
    the graph, next to each node's name."""
    p = NodeProcess('pd_teleop.nodes.controller', domain, tmp_path, 'enclave_controller',
                    ['-r', '__ns:=/local', '--enclave', '/pd_teleop/local',
                     '--log-level', 'info', '--disable-rosout-logs'])
    try:
        def nodes():
            return set(client.node.get_node_names_and_namespaces_with_enclaves())
        both = {('controller_servo', '/local', '/pd_teleop/local'), ('controller', '/local', '/pd_teleop/local')}
        client.wait_for(lambda: both <= nodes(), 60, 'both nodes in the enclave', (p,))
        # --disable-rosout-logs: neither node has a /rosout publisher (the client's has one)
        rosout = {(i.node_namespace, i.node_name) for i in
                  client.node.get_publishers_info_by_topic('/rosout')}
        assert ('/local', 'controller_servo') not in rosout and ('/local', 'controller') not in rosout
        assert rosout, 'no /rosout publisher at all: the check could not fail'
    finally:
        assert p.stop() == 0, p.output()


def test_a_start_up_error_in_the_servo_process_is_one_line(domain, tmp_path):
    p = controller(domain, tmp_path, 'local', 'device:=phantom',
                   'hd_library:=/nonexistent/libHD.so', name='nolib_process')
    p.proc.wait(60)
    out = p.output()
    assert p.proc.returncode == 2 and 'HD library not loaded' in out and 'Traceback' not in out, out
    p.stop()


def test_a_stopped_servo_process_is_still_brought_to_zero_torque_at_shutdown(domain, client,
                                                                              tmp_path):
    """The servo process stopped (SIGSTOP), then the controller told to stop: it cannot
    answer the close, so the controller sends SIGTERM and SIGCONT, which run its zero-torque
    path; both processes are gone, the controller having waited out its close's 5 s (its
    log says so)."""
    local = controller(domain, tmp_path, 'local', name='stopped_child')
    pid = None
    try:
        pid = servo_pid(client, 'local', (local,))
        os.kill(pid, signal.SIGSTOP)
        t0 = time.monotonic()
        local.proc.send_signal(signal.SIGINT)
        local.proc.wait(120)                       # a hang guard: the close waits 5 s
        took = time.monotonic() - t0
        end = time.monotonic() + 60
        while alive(pid) and time.monotonic() < end:
            time.sleep(0.05)
        out = local.output()
        assert not alive(pid), out
        assert 'did not close in 5 s: terminated, exit code 0' in out, out   # its own close ran
        print(f'\nstopped servo process: the controller exited {took:.2f} s after SIGINT')
    finally:
        local.stop()
        if pid is not None and alive(pid):
            os.kill(pid, signal.SIGKILL)

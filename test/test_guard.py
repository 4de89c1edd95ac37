"""The live guard: round trips on the own clock, site models, the predicted margin, refusals."""
import json
import time
from collections.abc import Mapping
from pathlib import Path

import pytest
from ros_helpers import in_process

from pd_teleop import stability
from pd_teleop.defaults import PAPER_GAINS, PAPER_LAMBDA, SHIPPED_GAINS, SHIPPED_LAMBDA, URDF
from pd_teleop.guard import (MAX_ANALYSED_RTT, AnalysisProcess, Guard, SiteModel, delay_samples,
                             predicted_margin, urdf_digest)
from pd_teleop.link import DelayEstimator, LinkPacket
from pd_teleop.site import Cause
from pd_teleop.resources import data_path

DT = 1e-3


def both(k=None, d=None):
    """The paper's scalar gains as the rows per axis (k_p = k_o = k, d_p = d_o = d)."""
    return {**({} if k is None else dict(k_p=k, k_o=k)), **({} if d is None else dict(d_p=d, d_o=d))}


def model(role, gains=SHIPPED_GAINS, Lambda=SHIPPED_LAMBDA, mode='pd'):
    """A site model with ``gains[role]``: the shipped ones per axis, or a paper (k, d)."""
    g = gains[role]
    g = dict(g) if isinstance(g, Mapping) else both(*g)
    return SiteModel(role, URDF[role], urdf_digest(data_path('urdf', URDF[role])), **g,
                     Lambda=[Lambda], rate_hz=1000.0, mode=mode)


def loop(local, remote, **kw):
    """The stability analysis's loop of two site models, written out here."""
    return stability.LoopConfig(k_l=(local.k_p, local.k_o), d_l=(local.d_p, local.d_o),
                                k_r=(remote.k_p, remote.k_o), d_r=(remote.d_p, remote.d_o),
                                Lambda_l=SHIPPED_LAMBDA, Lambda_r=SHIPPED_LAMBDA, **kw).resolved()


def exchange(delay_ab, delay_ba, offset_b, samples=400, period=DT):
    """Two estimators whose clocks differ by ``offset_b`` [s], exchanging a packet each sample
    over fixed one-way delays [s]; returns (A's round trips, B's round trips)."""
    a, b = DelayEstimator(), DelayEstimator()
    flights = []                          # (arrival true time, receiver, packet)
    for k in range(samples):
        t = k * period
        flights.append((t + delay_ab, b, a.outgoing(t)))
        flights.append((t + delay_ba, a, b.outgoing(t + offset_b)))
        for f in [f for f in flights if f[0] <= t]:
            flights.remove(f)
            f[1].incoming(f[2], t if f[1] is a else t + offset_b)
    return a, b


def test_the_round_trip_is_measured_on_the_own_clock_whatever_the_offset():
    for offset in (0.0, 1234.5678, -50.0):
        a, b = exchange(0.007, 0.013, offset)
        # each packet waits for the receiver's next sample: at most one sample each way more
        assert 0.020 - 1e-9 <= a.median() <= 0.022 + 1e-9, (offset, a.median())
        assert 0.020 - 1e-9 <= b.median() <= 0.022 + 1e-9, (offset, b.median())
        assert a.rejected == b.rejected == 0


def test_an_echo_that_we_never_sent_is_rejected():
    a = DelayEstimator()
    a.outgoing(10.0)
    a.outgoing(10.001)
    for t_echo in (10.5, 9.0):          # after our newest send; before our first
        assert a.incoming(LinkPacket(7.0, 3.0, t_echo, 0.0, 0.0), 10.002) is None
    assert a.incoming(LinkPacket(7.0, 3.0, 10.0, 0.5, 0.0), 10.002) is None   # hold > round trip
    assert a.rejected == 3 and a.count == 0
    assert a.incoming(LinkPacket(7.0, 3.0, 10.0, 0.0005, 0.0), 10.002) == pytest.approx(0.0015)


def test_the_echo_held_is_the_newest_peer_send_and_its_hold_is_timed():
    a = DelayEstimator()
    a.incoming(LinkPacket(5.0, 100.0, float('nan'), 0.0, 0.0), 1.0)
    a.incoming(LinkPacket(5.0, 99.0, float('nan'), 0.0, 0.0), 1.001)   # reordered: older
    p = a.outgoing(1.004)
    assert (p.t_echo, p.hold) == (100.0, pytest.approx(0.004))


def test_site_models_round_trip_and_bad_ones_are_refused_with_the_reason():
    m = model('local')
    assert SiteModel.from_json(m.to_json()) == m
    good = json.loads(m.to_json())
    for change, word in (({'k_p': float('nan')}, 'k_p'), ({'d_o': -1.0}, 'd_o'), ({'k_o': True}, 'k_o'),
                         ({'k': 10.0}, 'unknown'),
                         ({'Lambda': [1.0, 2.0]}, 'Lambda'), ({'role': 'middle'}, 'role'),
                         ({'mode': 'fast'}, 'mode'), ({'urdf_sha256': 'abc'}, 'urdf_sha256'),
                         ({'extra': 1}, 'unknown'), ({'lag': -1}, 'lag'), ({'lag': 1.5}, 'lag'),
                         ({'lag': True}, 'lag')):
        with pytest.raises(ValueError, match=word):
            SiteModel.from_json(json.dumps({**good, **change}))
    with pytest.raises(ValueError, match='JSON'):
        SiteModel.from_json('{not json')


def test_the_prediction_is_the_analysis_of_the_two_models():
    local, remote = model('local'), model('remote')
    m = predicted_margin(local, remote, 0.002, DT)
    cfg = loop(local, remote)
    assert m.rho == pytest.approx(stability.spectral_radius(cfg.with_delay(1, 1)), rel=1e-9)
    assert m.stable and 0 < m.margin < 1
    paper = predicted_margin(model('local', PAPER_GAINS, PAPER_LAMBDA),
                             model('remote', PAPER_GAINS, PAPER_LAMBDA), 0.002, DT)
    assert paper.stable is False and paper.rho > 1.0


def test_the_prediction_models_each_sites_device_lag():
    """A driver node over topics (lag 1) at the local site: the analysis with lag_l = 1, and
    the text says so; two samples of lag put the shipped gains' gimbal roll past the edge."""
    from dataclasses import replace
    local, remote = replace(model('local'), lag=1), model('remote')
    assert SiteModel.from_json(local.to_json()) == local
    m = predicted_margin(local, remote, 0.002, DT)
    cfg = loop(local, remote, lag_l=1)
    assert m.rho == pytest.approx(stability.spectral_radius(cfg.with_delay(1, 1)), rel=1e-9)
    assert m.stable and 'device lag 1 (local) and 0 (remote)' in m.text
    assert predicted_margin(replace(local, lag=2), remote, 0.002, DT).stable is False


def test_delay_in_samples_rounds_up_past_a_tenth_of_a_sample():
    assert [delay_samples(x, DT) for x in (0.0, 0.00105, 0.00115, 0.00215)] == [0, 1, 2, 3]


def test_the_guard_refuses_a_change_predicted_unstable_and_says_why():
    g = Guard(model('local'), DT)
    # no peer, no delay: nothing known, so a raise is refused (fails closed), a lowering not
    assert 'cannot be predicted: no peer model yet' in g.refusal(**both(17.0, 1.5))
    assert g.refusal(**both(5.0, 1.5)) is None
    g.set_peer(model('remote'))
    g.set_delay(0.002)
    assert g.margin.stable is True
    reason = g.refusal(**both(17.0, 1.5), Lambda=[1000.0])
    assert reason is not None and 'predicted unstable' in reason and 'spectral radius' in reason
    assert g.refusal(**both(12.0)) is None
    g.enabled = False
    assert g.refusal(**both(17.0, 1.5), Lambda=[1000.0]) is None


def test_in_pspm_the_guard_only_warns():
    g = Guard(model('local', PAPER_GAINS, PAPER_LAMBDA, mode='pspm'), DT)
    g.set_peer(model('remote', PAPER_GAINS, PAPER_LAMBDA, mode='pspm'))
    g.set_delay(0.002)
    assert g.margin.stable is False                       # the law alone: unstable
    assert g.refusal(**both(17.0)) is None


def test_mixed_modes_are_said():
    g = Guard(model('local', mode='pspm'), DT)
    g.set_peer(model('remote'))
    assert g.margin.text.startswith('mixed modes (this site pspm, the peer pd)')


def test_a_delay_change_re_evaluates_only_past_a_sample_and_ten_percent():
    calls = []

    def analysis(local, remote, rtt, dt):
        calls.append(rtt)
        return predicted_margin(local, remote, rtt, dt)
    g = Guard(model('remote'), DT, analysis=analysis)
    g.set_peer(model('local'))
    assert g.set_delay(0.010) is not None
    assert g.set_delay(0.0105) is None and g.set_delay(0.0109) is None
    assert g.set_delay(0.0125) is not None
    assert g.set_delay(0.010) is not None                 # re-evaluated from the memo:
    assert len(calls) == 2                                # no second analysis of 10 samples


def test_a_peer_urdf_that_differs_from_ours_is_not_predicted():
    g = Guard(model('local'), DT)
    odd = SiteModel('remote', URDF['remote'], '0' * 64, **both(10.0, 64.0), Lambda=[2000.0], rate_hz=1000.0)
    m = g.set_peer(odd)
    assert m.stable is None and g.set_delay(0.002).stable is None
    assert 'differs' in g.margin.text


def test_a_long_round_trip_is_not_predicted():
    """Beyond MAX_ANALYSED_RTT the guard says so and never runs the analysis (which would
    take minutes); just below it, it does."""
    calls = []

    def analysis(local, remote, rtt, dt):
        calls.append(rtt)
        return predicted_margin(local, remote, rtt, dt)
    g = Guard(model('local'), DT, analysis=analysis)
    g.set_peer(model('remote'))
    g.set_delay(MAX_ANALYSED_RTT * 2)
    assert g.margin.stable is None and 'beyond' in g.margin.text
    assert calls == []                                  # no analysis was started
    g.set_delay(0.002)
    assert calls == [0.002] and g.margin.stable is not None


def test_the_node_refuses_a_predicted_unstable_parameter_change_with_the_reason():
    """The controller's on-set veto (real rclpy, its real-time process running): with the peer's
    model and a round trip of 1.5 ms (its measurement from the link echoes: the estimator's
    tests above), with the gain schedule on, a k_o the analysis predicts unstable only waits
    (the gains in use are the schedule's), and turning the schedule off is refused with the
    reason; with the gains fixed, the same k_o is refused and nothing changes; with
    guard_enabled false it is applied, and the own model follows at once."""
    import rclpy
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from pd_teleop.nodes.controller import Controller
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=99)
    gains = SHIPPED_GAINS['local']
    node = Controller(namespace='/local', context=ctx, parameter_overrides=[
        *in_process(), Parameter('enabled', value=False),
        *(Parameter(n, value=v) for n, v in gains.items()),
        Parameter('Lambda', value=[SHIPPED_LAMBDA] * 7)])
    guard = node.live_guard
    try:
        guard.peer_model.offer(String(data=model('remote').to_json()))
        guard.submit(guard.guard.set_delay, 0.0015)
        deadline = time.monotonic() + 60
        while guard.guard.margin.stable is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert guard.guard.margin.stable is True, guard.guard.margin
        assert node.params.snapshot.gain_schedule                    # the default
        assert node.set_parameters([Parameter('k_o', value=100.0)])[0].successful
        assert guard.guard.own.k_o == gains['k_o']                   # not in use
        res = node.set_parameters([Parameter('gain_schedule', value=False)])
        assert not res[0].successful and 'predicted unstable' in res[0].reason
        assert node.set_parameters([Parameter('k_o', value=gains['k_o'])])[0].successful
        assert node.set_parameters([Parameter('gain_schedule', value=False)])[0].successful
        res = node.set_parameters([Parameter('k_o', value=100.0)])   # the gimbals' roll unstable
        assert not res[0].successful and 'predicted unstable' in res[0].reason
        assert node.get_parameter('k_o').value == gains['k_o']        # nothing changed
        assert node.params.snapshot.k_o == gains['k_o']
        assert node.set_parameters([Parameter('guard_enabled', value=False)])[0].successful
        assert node.set_parameters([Parameter('k_o', value=100.0)])[0].successful
        assert guard.guard.own.k_o == 100.0                # the own model, updated at once
        deadline = time.monotonic() + 60                 # the worker predicts it again
        while guard.guard.margin.stable is not False and time.monotonic() < deadline:
            time.sleep(0.05)
        assert guard.guard.margin.stable is False, guard.guard.margin
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_the_peer_model_is_pinned_to_its_first_valid_sender_and_engage_repins_the_sole_one():
    """Real rclpy, the controller's own executor: a third node sends a malformed model first
    (refused, pins nobody), then /remote/controller the remote model (pinned), then the third
    node another (refused, counted, named); ~/engage is refused while both publish; once the
    first left, ~/engage pins the sole publisher and applies the model it had sent; with no
    publisher left, it unpins, and the next valid sender is pinned."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String
    from std_srvs.srv import SetBool

    from pd_teleop.nodes.controller import Controller
    from pd_teleop.ros.live_guard import QOS_MODEL
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=98)
    node = Controller(namespace='/local', context=ctx, parameter_overrides=[
        *in_process()])
    genuine = Node('controller', namespace='/remote', context=ctx)
    intruder = Node('intruder', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    for n in (node, genuine, intruder):
        executor.add_node(n)
    topic, peer_model = '/remote/controller/model', node.live_guard.peer_model

    def spin_until(predicate, timeout, what):
        end = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < end, f'timed out waiting for {what}'
            executor.spin_once(timeout_sec=0.02)

    def publishers(n):
        spin_until(lambda: len(node.get_publishers_info_by_topic(topic)) == n, 60,
                   f'{n} publishers of the model')

    def engage():
        return node._on_engage(SetBool.Request(data=True), SetBool.Response())

    def remote_model(k):
        return String(data=model('remote').with_settings(k_p=k).to_json())
    try:
        other = intruder.create_publisher(String, topic, QOS_MODEL)
        other.publish(String(data='{"role": "remote", "k": '))             # malformed
        spin_until(lambda: peer_model.rejected >= 1, 60, 'the malformed model refused')
        assert peer_model.pin.pinned is None and node.live_guard.guard.peer is None
        first = genuine.create_publisher(String, topic, QOS_MODEL)
        first.publish(remote_model(11.0))
        spin_until(lambda: node.live_guard.guard.peer is not None, 60, 'the first valid peer model')
        assert node.live_guard.guard.peer.k_p == 11.0
        rejected = peer_model.rejected
        for _ in range(3):
            other.publish(remote_model(33.0))
        spin_until(lambda: peer_model.rejected >= rejected + 3, 60, 'the other models refused')
        executor.spin_once(timeout_sec=0.5)
        d = peer_model.diagnostics()
        assert node.live_guard.guard.peer.k_p == 11.0
        assert d['peer_model_publisher'].startswith('/remote/controller (gid ')
        assert '/intruder' in d['peer_model_publishers'], d
        res = engage()
        assert not res.success and topic in res.message and '/intruder' in res.message
        genuine.destroy_publisher(first)
        publishers(1)
        assert node.live_guard.guard.peer.k_p == 11.0                  # no engage yet: still the first one
        res = engage()
        assert res.success, res.message
        spin_until(lambda: node.live_guard.guard.peer.k_p == 33.0, 60, 'the kept model applied after engage')
        assert peer_model.diagnostics()['peer_model_publisher'].startswith('/intruder (gid ')
        intruder.destroy_publisher(other)
        publishers(0)
        assert engage().success and peer_model.pin.pinned is None
        again = genuine.create_publisher(String, topic, QOS_MODEL)
        again.publish(remote_model(22.0))
        spin_until(lambda: node.live_guard.guard.peer.k_p == 22.0, 60, 'the next valid sender pinned')
    finally:
        node.close()
        for n in (node, genuine, intruder):
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_a_forged_link_packet_is_counted_not_used():
    from pd_teleop.experiment import ExperimentConfig, _site_of
    _, core = _site_of('local', ExperimentConfig())
    assert 'finite' in core.offer_link([1.0, float('inf'), 0.0, 0.0, 0.0], 0.0)
    assert 'needs 5' in core.offer_link([1.0, 2.0], 0.0)
    assert '>= 0' in core.offer_link([1.0, 2.0, float('nan'), -1.0, 0.0], 0.0)
    assert core.rejected_link == 3 and core.delay.count == 0
    assert core.offer_link([1.0, 2.0, float('nan'), 0.0, 0.0], 0.0) is None


def test_link_packets_from_a_second_sender_are_dropped_and_hold_the_coupling():
    from pd_teleop.experiment import ExperimentConfig, _site_of
    _, core = _site_of('local', ExperimentConfig())
    peer, other = b'\x01' * 16, b'\x02' * 16
    echo = [1.0, 2.0, float('nan'), 0.0, 0.0]
    assert core.offer_link(echo, 0.0, sender=peer) is None      # the first sender: pinned
    assert core.link_pin.pinned == peer and core.cause is None
    assert core.offer_link([1.0, 3.0, float('nan'), 0.0, 0.0], 0.001, sender=peer) is None
    reason = core.offer_link([9.0, 1.0, float('nan'), 0.0, 0.0], 0.002, sender=other)
    assert reason is not None and other.hex() in reason and peer.hex() in reason
    assert core.link_pin.refused == 1 and core.rejected_link == 1
    assert core.cause is Cause.LINK_PUBLISHER and 'link' in core.hold_detail   # until engage
    assert core.offer_link(echo, 0.003, sender=peer) is None   # the pinned peer still counts
    core.release(pin=None, link_pin=other)                      # ~/engage names the sole one
    assert core.cause is None and core.link_pin.pinned == other
    assert core.offer_link(echo, 0.004, sender=peer) is not None
    core.release()                                              # none named: the next sender
    assert core.offer_link(echo, 0.005, sender=peer) is None and core.link_pin.pinned == peer
    assert core.offer_link(echo, 0.006) is None                 # no sender known: no pinning


def test_the_link_sender_is_pinned_only_by_a_valid_packet_and_not_during_a_hold():
    from pd_teleop.experiment import ExperimentConfig, _site_of
    _, core = _site_of('local', ExperimentConfig())
    junk, peer = b'\x02' * 16, b'\x01' * 16
    echo = [1.0, 2.0, float('nan'), 0.0, 0.0]
    assert 'finite' in core.offer_link([1.0, float('inf'), 0.0, 0.0, 0.0], 0.0, sender=junk)
    assert core.link_pin.pinned is None                        # junk pins nobody
    core.hold(Cause.GRAPH, 'a second publisher on the peer topic')   # the graph check
    assert core.offer_link(echo, 0.001, sender=peer) is None   # used, but not pinned while held
    assert core.link_pin.pinned is None and core.link_pin.refused == 0
    core.release()
    assert core.offer_link(echo, 0.002, sender=peer) is None and core.link_pin.pinned == peer


def _refuse_analysis(local, remote, rtt, dt):
    raise ValueError('no analysis of this pair')


def _exit_analysis(local, remote, rtt, dt):
    import os
    os._exit(3)                           # the worker dies


def test_the_analysis_process_gives_the_same_margin_in_another_process():
    import os
    local, remote = model('local'), model('remote')
    proc = AnalysisProcess()
    try:
        m = proc(local, remote, 0.002, DT)
        assert m == predicted_margin(local, remote, 0.002, DT)
        pid = proc._child.pid
        with open(f'/proc/{pid}/stat') as f:            # state and parent pid, proc(5)
            state, ppid = f.read().rsplit(')', 1)[1].split()[:2]
        assert pid != os.getpid() and int(ppid) == os.getpid() and state != 'Z', (pid, state, ppid)
        g = Guard(local, DT, analysis=proc)
        g.set_peer(remote)
        assert g.set_delay(0.002) == m and g.refusal(k_o=200.0) is not None
    finally:
        proc.close()
    assert proc(local, remote, 0.002, DT).stable is None      # closed: predicts nothing


def test_the_analysis_process_passes_analysis_errors_and_survives_a_dead_worker():
    local, remote = model('local'), model('remote')
    failing = AnalysisProcess(analysis=_refuse_analysis)
    try:
        with pytest.raises(ValueError, match='no analysis of this pair'):
            failing(local, remote, 0.002, DT)
        g = Guard(local, DT, analysis=failing)
        g.set_peer(remote)
        assert 'stability analysis failed: no analysis of this pair' in g.set_delay(0.002).text
    finally:
        failing.close()
    dying = AnalysisProcess(analysis=_exit_analysis, timeout=3.0)
    try:
        m = dying(local, remote, 0.002, DT)
        assert m.stable is None and 'not predicted' in m.text
    finally:
        dying.close()


#: the worker of ``_slow_analysis`` creates this file (if set) once it has taken the call
SLOW_MARK = 'PD_TELEOP_TEST_SLOW_MARK'
SLOW_S = 60.0      #: how long ``_slow_analysis`` computes


def _slow_analysis(local, remote, rtt, dt):
    import os
    mark = os.environ.get(SLOW_MARK)
    if mark:
        Path(mark).touch()
    time.sleep(SLOW_S)


def test_closing_the_analysis_process_ends_a_wait_at_once(tmp_path, monkeypatch):
    """A call waiting for a worker that computes for 60 s returns, 'unavailable', as soon as
    the process is closed: long before the analysis would have ended (half its time is the
    bound; the close itself takes milliseconds)."""
    import threading
    mark = tmp_path / 'taken'
    monkeypatch.setenv(SLOW_MARK, str(mark))     # the spawned worker inherits it
    local, remote = model('local'), model('remote')
    proc = AnalysisProcess(analysis=_slow_analysis)
    out = []
    t = threading.Thread(target=lambda: out.append(proc(local, remote, 0.002, DT)))
    t.start()
    end = time.monotonic() + 120                   # a hang guard: the worker took the call
    while not mark.exists():
        assert time.monotonic() < end and t.is_alive(), 'the worker never took the call'
        time.sleep(0.01)
    t0 = time.monotonic()
    proc.close()
    t.join(SLOW_S / 2)
    took = time.monotonic() - t0
    assert not t.is_alive() and took < SLOW_S / 2, took
    assert out[0].stable is None and 'unavailable' in out[0].text


def killed_parent_leaves_no_worker(tmp_path, wait_for_the_call, within):
    """Start a parent process whose AnalysisProcess calls ``_slow_analysis`` (60 s), SIGKILL
    it once its worker took the call (``wait_for_the_call``) or as soon as the worker exists;
    fail if the worker is still running ``within`` s later (it is killed then)."""
    import os
    import signal
    import subprocess
    import sys
    mark = tmp_path / 'taken'
    script = tmp_path / 'parent.py'
    script.write_text(
        'import sys, time\n'
        'from pathlib import Path\n'
        'from pd_teleop.guard import AnalysisProcess\n'
        'from test_guard import model, _slow_analysis\n'
        'import threading\n'
        'if __name__ == "__main__":          # spawn imports this file in the worker\n'
        '    p = AnalysisProcess(analysis=_slow_analysis)\n'
        '    threading.Thread(target=p, args=(model("local"), model("remote"), 0.002, 1e-3),\n'
        '                     daemon=True).start()\n'
        '    while p._child is None:\n'
        '        time.sleep(0.001)\n'
        '    end = time.monotonic() + 120          # a hang guard\n'
        f'    while {bool(wait_for_the_call)} and not Path(sys.argv[1]).exists() '
        'and time.monotonic() < end:\n'
        '        time.sleep(0.01)\n'
        '    print(p._child.pid, flush=True)\n'
        '    time.sleep(120)\n')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), *sys.path]),
               **{SLOW_MARK: str(mark)})
    parent = subprocess.Popen([sys.executable, str(script), str(mark)], stdout=subprocess.PIPE,
                              text=True, env=env)
    pid = None

    def running():
        try:
            return 'Z' not in Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
        except OSError:
            return False
    try:
        pid = int(parent.stdout.readline())
        assert running() and (mark.exists() or not wait_for_the_call)
        parent.send_signal(signal.SIGKILL)
        parent.wait(60)
        deadline = time.monotonic() + within
        while running():
            assert time.monotonic() < deadline, f'worker {pid} still alive after its parent'
            time.sleep(0.05)
    finally:
        parent.kill()
        if pid is not None and running():
            os.kill(pid, signal.SIGKILL)


def test_the_analysis_worker_ends_with_a_killed_parent(tmp_path):
    """A node killed with SIGKILL (no clean-up runs) while its worker computes (60 s; the worker
    has taken the call) leaves no analysis worker behind: it is gone well before its
    analysis would have ended."""
    killed_parent_leaves_no_worker(tmp_path, wait_for_the_call=True, within=SLOW_S / 2)


@pytest.mark.xfail(reason='known: the worker sets PR_SET_PDEATHSIG only once spawned and '
                          'unpickled, and does not check that its parent is still there; a '
                          'parent killed meanwhile leaves it running its first analysis')
def test_the_analysis_worker_ends_with_a_parent_killed_while_it_starts(tmp_path):
    """The same, the parent killed as soon as the worker process exists (still starting): it
    must be gone within 10 s, not run on through its 60 s analysis."""
    killed_parent_leaves_no_worker(tmp_path, wait_for_the_call=False, within=10.0)

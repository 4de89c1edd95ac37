"""A site's ``/diagnostics``: one ``DiagnosticStatus`` per controller, once a second.

The level and message come from the coupling's ``site.State`` as it is (MoveIt Servo's
status codes are the model): OK while coupled (the engage ramp included), WARN while
decoupled on its own account (disabled, waiting for the peer, a stall, a fallback), ERROR
while the device is lost or the coupling is held (with its ``Cause``); a predicted
instability or a kinematics mismatch turns an OK into a WARN. The values are the servo
loop's timing, the coupling's state and inputs, the link and the guard
(``docs/nodes.md`` lists them; ``benchmarks/bench.py`` reads the timing keys).
"""
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from pd_teleop.delay_line import grid_delay
from pd_teleop.site import REFUSAL_CAUSES, State

TRANSFORM_TOLERANCE = 0.005   #: HD transform vs URDF displacement that warns [m]
LEVEL = {State.COUPLED: DiagnosticStatus.OK, State.RAMPING: DiagnosticStatus.OK,
         State.DEVICE_LOST: DiagnosticStatus.ERROR, State.HELD: DiagnosticStatus.ERROR}


def _ms(seconds):
    return f'{seconds * 1e3:.3f}'


def gain_schedule_text(scheduled):
    """The gain schedule's entry in use, as /diagnostics says it ('off' when not followed)."""
    if scheduled is None:
        return 'off'
    scale, rho, rtt = scheduled
    at = f'at a round trip of {rtt * 1e3:.2f} ms'
    return (f'delay-robust mode {at}' if scale is None else
            f'{scale:g} x the shipped gains {at}, predicted rho {rho:.5f}')


def status_values(io, label):
    """(level, message, {key: text}) of a site's real-time side ``io`` (a ``SiteIO``), each
    value it shares with its servo thread read once; the torque-step and peer-age maxima
    restart. label(gid) names a sender."""
    core, dev = io.core, io.device
    state, cause, last, tank, delay = core.state, core.cause, core.last, core.tank, core.delay
    step_max, core.torque_step_max = core.torque_step_max, 0.0
    age_max, io.peer_age_max = io.peer_age_max, None
    level = LEVEL.get(state, DiagnosticStatus.WARN)
    message = state.value
    if state is State.DEVICE_LOST:
        message = f'device: {core.device_error}'
    elif state is State.HELD:
        message = f'decoupled, held: {cause.value} ({core.hold_detail})'
    now = time.monotonic()
    s, lat, lock, rtt = (io.servo.stats.summary(), io.peer_latency.summary(), io.phase_lock,
                         delay.round_trip(now))
    age = core.peer_age(now)
    refused = dict(core.refused)
    values = {
        'state': state.name.lower(), 'cause': cause.name.lower() if cause else 'none',
        'rate_hz': f"{s['rate_hz']:.1f}", 'period_p50_ms': _ms(s['p50_s']),
        'period_p99_ms': _ms(s['p99_s']), 'period_max_ms': _ms(s['max_s']),
        'period_p99_last_1000_ms': _ms(s['recent_p99_s']),
        'period_max_last_1000_ms': _ms(s['recent_max_s']),
        'overruns': str(s['overruns']), 'missed_deadlines': str(s['missed']),
        'deadline_resets': str(s['deadline_resets']), 'servo_cpu_share': f"{s['cpu_share']:.3f}",
        'periods': str(s['periods']), 'periods_over_1_5ms': str(s['over_1_5ms']),
        'periods_over_2ms': str(s['over_2ms']), 'scheduling': io.servo.scheduling,
        'dds_scheduling': io.dds_scheduling,
        'coupled': str(state.coupled), 'enabled': str(core.params.enabled),
        'peer_age_s': f'{age:.4f}' if age is not None else 'none',
        'refused_peer_poses': str(sum(refused.values())),
        **{f'refused_{c}': str(refused[c]) for c in REFUSAL_CAUSES},
        'held': f'{cause.value} ({core.hold_detail})' if cause else 'no',
        'pinned_peer': label(core.pose_pin.pinned),
        'pinned_link_publisher': label(core.link_pin.pinned),
        'refused_link_publisher': str(core.link_pin.refused), 'stalls': str(core.stalls),
        'torque_step_max_last_s': f'{step_max:.4f}',
        'longest_period_ms': f'{core.longest_gap * 1e3:.1f}',
        'saturated': str(bool(last.saturated)) if last is not None else 'n/a',
        'peer_latency_p50_ms': _ms(lat['p50_s']), 'peer_latency_p99_ms': _ms(lat['p99_s']),
        'peer_latency_max_ms': _ms(lat['max_s']),
        'peer_latency_max_last_s_ms': f'{age_max * 1e-6:.3f}' if age_max is not None else 'none',
        'phase_lock': 'peer' if lock else 'off',
        'phase_lock_error_ms': ('off' if not lock else 'none yet' if not lock.updates else
                                f'{lock.error_ns * 1e-6:.3f}'),
        'mode': core.mode, 'round_trip_ms': _ms(rtt) if rtt is not None else 'none',
        'round_trip_median_ms': _ms(delay.median(now)) if rtt is not None else 'none',
        'round_trip_samples': str(delay.count),
        'rejected_link_packets': str(core.rejected_link + delay.rejected),
        **dict(zip(('k_p', 'k_o', 'd_p', 'd_o'), (f'{g:.4g}' for g in (*core.ctrl.k, *core.ctrl.d)))),
        'gain_schedule': gain_schedule_text(core.scheduled),
    }
    line = io.pose_line
    if line.active:                     # the emulated link: the peer poses' delay as delivered
        f = line.figures() or {}
        values.update({
            'emulated_delay_ms': _ms(line.delay_ns * 1e-9),
            'emulated_delay_grid_ms': _ms(grid_delay(line.delay_ns, line.period_ns) * 1e-9),
            'emulated_jitter_ms': _ms(line.jitter_ns * 1e-9), 'emulated_loss': f'{line.loss:g}',
            **{f'delivered_{k}_ms': _ms(f[key]) if f else 'none' for k, key in (
                ('delay_min', 'min'), ('delay_p50', 'p50'), ('delay_p99', 'p99'), ('delay_max', 'max'),
                ('error_p99', 'error_p99'), ('error_p99_last_1000', 'recent_error_p99'))},
            'delivered_poses': str(line.delivered.n), 'delivered_late': str(line.late),
            'emulated_lost_poses': str(line.lost), 'emulated_lost_link_packets': str(io.link_line.lost)})
    if tank is not None:
        values.update({'tank_J': f'{tank.E:.5f}', 'set_position_lag_mm': f'{tank.lag * 1e3:.2f}',
                       'tank_limited_samples': str(tank.limited)})
    if isinstance(getattr(dev, 'rejected', None), dict):    # device:=topic
        values.update({f'rejected_joint_states_{c}': str(n) for c, n in dev.rejected.items()})
        gaps = dict(dev.gaps)
        values['joint_state_gap_max_ms'] = f"{gaps.pop('max_s') * 1e3:.1f}"
        values.update({f'joint_state_gaps_over_{b * 1e3:g}_ms': str(n) for b, n in gaps.items()})
        values['device_losses'] = str(dev.losses)
        values['joint_state_publisher'] = dev.name(dev.pin.pinned)
    mismatch = core.kinematics_mismatch()
    if mismatch is not None:
        values['hd_transform_mismatch_mm'] = f'{mismatch * 1e3:.2f}'
        if mismatch > TRANSFORM_TOLERANCE and level == DiagnosticStatus.OK:
            level = DiagnosticStatus.WARN
            message = (f'HD transform and URDF kinematics disagree by {mismatch * 1e3:.1f} mm '
                       '(device_name, URDF or conventions?)')
    return level, message, values


def diagnostic_array(node, name, hardware_id, level, message, values):
    """A stamped ``DiagnosticArray`` of one status."""
    status = DiagnosticStatus(name=name, hardware_id=hardware_id, level=level, message=message,
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg

"""A controller's ``/diagnostics``: one ``DiagnosticStatus`` per site, once a second.

The level and message come from the coupling's ``site.State`` as it is (MoveIt Servo's
status codes are the model): OK while coupled (the engage ramp included), WARN while
decoupled on its own account (disabled, waiting for the peer, a stall, a fallback), ERROR
while the device is lost or the coupling is held (with its ``Cause``); a predicted
instability or a kinematics mismatch turns an OK into a WARN. The values are the servo
loop's timing, the coupling's state and inputs, the link and the guard
(``docs/nodes.md`` lists them; ``benchmarks/bench.py`` reads the timing keys).
"""
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from pd_teleop.site import REFUSAL_CAUSES, State

TRANSFORM_TOLERANCE = 0.005   #: HD transform vs URDF displacement that warns [m]
LEVEL = {State.COUPLED: DiagnosticStatus.OK, State.RAMPING: DiagnosticStatus.OK,
         State.DEVICE_LOST: DiagnosticStatus.ERROR, State.HELD: DiagnosticStatus.ERROR}


def _ms(seconds):
    return f'{seconds * 1e3:.3f}'


def status_values(st, label):
    """(level, message, {key: text}) of a ``SiteStatus`` ``st``; label(gid) names a sender."""
    level = LEVEL.get(st.state, DiagnosticStatus.WARN)
    message = st.state.value
    if st.state is State.DEVICE_LOST:
        message = f'device: {st.device_error}'
    elif st.state is State.HELD:
        message = f'decoupled, held: {st.cause.value} ({st.hold_detail})'
    s, lat, lock = st.stats, st.latency, st.phase_lock
    values = {
        'state': st.state.name.lower(), 'cause': st.cause.name.lower() if st.cause else 'none',
        'rate_hz': f"{s['rate_hz']:.1f}", 'period_p50_ms': _ms(s['p50_s']),
        'period_p99_ms': _ms(s['p99_s']), 'period_max_ms': _ms(s['max_s']),
        'period_p99_last_1000_ms': _ms(s['recent_p99_s']),
        'period_max_last_1000_ms': _ms(s['recent_max_s']),
        'overruns': str(s['overruns']), 'missed_deadlines': str(s['missed']),
        'deadline_resets': str(s['deadline_resets']), 'servo_cpu_share': f"{s['cpu_share']:.3f}",
        'periods': str(s['periods']), 'periods_over_1_5ms': str(s['over_1_5ms']),
        'periods_over_2ms': str(s['over_2ms']), 'scheduling': st.scheduling,
        'dds_scheduling': st.dds_scheduling,
        'coupled': str(st.state.coupled), 'enabled': str(st.enabled),
        'peer_age_s': f'{st.peer_age:.4f}' if st.peer_age is not None else 'none',
        'refused_peer_poses': str(sum(st.refused.values())),
        **{f'refused_{cause}': str(st.refused[cause]) for cause in REFUSAL_CAUSES},
        'held': f'{st.cause.value} ({st.hold_detail})' if st.cause else 'no',
        'pinned_peer': label(st.pinned), 'pinned_link_publisher': label(st.link_pinned),
        'refused_link_publisher': str(st.refused_link_sender), 'stalls': str(st.stalls),
        'torque_step_max_last_s': f'{st.torque_step_max:.4f}',
        'longest_period_ms': f'{st.longest_gap * 1e3:.1f}',
        'saturated': str(st.saturated) if st.saturated is not None else 'n/a',
        'peer_latency_p50_ms': _ms(lat['p50_s']), 'peer_latency_p99_ms': _ms(lat['p99_s']),
        'peer_latency_max_ms': _ms(lat['max_s']),
        'peer_latency_max_last_s_ms': (f'{st.peer_age_max_ns * 1e-6:.3f}'
                                       if st.peer_age_max_ns is not None else 'none'),
        'phase_lock': 'peer' if lock else 'off',
        'phase_lock_error_ms': ('off' if not lock else 'none yet' if not lock['updates'] else
                                f"{lock['error_ns'] * 1e-6:.3f}"),
        'mode': st.mode,
        'round_trip_ms': _ms(st.round_trip) if st.round_trip is not None else 'none',
        'round_trip_median_ms': (_ms(st.round_trip_median) if st.round_trip is not None
                                 else 'none'),
        'round_trip_samples': str(st.round_trip_samples),
        'rejected_link_packets': str(st.rejected_link_packets),
    }
    if st.tank is not None:
        values.update({'tank_J': f"{st.tank['E']:.5f}",
                       'set_position_lag_mm': f"{st.tank['lag'] * 1e3:.2f}",
                       'tank_limited_samples': str(st.tank['limited'])})
    dev = st.topic_device
    if dev is not None:                             # device:=topic
        values.update({f'rejected_joint_states_{c}': str(n) for c, n in dev['rejected'].items()})
        gaps = dict(dev['gaps'])
        values['joint_state_gap_max_ms'] = f"{gaps.pop('max_s') * 1e3:.1f}"
        values.update({f'joint_state_gaps_over_{b * 1e3:g}_ms': str(n) for b, n in gaps.items()})
        values['device_losses'] = str(dev['losses'])
        values['joint_state_publisher'] = dev['publisher']
    if st.mismatch is not None:
        values['hd_transform_mismatch_mm'] = f'{st.mismatch * 1e3:.2f}'
        if st.mismatch > TRANSFORM_TOLERANCE and level == DiagnosticStatus.OK:
            level = DiagnosticStatus.WARN
            message = (f'HD transform and URDF kinematics disagree by {st.mismatch * 1e3:.1f} mm '
                       '(device_name, URDF or conventions?)')
    return level, message, values


def diagnostic_array(node, name, hardware_id, level, message, values):
    """A stamped ``DiagnosticArray`` of one status."""
    status = DiagnosticStatus(name=name, hardware_id=hardware_id, level=level, message=message,
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg

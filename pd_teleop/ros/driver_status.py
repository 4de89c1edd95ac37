"""``/diagnostics`` of a driver node (``sim_device``, ``phantom_device``), once a second.

One ``DiagnosticStatus`` named ``pd_teleop driver: <node>`` (``defaults.DRIVER_STATUS_PREFIX``):
the loop lag counts of ``servo.LoopLag`` (samples driven by a torque computed from a reading
that many samples old), the share of the last second's samples driven two or more samples
late, the effort commands dropped, and the loop's period figures where the loop keeps them.
WARN when more than ``LATE_SHARE`` of the last second's samples were driven two or more
samples late (the shipped gains are predicted stable with one: ``docs/stability.md``), or
none was driven by a command at all.
"""
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from pd_teleop.defaults import DRIVER_STATUS_PREFIX

LATE_SHARE = 0.01   #: share of a second's samples at lag >= 2 above which the status warns


def driver_diagnostics(node, lag, rejected, loop=None, role=''):
    """Publish the status once a second from ``node``'s executor; returns the timer.

    lag: ``servo.LoopLag``; rejected: callable giving the count of dropped commands; loop:
    a ``servo.ServoLoop`` (its ``stats``), or None (the HD scheduler keeps none).
    """
    pub = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
    last = {'late': 0, 'driven': 0}

    def publish():
        counts = list(lag.counts)                 # one copy: the driver's loop adds meanwhile
        late, driven = sum(counts[2:]), sum(counts)
        new_late, new_driven = late - last['late'], driven - last['driven']
        last.update(late=late, driven=driven)
        values = {k: str(v) for k, v in lag.summary().items()}
        share = new_late / new_driven if new_driven else float('nan')
        values['loop_lag_2_or_more_last_s'] = f'{share:.4f}'
        values['rejected_commands'] = str(rejected())
        if loop is not None:
            st = loop.stats.summary()
            values.update({'rate_hz': f"{st['rate_hz']:.1f}",
                           'period_p99_ms': f"{st['p99_s'] * 1e3:.3f}",
                           'period_max_ms': f"{st['max_s'] * 1e3:.3f}",
                           'missed_deadlines': str(st['missed'])})
        status = DiagnosticStatus(name=DRIVER_STATUS_PREFIX + node.get_fully_qualified_name(),
                                  hardware_id=role, level=DiagnosticStatus.OK,
                                  message='driven at most one sample late')
        if new_driven == 0:
            status.level, status.message = DiagnosticStatus.WARN, 'no effort command applied'
        elif share > LATE_SHARE:
            status.level = DiagnosticStatus.WARN
            status.message = f'{share:.1%} of the last second driven two or more samples late'
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)
    return node.create_timer(1.0, publish)

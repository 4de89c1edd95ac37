"""``/diagnostics`` of a driver node (``sim_device``, ``phantom_device``), once a second.

One ``DiagnosticStatus`` named ``pd_teleop: <node>``: the loop lag counts of
``servo.LoopLag`` (how many samples late the controller's answers drive the arm), the
effort commands dropped, and the loop's period figures where the loop keeps them. WARN
while answers come two or more samples late in the last second (the shipped gains are
predicted stable with one: ``docs/stability.md``), or none come at all.
"""
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue


def driver_diagnostics(node, lag, rejected, loop=None, role=''):
    """Publish the status once a second from ``node``'s executor; returns the timer.

    lag: ``servo.LoopLag``; rejected: callable giving the count of dropped commands; loop:
    a ``servo.ServoLoop`` (its ``stats``), or None (the HD scheduler keeps none).
    """
    pub = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
    last = {'late': 0, 'answered': 0}

    def publish():
        counts = lag.summary()
        late = sum(lag.counts[2:])
        answered = sum(lag.counts)
        new_late, new_answered = late - last['late'], answered - last['answered']
        last.update(late=late, answered=answered)
        values = {k: str(v) for k, v in counts.items()}
        values['rejected_commands'] = str(rejected())
        if loop is not None:
            st = loop.stats.summary()
            values.update({'rate_hz': f"{st['rate_hz']:.1f}",
                           'period_p99_ms': f"{st['p99_s'] * 1e3:.3f}",
                           'period_max_ms': f"{st['max_s'] * 1e3:.3f}",
                           'missed_deadlines': str(st['missed'])})
        status = DiagnosticStatus(name=f'pd_teleop: {node.get_fully_qualified_name()}',
                                  hardware_id=role, level=DiagnosticStatus.OK,
                                  message='answers one sample late or less')
        if new_answered == 0:
            status.level, status.message = DiagnosticStatus.WARN, 'no effort command answered'
        elif new_late:
            status.level = DiagnosticStatus.WARN
            status.message = f'{new_late} of {new_answered} answers two or more samples late'
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)
    return node.create_timer(1.0, publish)

"""``controller``: one site of the teleoperator (``ros2 run pd_teleop controller``).

Runs in the site's namespace (``/local`` or ``/remote``). The node is glue: its parameters
(``pd_teleop.site_params.controller_table``), the ``~/engage`` service, the graph check,
the guard and ``/diagnostics``. The samples run in its real-time process
(``pd_teleop.ros.site_process``, node ``controller_servo``) at ``rate_hz``

    core.sense -> publish the own pose -> take the newest peer pose -> core.act -> core.sync

which takes each accepted parameter change (the whole new snapshot) at the start of its
next sample. The remote site's samples are held half a period after the local pose stamps
(``pd_teleop.servo.PhaseLock``).

Topics (relative names resolve in the namespace; ``~`` is the node's own; the real-time
process publishes the pose, the link packets and the state topics under the same names):
    pose (out, PoseStamped)          own end-effector pose, each sample, best effort
    <peer_pose_topic> (in)           the peer's pose
    ~/pose_error (PoseStamped)       position p_i - p_j, orientation xi~ = xi_i (x) xi_j*
    ~/velocity_estimate (TwistStamped)  [v; omega] estimated from the filter output
    ~/joint_state (JointState)       measured q [rad], commanded effort tau [N m]
    ~/energy (Float64MultiArray)     ``pd_teleop.site.ENERGY_COLUMNS``
    /diagnostics (DiagnosticArray)   loop timing, coupling state, device state, 1 Hz
    link (out), <peer_link_topic> (in)   ``link.LinkPacket`` (round-trip echo, tank energy)
    ~/model (out), <peer_model_topic> (in)   the sites' ``guard.SiteModel`` (``ros.live_guard``)
    robot_description (String)       the URDF, latched (robot_state_publisher, RViz, Foxglove)

Service: ~/engage (std_srvs/SetBool) sets ``enabled``; true also lifts a hold, pinning the
sole publisher of each peer topic (refused while a topic has several).

Who may drive the arm: one peer publisher only (``pinning.SenderPin`` in the core); the
graph check (``peer_graph_rate_hz``, ``ros.graph.intrusion``) holds the coupling off, named
in the log and on ``/diagnostics``, when a second publisher or a new one appears.

Shutdown: SIGINT/SIGTERM write zero torque from the next servo sample on, then the
real-time process closes, leaving zero torque.
"""
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import SetBool

from pd_teleop.kinematics import ArmKinematics
from pd_teleop.resources import data_path
from pd_teleop.ros.devices import WrenchInput
from pd_teleop.ros.diagnostics import diagnostic_array
from pd_teleop.ros.graph import intrusion, listing, publishers_by_gid
from pd_teleop.ros.live_guard import LiveGuard
from pd_teleop.ros.parameters import NodeParameters
from pd_teleop.ros.qos import QOS_LATCHED
from pd_teleop.ros.site_process import (Hold, PinsQuery, Release, SiteProcess, SiteProcessError,
                                        Start, StatusQuery, Wrench)
from pd_teleop.ros.startup import (StartupError, command_line, process_ros_args,
                                   raise_dds_threads, refuse_unknown, spin)
from pd_teleop.servo import raise_this_thread
from pd_teleop.site import Cause, gains_text
from pd_teleop.site_params import controller_table

#: the rows whose change the real-time process needs (the others are this node's)
NODE_ONLY = ('guard', 'node')


def urdf_path(name):
    """An URDF parameter's file: an absolute path, or a name under share/pd_teleop/urdf."""
    return name if name.startswith('/') else str(data_path('urdf', name))


class Controller(Node):
    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        self.failed = False
        self.realtime = None                  # the site's real-time process (``SiteProcess``)
        ns = self.get_namespace()
        first = controller_table('local', (1.0,) * 6, namespace=ns)
        self.params = NodeParameters(self, first)
        role = self.params.declare(names=('role',))['role']
        start_rows = ('device', 'urdf', 'peer_urdf')
        boot = self.params.declare(controller_table(role, (1.0,) * 6, namespace=ns), start_rows)
        try:
            urdf = urdf_path(boot['urdf'])
            kin = ArmKinematics(urdf)
            peer_urdf = urdf_path(boot['peer_urdf'])
            ArmKinematics(peer_urdf)
        except (FileNotFoundError, ValueError) as exc:
            raise StartupError(f'urdf: {exc}') from exc
        self.params.declare(controller_table(role, kin.effort_limit, boot['device'], ns))
        try:
            p = self.params.start()
        except ValueError as exc:
            raise StartupError(str(exc)) from exc
        refuse_unknown(self)                  # a misspelt parameter before the device moves
        self.role, self.dt, self.mode = role, 1.0 / p.rate_hz, p.mode
        r = self.resolve_topic_name
        self.peer_topic, self.link_topic = r(p.peer_pose_topic), r(p.peer_link_topic)
        topics = {'pose': r(p.pose_topic), 'peer_pose': self.peer_topic,
                  'error': r('~/pose_error'), 'twist': r('~/velocity_estimate'),
                  'joint': r('~/joint_state'), 'energy': r('~/energy'),
                  'link': r(p.link_topic), 'peer_link': self.link_topic,
                  'joint_states': r(p.joint_states_topic),
                  'effort_command': r(p.effort_command_topic)}
        self._graph = {}                      # publishers on the peer topic: {gid: node name}
        self._link_graph = {}                 # publishers on the peer's link topic
        self._graph_held = None               # the hold the graph check asked for (or None)
        self.realtime = SiteProcess(Start(
            self.params.table, self.params.values(), f'{self.get_name()}_servo', ns,
            self.context.get_domain_id(), tuple(process_ros_args(command_line())), topics,
            urdf, peer_urdf), self._log)
        try:
            self._start(p, urdf)
        except BaseException:
            self.realtime.close()
            raise

    def _start(self, p, urdf):
        """The executor side, once the real-time process runs."""
        info = self.realtime.info
        # this process's DDS reception threads keep the graph the intruder check reads
        # (discovery, node names) up to date while the real-time threads fill the cores; its
        # executor (this thread) serves ~/engage, the parameters and the diagnostics
        self.dds_scheduling = raise_dds_threads(self, p.dds_priority)
        self.executor_scheduling = raise_this_thread(p.executor_priority)
        self.live_guard = LiveGuard(self, p, urdf, info['loop_lag'])
        self.params.veto(self.live_guard.veto)
        self.params.on_change(self._on_change)
        if p.device == 'mujoco':              # the pushing wrench, validated here
            WrenchInput(self, p.human_wrench_topic, lambda w: self._send(Wrench(tuple(w))))
        self.create_timer(1.0 / p.peer_graph_rate_hz, self._check_graph)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.pub_urdf = self.create_publisher(String, 'robot_description', QOS_LATCHED)
        self.pub_urdf.publish(String(data=Path(urdf).read_text()))   # for robot_state_publisher
        self.create_service(SetBool, '~/engage', self._on_engage)
        self.create_timer(1.0, self._publish_diagnostics)
        if p.device == 'phantom' and p.servo_spin_us > 0:
            self.get_logger().info('servo_spin_us not used: the HD scheduler times the servo loop')
        if 'refused' in info['scheduling']:
            self.get_logger().warn(f"servo thread: {info['scheduling']}; running with normal "
                                   'scheduling (more period jitter)')
        self.get_logger().info(
            f"{self.role} site: device {p.device}, {p.rate_hz:.0f} Hz, {gains_text(p)}, "
            f"Lambda={list(p.Lambda)}, peer {p.peer_pose_topic}, "
            f"{'enabled' if p.enabled else 'disabled'}, real-time process pid {info['pid']}"
            f"{', phase-locked to the peer' if info['phase_lock'] else ''}")

    # --- executor side -------------------------------------------------------------------------
    def _log(self, level, text):
        """The real-time side's events: errors and a flapping device's lines throttled to one
        a second (rclpy's logger keeps its filters per call site: hence one call each)."""
        logger = self.get_logger()
        if level == 'fatal':
            logger.fatal(text)
        elif level == 'error':
            logger.error(text, throttle_duration_sec=1.0)
        elif level == 'warn':
            logger.warn(text)
        elif text.startswith('device'):
            logger.info(text, throttle_duration_sec=1.0)
        else:
            logger.info(text)

    def _failed(self, exc):
        if not self.failed:
            self.get_logger().fatal(f'servo loop failed: {exc}; stopping')
        self.failed = True

    def _send(self, msg):
        """A message to the real-time process; one gone is a failed servo loop (logged)."""
        try:
            self.realtime.send(msg)
        except SiteProcessError as exc:
            self._failed(exc)

    def _query(self, msg):
        """A query of the real-time process; one that died or does not answer is a failed
        servo loop (logged, then the node exits)."""
        try:
            return self.realtime.query(msg)
        except SiteProcessError as exc:
            self._failed(exc)
            raise SystemExit(1) from exc

    def _on_change(self, snapshot, changes):
        consumers = {self.params.table.rows[n].consumer for n in changes}
        if consumers - set(NODE_ONLY):
            try:
                self.realtime.configure(snapshot)
            except SiteProcessError as exc:
                self._failed(exc)
        self.live_guard.changed(snapshot, changes)
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{k}={list(v) if isinstance(v, tuple) else v}' for k, v in changes.items()))

    def _check_graph(self):
        """Publishers on the peer topic and on the peer's link topic: a second one, or a new
        one in place of the pinned one, holds the coupling off (until ~/engage) and is named."""
        self._graph = publishers_by_gid(self, self.peer_topic)
        self._link_graph = publishers_by_gid(self, self.link_topic)
        pinned, link_pinned, warning = self._query(PinsQuery(self._graph | self._link_graph))
        reason = (intrusion(self.peer_topic, self._graph, pinned)
                  or intrusion(self.link_topic, self._link_graph, link_pinned))
        if reason is not None and self._graph_held is None:     # newly seen: hold and name it
            self._send(Hold(Cause.GRAPH, reason))
            self.get_logger().error(f'decoupling: {reason}; call ~/engage to re-engage once '
                                    'only the peer publishes')
        self._graph_held = reason
        if warning is not None:                          # device:=topic: names for the log
            self.get_logger().warn(warning, throttle_duration_sec=5.0)

    def _on_engage(self, request, response):
        if request.data:                  # an explicit engage lifts a hold, pinning the peer
            self._check_graph()
            for topic, graph in ((self.peer_topic, self._graph),
                                 (self.link_topic, self._link_graph),
                                 (self.live_guard.peer_model.topic,
                                  self.live_guard.peer_model.publishers())):
                if len(graph) > 1:
                    response.success = False
                    response.message = (f'not engaged: {len(graph)} publishers on {topic}: '
                                        + listing(graph))
                    return response
            self._send(Release(next(iter(self._graph), None), next(iter(self._link_graph), None)))
            self._graph_held = None
            self.live_guard.peer_model.engage()
        result = self.set_parameters([Parameter('enabled', value=bool(request.data))])[0]
        response.success = result.successful
        response.message = ('coupling ' + ('engaged' if request.data else 'disengaged')
                            if result.successful else result.reason)
        return response

    def _publish_diagnostics(self):
        if self.failed:
            raise SystemExit(1)
        st = self._query(StatusQuery())
        if st.failed is not None:           # the real-time process's loop (it logged why)
            self.failed = True
            raise SystemExit(1)
        level, message, values = st.level, st.message, dict(st.values)
        info = self.realtime.info
        values.update({
            'controller_dds_scheduling': self.dds_scheduling,
            'executor_scheduling': self.executor_scheduling,
            'servo_main_scheduling': info['main_scheduling'],
            'realtime_process': f"pid {info['pid']}",
            'intruder': self._graph_held or 'none',
            'peer_publishers': ', '.join(self._graph.values()) or 'none',
            'link_publishers': ', '.join(self._link_graph.values()) or 'none',
            **self.live_guard.values(st.round_trip)})
        if self.params.snapshot.gain_schedule:
            self.live_guard.follow(values)
        m = self.live_guard.guard.margin
        if m.stable is False and level == DiagnosticStatus.OK:
            level, message = DiagnosticStatus.WARN, 'predicted unstable: ' + m.text
        self.pub_diag.publish(diagnostic_array(
            self, f'pd_teleop: {self.get_fully_qualified_name()}', self.role, level, message,
            values))

    def on_shutdown_signal(self):
        """SIGINT/SIGTERM (signal thread): coupling off at the next servo sample."""
        if self.realtime is not None:
            self.realtime.stop_coupling()

    def close(self):
        """Stop the servo loop and leave zero torque on the device."""
        if self.realtime is not None:
            self.realtime.close()
        if getattr(self, 'live_guard', None) is not None:
            self.live_guard.close()


def main(args=None):
    return spin(Controller, args)


if __name__ == '__main__':
    raise SystemExit(main())

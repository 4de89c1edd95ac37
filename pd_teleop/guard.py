"""The live guard: the transport delay measured at a site, and the predicted margin of its settings.

The peer's model
----------------
The analysis of the sampled loop needs both sites' models: URDF, gains per axis, Lambda, servo
rate, the mode and the device lag (samples from a joint reading to its torque: 1 for a
driver node over topics). Each site publishes its own as a ``SiteModel`` (JSON text, validated
field by field on receipt) on a latched topic, again on each accepted change
(``controller`` node). The URDF is named and hashed (SHA-256 of the file), so a peer with a
differently edited file of the same name is noticed.

The margin
----------
``predicted_margin`` asks the stability analysis of the linearised sampled loop for the
spectral radius of the two-site loop at the measured delay; rho < 1 is stable and
``1 - rho`` the margin. ``Guard`` re-evaluates on each change of gains, Lambda, the peer's
model, or the delay (by more than ``delay_step`` [s]), and ``refusal`` says why a candidate
setting would be refused. It fails closed: where it cannot predict (no peer model or no
round trip yet, a round trip beyond the analysed range, an estimate gone stale, the two
sites in different modes) it refuses every change that raises a gain or Lambda, and says why;
a change that only lowers them is accepted. With both sites in ``mode='pspm'`` the energy
tanks keep the loop passive whatever the linear prediction of the law, and each site's
tank pays for a gain change itself (``pd_teleop.passivity``), so a predicted-unstable
setting warns there but is not refused.

Where the analysis runs
-----------------------
A node runs it through ``AnalysisProcess``: in a process of its own, with its own
interpreter lock. In the node's process it would run in a thread that shares the servo
thread's lock, at low priority: on a machine whose cores the real-time threads keep busy,
that thread is preempted while it holds the lock, and the servo thread, which needs the
lock for its next sample, waits until the low-priority thread runs again (a priority
inversion; hundreds of milliseconds were measured with two sites on 2 cores).
"""
import hashlib
import json
import math
import os
import threading
from dataclasses import asdict, dataclass, replace

import numpy as np

from .defaults import GAINS, check_role
from .filter import as_lambda
from .passivity import check_mode

#: longest round trip the guard analyses [s]: the loop's state grows by 6 per sample of
#: delay, so beyond this one analysis takes minutes on a busy machine; a longer round trip
#: is reported as not predicted (the regime of mode pspm)
MAX_ANALYSED_RTT = 0.05


def urdf_digest(path):
    """SHA-256 (hex) of a URDF file's bytes."""
    with open(path, 'rb') as f:
        return hashlib.sha256(f.read()).hexdigest()


@dataclass(frozen=True)
class SiteModel:
    """What the stability analysis needs of one site; exchanged between the sites as JSON.

    role 'local'/'remote'; urdf: file name; urdf_sha256: hex digest of its bytes; k_p [N/m],
    k_o [N m], d_p [N s/m], d_o [N m s]: the gains of (12) per axis (``GAINS``); Lambda: 7
    filter rates [1/s]; rate_hz: servo rate [Hz];
    mode: 'pd' or 'pspm'; lag: samples from a joint reading to its torque (the device's
    ``loop_lag``: 0 in-process, 1 for a driver node).
    """

    role: str
    urdf: str
    urdf_sha256: str
    k_p: float
    k_o: float
    d_p: float
    d_o: float
    Lambda: tuple
    rate_hz: float
    mode: str = 'pd'
    lag: int = 0

    def __post_init__(self):
        check_role(self.role)
        check_mode(self.mode)
        if isinstance(self.lag, bool) or not isinstance(self.lag, int) or not 0 <= self.lag <= 10:
            raise ValueError(f'model lag must be a whole number of samples in [0, 10], '
                             f'got {self.lag!r}')
        for name in GAINS + ('rate_hz',):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f'model {name} must be a finite number > 0, got {v!r}')
        if not isinstance(self.urdf, str) or not self.urdf:
            raise ValueError(f'model urdf must be a file name, got {self.urdf!r}')
        if (not isinstance(self.urdf_sha256, str) or len(self.urdf_sha256) != 64
                or any(c not in '0123456789abcdef' for c in self.urdf_sha256)):
            raise ValueError(f'model urdf_sha256 must be 64 hex digits, got {self.urdf_sha256!r}')
        object.__setattr__(self, 'Lambda', tuple(float(x) for x in as_lambda(self.Lambda)))

    def to_json(self):
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text):
        """A model from its JSON text; ValueError with the reason for anything else."""
        try:
            data = json.loads(text)
        except (TypeError, json.JSONDecodeError) as exc:
            raise ValueError(f'model is not JSON: {exc}') from exc
        if not isinstance(data, dict):
            raise ValueError(f'model must be a JSON object, got {type(data).__name__}')
        fields = set(cls.__dataclass_fields__)
        missing, extra = fields - set(data), set(data) - fields
        if missing or extra:
            raise ValueError(f'model fields: missing {sorted(missing)}, unknown {sorted(extra)}')
        if not isinstance(data['Lambda'], list):
            raise ValueError(f"model Lambda must be a list, got {data['Lambda']!r}")
        return cls(**data)

    def with_settings(self, **changes):
        return replace(self, **changes)


@dataclass(frozen=True)
class Prediction:
    """A prediction for the current settings at a round-trip delay ``rtt`` [s].

    rho: spectral radius of the sampled two-site loop (NaN: not predicted); stable: rho < 1
    (None: not predicted); text: one line saying what was predicted, or why not.
    """

    rho: float
    stable: object
    rtt: float
    text: str

    @property
    def margin(self):
        """1 - rho (NaN when not predicted)."""
        return 1.0 - self.rho


_PLANTS = {}   # (urdf, sha256) -> stability.ArmPlant, built once per model


def _plant(model):
    """The linearised arm of a ``SiteModel``: its URDF as installed here, if the hash agrees."""
    from . import stability
    key = (model.urdf, model.urdf_sha256)
    if key not in _PLANTS:
        from .resources import data_path
        from pd_teleop.defaults import Q0
        path = model.urdf if model.urdf.startswith('/') else data_path('urdf', model.urdf)
        if urdf_digest(path) != model.urdf_sha256:
            raise ValueError(f'the {model.role} site runs a {model.urdf} that differs from '
                             f'{path} here (SHA-256)')
        # both arms at the local arm's initial pose: a common end-effector pose, as
        # stability.package_plants
        _PLANTS[key] = stability.ArmPlant.from_urdf(path, Q0['local'])
    return _PLANTS[key]


def delay_samples(rtt, dt):
    """Round trip rtt [s] in whole servo samples, rounded up (10 % of a sample tolerance)."""
    return max(0, int(math.ceil(rtt / dt - 0.1)))


def predicted_margin(local, remote, rtt, dt):
    """The analysis of the linearised sampled loop for two ``SiteModel`` s at round trip rtt [s].

    The one call into ``pd_teleop.stability``: the spectral radius of the two-site loop
    (exact ZOH plant from the two URDFs, filter (11), law (12), the round trip split into
    ceil and floor halves, each site's device lag). Returns a ``Prediction``.
    """
    from . import stability
    n = delay_samples(rtt, dt)
    cfg = stability.LoopConfig(k_l=(local.k_p, local.k_o), d_l=(local.d_p, local.d_o),
                               k_r=(remote.k_p, remote.k_o), d_r=(remote.d_p, remote.d_o),
                               Lambda_l=list(local.Lambda), Lambda_r=list(remote.Lambda), dt=dt,
                               plant_l=_plant(local), plant_r=_plant(remote),
                               lag_l=local.lag, lag_r=remote.lag)
    rho = stability.spectral_radius(cfg.with_delay(*stability.split_round_trip(n)))
    lags = (f', device lag {local.lag} (local) and {remote.lag} (remote) samples'
            if local.lag or remote.lag else '')
    return Prediction(float(rho), bool(rho < 1.0), rtt,
                  f'spectral radius {rho:.4f} at a round trip of {n} samples '
                  f'({rtt * 1e3:.2f} ms measured){lags}')


def _nice(increment):
    """Normal scheduling and ``increment`` of niceness for the calling process."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:     # not a real-time parent's policy
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(increment)
    except OSError:
        pass


def _serve(conn, analysis, nice):
    """The worker: answer each (local, remote, rtt, dt) on ``conn`` with (True, Prediction) or
    (False, the exception), until the pipe closes."""
    _nice(nice)
    while True:
        try:
            args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            out = (True, analysis(*args))
        except Exception as exc:  # noqa: BLE001 - handed to the caller, which decides
            out = (False, exc)
        conn.send(out)


class AnalysisProcess:
    """``analysis`` (default ``predicted_margin``) in a worker process (module docstring).

    Called as ``Guard``'s ``analysis``: ``(local, remote, rtt, dt) -> Prediction``, from any
    thread, one call at a time; the caller waits, without the interpreter lock, for the
    worker (a ``pd_teleop.child.Child``, started by the first call, at ``nice``). ValueError
    and LinAlgError of the analysis reach the caller as they are (``Guard`` reports them); a
    worker that dies, or takes longer than ``timeout`` [s], gives a Prediction that predicts
    nothing, with the reason, and the next call starts a new one. ``close`` ends the worker
    at once (SIGKILL) and a waiting call with it.
    """

    def __init__(self, analysis=None, nice=19, timeout=120.0):
        self.analysis = analysis or predicted_margin
        self.nice, self.timeout = int(nice), float(timeout)
        self._child = None
        self._call = threading.Lock()       # one call at a time
        self._closed = False

    def _stop_worker(self):
        child, self._child = self._child, None
        if child is not None:
            child.proc.kill()
            child.close()

    def __call__(self, local, remote, rtt, dt):
        from .child import Child, ChildError

        def unavailable(why):
            return Prediction(float('nan'), None, rtt, f'stability analysis unavailable: {why}')
        while not self._call.acquire(timeout=0.1):
            if self._closed:
                return unavailable('closed')
        try:
            if self._closed:
                return unavailable('closed')
            if self._child is None:
                self._child = Child(_serve, (self.analysis, self.nice),
                                    name='pd_teleop-guard-analysis')
            try:
                self._child.send((local, remote, rtt, dt))
                ok, value = self._child.receive(self.timeout, abort=lambda: self._closed)
            except ChildError as exc:
                if self._closed:
                    return unavailable('closed')
                self._stop_worker()             # a late answer must not answer the next call
                return Prediction(float('nan'), None, rtt, f'stability analysis: {exc}: not predicted')
        finally:
            self._call.release()
        if ok:
            return value
        if isinstance(value, (ValueError, np.linalg.LinAlgError)):
            raise value
        return unavailable(repr(value))

    def close(self):
        self._closed = True
        child = self._child
        if child is not None:
            child.proc.kill()                 # a waiting call sees _closed, then the pipe
        if self._call.acquire(timeout=2.0):
            try:
                self._stop_worker()
            finally:
                self._call.release()


class Guard:
    """Predicted margin of one site's settings with its peer's at the measured delay.

    own : this site's ``SiteModel``; dt : servo period [s]; enabled : refuse changes predicted
    unstable (``refusal``) and warn; delay_step : relative change of the round trip that
    re-evaluates (and at least one sample). ``analysis`` : callable(local, remote, rtt, dt) ->
    ``Prediction`` (default ``predicted_margin``). Predictions are remembered per (models, round
    trip in samples): the analysis of a long delay takes seconds on a busy machine.
    """

    def __init__(self, own, dt, enabled=True, delay_step=0.1, analysis=None):
        self.own = own
        self.peer = None
        self.dt = float(dt)
        self.enabled = bool(enabled)
        self.delay_step = float(delay_step)
        self.analysis = analysis or predicted_margin
        self._memo = {}
        self.rtt = None             #: round trip the last evaluation used [s]
        self.margin = Prediction(float('nan'), None, float('nan'), 'no peer model yet')
        self.evaluations = 0

    def _pair(self, own):
        return (own, self.peer) if own.role == 'local' else (self.peer, own)

    def _predict(self, own, rtt):
        if self.peer is None:
            return Prediction(float('nan'), None, float('nan'), 'no peer model yet')
        if rtt is None:
            return Prediction(float('nan'), None, float('nan'), 'no round trip measured yet')
        if rtt > MAX_ANALYSED_RTT:
            return Prediction(float('nan'), None, rtt,
                          f'round trip {rtt * 1e3:.1f} ms beyond the analysed '
                          f'{MAX_ANALYSED_RTT * 1e3:.0f} ms: not predicted (use mode pspm)')
        key = (own, self.peer, delay_samples(rtt, self.dt))
        if key in self._memo:
            return self._memo[key]
        try:
            m = self.analysis(*self._pair(own), rtt, self.dt)
            if len(self._memo) > 256:
                self._memo.clear()
            self._memo[key] = m
            return m
        except (ImportError, AttributeError) as exc:
            return Prediction(float('nan'), None, rtt, f'stability analysis unavailable: {exc}')
        except (ValueError, np.linalg.LinAlgError) as exc:
            return Prediction(float('nan'), None, rtt, f'stability analysis failed: {exc}')

    def evaluate(self):
        """Predict the current settings again; the new ``Prediction``."""
        m = self._predict(self.own, self.rtt)
        if self.peer is not None and self.peer.mode != self.own.mode:
            m = replace(m, text=f'mixed modes (this site {self.own.mode}, the peer '
                                f'{self.peer.mode}): not passive with delay; ' + m.text)
        self.margin = m
        self.evaluations += 1
        return self.margin

    def set_peer(self, peer):
        """The peer's model (a ``SiteModel``); ValueError if it is not the other role."""
        if peer.role == self.own.role:
            raise ValueError(f'peer model has our own role {peer.role!r}')
        self.peer = peer
        return self.evaluate()

    def set_delay(self, rtt):
        """A new round-trip estimate [s], or None (no estimate: none yet, or stale); re-evaluates
        (returns the Prediction) when it came or went, or moved, in samples, by more than one
        sample and ``delay_step`` of the last one; else None."""
        if rtt is None:
            if self.rtt is None:
                return None
            self.rtt = None
            return self.evaluate()
        if self.rtt is not None:
            n, n_old = delay_samples(rtt, self.dt), delay_samples(self.rtt, self.dt)
            if abs(n - n_old) <= max(1.0, self.delay_step * n_old):
                return None
        self.rtt = float(rtt)
        return self.evaluate()

    def refusal(self, **settings):
        """Why the own settings changed by ``settings`` (``GAINS``, Lambda) would be refused, or None.

        Nothing is refused with the guard off, or with both sites in 'pspm' (the tanks pay).
        Otherwise a setting the analysis predicts unstable is refused, and where it cannot
        predict (module docstring) a setting that raises any gain or Lambda is.
        """
        if not self.enabled:
            return None
        candidate = self.own.with_settings(**settings)
        peer = self.peer
        if peer is not None and peer.mode != self.own.mode:
            m = Prediction(float('nan'), None, float('nan'), f'mixed modes (this site '
                           f'{self.own.mode}, the peer {peer.mode}): not passive with delay')
        elif self.own.mode == 'pspm' and peer is not None:
            return None
        else:
            m = self._predict(candidate, self.rtt)
        if m.stable is False:
            return (f'predicted unstable with the peer at the measured round trip: {m.text} '
                    f'(set guard_enabled:=false to apply anyway, or start both sites with mode:=pspm)')
        if m.stable is None and _raises(self.own, candidate):
            return (f'a raise of a gain or Lambda that cannot be predicted: {m.text}; lowering is '
                    'accepted (set guard_enabled:=false to apply anyway)')
        return None


def _raises(own, candidate):
    """True if ``candidate`` (a ``SiteModel``) has a larger gain or any Lambda than ``own``."""
    return (any(getattr(candidate, g) > getattr(own, g) for g in GAINS)
            or any(b > a for a, b in zip(own.Lambda, candidate.Lambda)))

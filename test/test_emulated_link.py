"""The emulated link over DDS: two controller processes, each delaying its peer's messages
(rows ``emulated_*``, ``pd_teleop.delay_line``), as ``demo --delay-ms`` starts them.

What must hold, on each site's /diagnostics (a window a second, the last 1000 poses): the
delay delivered to the samples is the one set, its error within ``BOUND_MS`` at p99, in five
windows in a row at both sites (waited for: a stall of a loop on this shared machine spoils
a window; the wait only catches a hang); the round trip the link packets time includes both
ways' delay; a change of the delay, jitter and loss applies live.
"""
import os

import pytest
from rclpy.parameter import Parameter

from ros_helpers import controller

SITES = ('local', 'remote')
BOUND_MS = 0.3     #: p99 of |delivered - due| over the last 1000 poses (docs/delay.md)
HANG = 120         #: a wait that only catches a hang


@pytest.fixture(scope='module')
def domain():
    return 160 + os.getpid() % 40          # ids 160-199: no other module's


def held(client, ok, what, procs, n=5):
    """Wait until ok(values) held in each of the last n /diagnostics values (one a second) of
    both sites' controllers; AssertionError with the last ones after ``HANG``."""
    seen = {s: [client.diag.get(f'{s}/controller')] for s in SITES}

    def done():
        for s in SITES:
            d = client.diag.get(f'{s}/controller')
            if d is not seen[s][-1]:
                seen[s].append(d)
        return all(len(v) > n and all(ok(d) for d in v[-n:]) for v in seen.values())
    try:
        client.wait_for(done, HANG, f'{what} in {n} windows in a row at both sites', procs)
    except AssertionError as exc:
        raise AssertionError(f'{exc}\nlast windows: {[(s, v[-1]) for s, v in seen.items()]}') from None


def settled(client, delay_ms, poses=2000):
    """Both sites report ``delay_ms`` set and at least ``poses`` delivered since."""
    def ok(s):
        d = client.diag.get(f'{s}/controller', {})
        return (d.get('emulated_delay_ms') == f'{delay_ms:.3f}'
                and int(d.get('delivered_poses', 0)) >= poses)
    return all(ok(s) for s in SITES)


def test_the_delay_set_is_the_delay_delivered_both_ways_and_changes_live(domain, client, tmp_path):
    """2 ms each way, in five windows in a row at both sites: delivered p50 within 0.05 ms of
    2 ms, the p99 of its error within BOUND_MS, nothing lost, the round trip 4-5 ms (both ways,
    plus the link packets' own sampling). Then live 5 ms, jitter 2 ms, loss 0.1, in three: p50
    6 ms (5 + the jitter's median, 1 ms), each delay delivered to the nearest sample (error p99
    within half a sample plus BOUND_MS), a tenth of the poses lost, the round trip 11-14 ms."""
    procs = [controller(domain, tmp_path, s, 'enabled:=false', 'emulated_delay_ms:=2.0')
             for s in SITES]
    try:
        client.wait_for(lambda: settled(client, 2.0, 3000), HANG, '3 s of delayed poses', procs)
        held(client, lambda d: (float(d['delivered_error_p99_last_1000_ms']) <= BOUND_MS
                                and abs(float(d['delivered_delay_p50_ms']) - 2.0) <= 0.05
                                and d['emulated_lost_poses'] == d['emulated_lost_link_packets'] == '0'
                                and 4.0 <= float(d['round_trip_median_ms']) < 5.0),
             f'2 ms delivered, the error p99 within {BOUND_MS} ms', procs)

        for s in SITES:
            pc = client.params(f'/{s}/controller')
            res = client.call(lambda: pc.set_parameters([
                Parameter('emulated_delay_ms', value=5.0), Parameter('emulated_jitter_ms', value=2.0),
                Parameter('emulated_loss', value=0.1)]))
            assert all(r.successful for r in res.results), res
        client.wait_for(lambda: settled(client, 5.0) and all(
            float(client.diag[f'{s}/controller']['round_trip_median_ms']) >= 11.0 for s in SITES),
            HANG, 'the new delay delivered and in the round trip', procs)
        lost = lambda d: int(d['emulated_lost_poses']) / (int(d['emulated_lost_poses'])
                                                          + int(d['delivered_poses']))
        held(client, lambda d: (float(d['delivered_error_p99_last_1000_ms']) <= 0.5 + BOUND_MS
                                and abs(float(d['delivered_delay_p50_ms']) - 6.0) <= 0.15
                                and 0.07 < lost(d) < 0.13
                                and 11.0 <= float(d['round_trip_median_ms']) < 14.0),
             f'6 ms delivered, the error p99 within half a sample and {BOUND_MS} ms, a tenth '
             'lost', procs, 3)
    finally:
        for p in procs:
            p.stop()

"""The emulated link's ``DelayLine`` by hand: release timing and order, jitter, loss, a change.

Times in ns, the servo period T = 1 ms; a message stamped s with delay d is due at s + d and
released in the sample nearest that (``take(t)`` releases what is due by t + T/2).
"""
import numpy as np
import pytest

from pd_teleop.delay_line import SLEW, WINDOW, DelayLine, grid_delay

T = 1_000_000
MS = 1_000_000


def line(delay_ms=0.0, jitter_ms=0.0, loss=0.0, seed=0, stream=0):
    dl = DelayLine(T, stream)
    dl.set(delay_ms * MS, jitter_ms * MS, loss, seed)
    return dl


def run(dl, stamps, samples):
    """{sample time: [stamps released]} with each stamp put once the sample before it ran
    (a message is put in the first sample at or after its stamp)."""
    out, pending = {}, sorted(stamps)
    for t in samples:
        while pending and pending[0] <= t:
            s = pending.pop(0)
            dl.put(s, s)
        out[t] = [item for item, _ in dl.take(t)]
    return out


def test_the_half_sample_grid():
    assert grid_delay(2.2 * MS, T) == 2 * MS and grid_delay(2.3 * MS, T) == 2.5 * MS
    assert grid_delay(0, T) == grid_delay(0.2 * MS, T) == 0.5 * MS      # the exchange's own half
    assert grid_delay(25 * MS, T) == 25 * MS


@pytest.mark.parametrize('phase, delay_ms, delivered_ms', [
    (0, 2.0, 2.0), (300_000, 2.0, 2.3), (400_000, 2.2, 2.4), (200_000, 2.4, 2.2),
    (500_000, 2.0, 1.5),           # due exactly half a sample after one: released in that one
    (0, 0.0, 0.0)])
def test_each_message_is_released_in_the_sample_nearest_its_due_instant(phase, delay_ms,
                                                                         delivered_ms):
    """Stamps every ms, ``phase`` before the receiver's samples: each is released in the
    sample nearest stamp + delay; the delivered delay is that sample's time - stamp, the
    error that - due."""
    dl = line(delay_ms)
    stamps = [k * T - phase for k in range(1, 50)]
    out = run(dl, stamps, [k * T for k in range(60)])
    for t, got in out.items():
        due = [s for s in stamps if abs(s + delay_ms * MS - t) < T / 2
               or s + delay_ms * MS - t == T / 2]
        assert got == due, (t, got, due)
    assert dl.delivered.n == len(stamps) and dl.late == 0
    f = dl.figures()
    assert round(f['min'] * 1e9) == round(f['max'] * 1e9) == round(delivered_ms * MS)
    assert dl.error.max_ns == round(abs(delivered_ms - delay_ms) * MS) <= T / 2


def test_what_is_due_together_is_released_in_stamp_order_and_late_ones_are_counted():
    dl = line(3.0)
    for s in (5 * T, 2 * T, 4 * T):                # arrive out of order, e.g. after a stall
        dl.put(s, s)
    assert dl.take(4 * T) == []
    assert dl.take(5 * T) == [(2 * T, 5 * T)]
    assert dl.take(20 * T) == [(4 * T, 7 * T), (5 * T, 8 * T)]
    assert dl.late == 2 and dl.queued == 0 and dl.active


def test_jitter_and_loss_are_the_seeded_draws_and_a_jittered_message_can_overtake():
    """loss 0.3, jitter 4 ms, seed 7: per message default_rng([7, stream]).random() < 0.3
    drops it, else uniform(0, 4 ms) is its extra delay; the same for a second line, and
    another stream draws otherwise."""
    stamps = [k * T for k in range(1, 2001)]
    dl = line(2.0, 4.0, 0.3, seed=7, stream=1)
    rng = np.random.default_rng([7, 1])
    kept, due = [], {}
    for s in stamps:
        if rng.random() >= 0.3:
            kept.append(s)
            due[s] = s + 2 * MS + int(rng.uniform(0.0, 4 * MS))
    out = run(dl, stamps, [k * T for k in range(2010)])
    released = [s for got in out.values() for s in got]
    assert sorted(released) == kept and dl.lost == len(stamps) - len(kept)
    assert 0.27 < dl.lost / len(stamps) < 0.33
    for t, got in out.items():
        assert got == sorted(got) and all(abs(due[s] - t) <= T / 2 for s in got)
    assert released != kept                        # jitter reordered some
    assert dl.error.max_ns <= T / 2 and dl.figures()['max'] <= 6.5e-3
    again = run(line(2.0, 4.0, 0.3, seed=7, stream=1), stamps, [k * T for k in range(2010)])
    other = run(line(2.0, 4.0, 0.3, seed=7, stream=0), stamps, [k * T for k in range(2010)])
    assert again == out and other != out


def test_a_change_of_the_delay_is_approached_without_a_jump_and_restarts_the_figures():
    """10 ms -> 0: the applied delay falls by SLEW per ms of stamps, so the released stamps
    keep their order and advance by at most (1 + SLEW) ms a sample plus one sample; the line
    stays in the path until it has slewed to 0 and drained."""
    dl = line(10.0)
    stamps = iter(range(T, 400 * T, T))
    released = []
    for k in range(1, 400):
        if k == 100:
            dl.set(0, 0, 0.0, 0)
            assert dl.delivered.n == 0 and len(dl.recent_error) == 0 and dl.active
        s = next(stamps, None)
        if s is not None:
            dl.put(s, s)
        released += [item for item, _ in dl.take(k * T)]
    assert released == sorted(released)
    steps = np.diff(released)
    assert steps.max() <= (1 + SLEW) * T + T and steps.min() > 0
    assert not dl.active and dl.queued == 0


def test_the_recent_error_keeps_the_last_window_and_inactive_is_empty():
    dl = line()
    assert not dl.active and dl.take(0) == []
    dl = line(1.0)
    for k in range(WINDOW + 10):
        dl.put(k * T, k)
        dl.take(k * T + T + (k % 3) * 1000)
    assert len(dl.recent_error) == WINDOW and max(dl.recent_error) == 2000


def test_the_figures_of_a_delay_beyond_the_histograms_span():
    """200 ms (its histogram spans 50 ms from a sample below the set delay), jitter 20 ms: the
    delivered percentiles are the released messages' own to the bin (10 µs)."""
    dl = line(200.0, 20.0, seed=3)
    stamps = [k * T for k in range(3000)]
    out = run(dl, stamps, [k * T for k in range(3300)])
    ages = np.array([t - s for t, got in out.items() for s in got]) * 1e-9
    f = dl.figures()
    assert (f['min'], f['max']) == pytest.approx((ages.min(), ages.max()), abs=1e-12)
    for q in (50, 99):
        assert 0 <= f[f'p{q}'] - np.percentile(ages, q, method='inverted_cdf') <= 10e-6
    assert 0.2 <= f['min'] and f['max'] <= 0.2205 and f['error_p99'] <= T / 2 * 1e-9

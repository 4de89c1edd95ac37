"""Can the 1 kHz HD servo callback run in Python? Period jitter of the callback, measured.

    .venv/bin/python benchmarks/hd_callback_jitter.py [--seconds 10]

Builds the libHD.so test double (test/hd_double/hd_double.c: a C thread calling the
scheduled callback at 1 kHz with clock_nanosleep, as the HD scheduler does) and runs
PhantomDevice's servo callback with the controller's per-sample work (pose, Jacobian,
filter, law, limits on the local URDF). Three loads on the rest of the interpreter:
idle; a second Python thread doing pure-Python work all the time (the worst case for the
GIL: an executor that never waits); and that thread releasing the GIL every 0.1 ms
(numpy/C calls, sleeps: closer to an rclpy executor). Prints the callback periods (p50,
p99, max), the ticks longer than 2 ms and the C scheduler's own worst period.
"""
import argparse
import ctypes
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pd_teleop.devices import hd_api as hd  # noqa: E402
from pd_teleop.control import SiteController  # noqa: E402
from pd_teleop.kinematics import ArmKinematics  # noqa: E402
from pd_teleop.devices.openhaptics import PhantomDevice  # noqa: E402
from pd_teleop_sim.models import LOCAL_URDF, urdf_path  # noqa: E402


def build():
    out = Path(tempfile.mkdtemp()) / 'libHD.so'
    subprocess.run([shutil.which('cc') or 'gcc', '-O2', '-shared', '-fPIC', '-pthread', '-o',
                    str(out), str(ROOT / 'test' / 'hd_double' / 'hd_double.c'), '-lm'], check=True)
    return out


def measure(lib_path, seconds, load, switch):
    lib = hd.load(str(lib_path))
    lib.hdDoubleReset()
    kin = ArmKinematics(urdf_path(LOCAL_URDF))
    ctrl = SiteController(kin, 'local', 17.0, 1.5, 1000.0, 1e-3, kin.effort_limit)
    dev = PhantomDevice('bench', kin.effort_limit, library=str(lib_path))
    peer = (np.array([0.01, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))

    def tick(n, t):
        dev.write_torques(ctrl.step(dev.read_positions(), *peer).tau)
    stop = threading.Event()

    def busy(release):
        x = 0
        while not stop.is_set():
            for i in range(200):
                x += i * i
            if release:
                time.sleep(0.0001)
    other = None
    if load != 'idle':
        other = threading.Thread(target=busy, args=(load == 'releasing',), daemon=True)
        other.start()
    loop = dev.servo_loop(1e-3, tick)
    loop.start()
    sys.setswitchinterval(switch)           # after start(), which lowers it to 0.1 ms
    time.sleep(seconds)
    loop.stop()
    stop.set()
    dev.stop()
    s = loop.stats
    long = int(s.hist[200:].sum())           # bins of 10 us: > 2 ms
    return s.percentile(50), s.percentile(99), s.max_ns * 1e-9, long, lib.hdDoubleMaxPeriod()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=10.0)
    args = ap.parse_args()
    path = build()
    hd.load(str(path)).hdDoubleMaxPeriod.restype = ctypes.c_double
    print(f'{args.seconds:.0f} s per case, 1 kHz (switch: the interpreter thread switch interval)')
    print(f"{'other Python thread':<36}{'p50 [ms]':>9}{'p99 [ms]':>9}{'max [ms]':>9}"
          f"{'> 2 ms':>8}{'C max [ms]':>11}")
    for switch in (5e-3, 1e-4):
        for load in ('idle', 'pure Python', 'releasing'):
            p50, p99, mx, long, cmax = measure(path, args.seconds, load, switch)
            print(f"{load + f' (switch {switch * 1e3:g} ms)':<36}{p50 * 1e3:>9.3f}{p99 * 1e3:>9.3f}"
                  f"{mx * 1e3:>9.3f}{long:>8}{cmax * 1e3:>11.3f}")


if __name__ == '__main__':
    main()

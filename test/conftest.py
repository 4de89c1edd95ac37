import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


def random_unit_quaternion(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


@pytest.fixture(scope='session')
def libhd(tmp_path_factory):
    """The libHD.so test double (test/hd_double/hd_double.c), built with the system compiler."""
    import shutil
    import subprocess
    cc = shutil.which('cc') or shutil.which('gcc')
    assert cc, 'a C compiler (cc) is needed to build the libHD.so test double'
    out = tmp_path_factory.mktemp('hd') / 'libHD.so'
    source = Path(__file__).with_name('hd_double') / 'hd_double.c'
    subprocess.run([cc, '-O2', '-Wall', '-Werror', '-shared', '-fPIC', '-pthread', '-o', str(out),
                    str(source), '-lm'], check=True, capture_output=True, text=True)
    return out


@pytest.fixture
def client(domain):
    """A test node on the module's ROS ``domain`` (a fixture of the module), watching
    /diagnostics (``ros_helpers.watch_diagnostics``)."""
    from ros_helpers import Client, watch_diagnostics
    c = watch_diagnostics(Client(domain))
    yield c
    c.close()

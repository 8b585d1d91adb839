"""UAVSemComVector(num_threads > 1): the kernel engine's step and fading draws on numba's threads give
every number that one thread gives. The threaded runs are in a child process with
NUMBA_NUM_THREADS=2, so that they do not depend on the machine's cores and numba's thread pool does
not live in the test process, whose other tests fork."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from uav_marl import UAVSemComVector
from uav_marl.jit import MAX_THREADS

THREADED_SCRIPT = r"""
import copy
import pickle
import sys
import numpy as np
from uav_marl import EnvConfig, UAVSemComVector, fading_draws, kernel
sys.path.insert(0, sys.argv[1])
from test_kernel import random_actions

def same(a, b, where):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            same(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}/{i}")
    else:
        np.testing.assert_array_equal(a, b, err_msg=where)

cases = [("hybrid", dict(num_users=64, num_channels=16, randomize_users=True, max_time_s=3.0), 37),
         ("triple", dict(num_users=5, num_channels=3, max_time_s=4.0), 101),
         ("ep", dict(num_users=3, num_channels=2, randomize_users=True, observe_time=True), 7)]
for layout, options, copies in cases:
    cfg = EnvConfig(**options)
    serial = UAVSemComVector(copies, layout, cfg)
    threaded = UAVSemComVector(copies, layout, cfg, num_threads=2)
    same(threaded.reset(seed=11), serial.reset(seed=11), f"{layout} reset")
    rng = np.random.default_rng(0)
    for slot in range(300):
        if slot == 150:  # a restored snapshot (new generators) and a copy go on the same way
            threaded.set_state(serial.get_state())
            threaded = pickle.loads(pickle.dumps(copy.deepcopy(threaded)))
        step = random_actions(serial, rng)
        same(threaded.step(step), serial.step(step), f"{layout} slot {slot}")
    same(threaded.get_state(), serial.get_state(), f"{layout} state")
assert len(kernel.step_copies_threaded.signatures) == 1
assert len(fading_draws.draw_power_gain_blocks_threaded.signatures) == 1
print("threaded runs identical")
"""


def test_threaded_simulator_gives_the_numbers_of_one_thread():
    """Every layout, autoreset and random user positions (drawn from the generators the fading comes
    from), a fading block refilled every 16 slots at N = 64, M = 16, copy counts that do not split
    evenly, and set_state, deepcopy and pickle in the middle: observations, rewards, episode ends,
    every info array and the final state equal those of num_threads=1, bit for bit."""
    env = {**os.environ, "NUMBA_NUM_THREADS": "2"}
    done = subprocess.run([sys.executable, "-c", THREADED_SCRIPT, str(Path(__file__).parent)], capture_output=True,
                          text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "threaded runs identical" in done.stdout


@pytest.mark.parametrize("num_threads", [0, -1, 1.5, True, "2", MAX_THREADS + 1])
def test_num_threads_outside_its_range_is_refused(num_threads):
    with pytest.raises(ValueError, match=rf"num_threads: expected an integer in \[1, {MAX_THREADS}\]"):
        UAVSemComVector(4, num_threads=num_threads)


def test_threads_need_the_kernel_engine():
    with pytest.raises(ValueError, match="num_threads: the 'reference' engine runs on 1 thread"):
        UAVSemComVector(4, engine="reference", num_threads=2)

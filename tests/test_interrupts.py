"""Ctrl-C and SIGTERM always stop a run: exit 130 / 143, nothing written, no litter."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from sensitube.core import interrupts
from sensitube.core.campaign import Perturbations, reduce_batches
from sensitube.report.output import staged_output

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGINT") or not hasattr(os, "kill")
                                or os.name != "posix", reason="needs POSIX signals")

SRC = str(Path(__file__).resolve().parents[1] / "src")

#: Long enough (several seconds of simulation) that a signal after the start lands mid-run.
LONG = """
duration = 1.0
dt = 0.01
samples = 5000
worst_case_times = [1.0]
[[case]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [0.5, 0.0, 1.2, 0.0, 0.0, 0.2]
"""


def swallowed_sigint():
    """Deliver SIGINT and swallow the KeyboardInterrupt, as a C extension can."""
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1.0)  # the handler runs at the next bytecode
        pytest.fail("SIGINT raised nothing")
    except KeyboardInterrupt:
        pass


def test_a_swallowed_interrupt_stops_the_commit_of_the_output(tmp_path):
    with interrupts.handled():
        with pytest.raises(KeyboardInterrupt):
            with staged_output(tmp_path / "out") as folder:
                (folder / "summary.json").write_text("complete, but interrupted")
                swallowed_sigint()
    assert list(tmp_path.iterdir()) == []


def test_a_swallowed_interrupt_stops_a_campaign_between_batches(msd):
    system, q0, p, reference = msd
    runs = Perturbations.around(q0, p, np.zeros((6, 2)), np.zeros((6, 3)))
    seen = []

    def reducer(start, q, u):
        seen.append(start)
        if start == 0:
            swallowed_sigint()

    with interrupts.handled():
        with pytest.raises(KeyboardInterrupt):
            reduce_batches(system, runs, reference, 0.01, 20, reducer, batch_size=2)
    assert seen == [0]


def test_handled_restores_the_previous_handlers():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with interrupts.handled():
        assert signal.getsignal(signal.SIGINT) is not before[0]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    interrupts.checkpoint()  # nothing pending outside


def test_an_interrupt_lost_inside_casadi_conversion_is_raised_at_the_checkpoint():
    # CasADi's conversion of a 1-D numpy array clears a KeyboardInterrupt raised inside
    # it in about 1 of 3 tries here (or turns it into a NotImplementedError); whatever
    # happened to the first exception, the checkpoint raises it again.
    vector = np.ones(18)
    for _ in range(15):
        with interrupts.handled():
            timer = threading.Timer(0.01, os.kill, (os.getpid(), signal.SIGINT))
            timer.start()
            try:  # convert until the signal has been handled (raised, then maybe lost)
                began = time.perf_counter()
                while interrupts.pending() is None and time.perf_counter() - began < 30:
                    ca.DM(vector)
            except (KeyboardInterrupt, NotImplementedError):
                pass
            timer.join()
            assert interrupts.pending() == signal.SIGINT
            with pytest.raises(KeyboardInterrupt):
                interrupts.checkpoint()


def start_cli(tmp_path, *args):
    (tmp_path / "long.toml").write_text(LONG)
    return subprocess.Popen(
        [sys.executable, "-m", "sensitube.cli", "validate", "--scenario", "long.toml", "--out",
         "out", "--quiet", *args], cwd=tmp_path, env=dict(os.environ, PYTHONPATH=SRC),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_scratch(tmp_path, child, timeout=120.0):
    """Until the run has opened its scratch folder (it is then mid-run)."""
    began = time.monotonic()
    while time.monotonic() - began < timeout:
        if any(p.name.startswith(".sensitube-scratch-") for p in tmp_path.iterdir()):
            return
        if child.poll() is not None:
            pytest.fail(f"the run ended first: {child.communicate()}")
        time.sleep(0.05)
    child.kill()
    pytest.fail("the run never started")


@pytest.mark.parametrize("signum, code, word", [(signal.SIGINT, 130, "interrupted"),
                                                (signal.SIGTERM, 143, "terminated")])
def test_a_signal_mid_run_exits_cleanly_and_leaves_nothing(tmp_path, signum, code, word):
    child = start_cli(tmp_path)
    wait_for_scratch(tmp_path, child)
    time.sleep(0.1)
    child.send_signal(signum)
    try:
        stdout, stderr = child.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        child.kill()
        pytest.fail("the run did not stop")
    assert child.returncode == code, stderr
    assert stderr.strip() == f"sensitube: {word}; nothing was written"
    assert sorted(os.listdir(tmp_path)) == ["long.toml"]  # no output, no scratch folder

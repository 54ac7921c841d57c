"""Campaigns on a dask.distributed cluster give the in-process results (loopback only)."""

import json
import pickle

import numpy as np
import pytest

distributed = pytest.importorskip(
    "distributed", reason="dask.distributed is not installed (pip install 'sensitube[dask]')")

import sensitube as st  # noqa: E402
from sensitube.core.campaign import Perturbations, simulate_batches  # noqa: E402
from sensitube.cli import main  # noqa: E402
from sensitube.robots.tilthex.reference import rest_to_rest  # noqa: E402
from sensitube.robots import tilthex  # noqa: E402

DT, N_STEPS = 0.02, 50


@pytest.fixture(scope="module")
def cluster():
    # Threads in this process, but a real scheduler and workers talking over loopback
    # TCP: everything is pickled as it would be for remote machines.
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as local:
        yield local


@pytest.fixture(scope="module")
def campaign():
    system = tilthex.make_system()
    reference = rest_to_rest([0, 0, 1, 0, 0, 0], [1.0, 0.5, 1.5, 0, 0, 0.3], DT * N_STEPS)
    p, q0 = tilthex.nominal_parameters(), tilthex.hover_state([0, 0, 1])
    d_p, d_q0 = tilthex.physical_uncertainty().sample(np.random.default_rng(11), 37)
    return system, Perturbations.around(q0, p, d_q0, d_p), reference


def test_cluster_results_are_identical_to_the_in_process_run(cluster, campaign):
    system, runs, reference = campaign
    here = simulate_batches(system, runs, reference, DT, N_STEPS, batch_size=10)
    done = []
    there = simulate_batches(system, runs, reference, DT, N_STEPS, batch_size=10,
                             scheduler=cluster.scheduler_address, advance=done.append)
    for a, b in zip(here, there):
        np.testing.assert_array_equal(a, b)
    assert sorted(done) == [7, 10, 10, 10]  # every batch reported, in any order


def test_a_client_object_is_used_as_it_is(cluster, campaign):
    system, runs, reference = campaign
    with distributed.Client(cluster.scheduler_address, set_as_default=False) as client:
        q, _ = simulate_batches(system, runs.rows(0, 5), reference, DT, N_STEPS,
                                scheduler=client)
        assert client.status == "running"
    np.testing.assert_array_equal(q, simulate_batches(system, runs.rows(0, 5), reference,
                                                      DT, N_STEPS)[0])


def test_a_divergence_on_a_worker_names_the_run(cluster, campaign):
    system, runs, reference = campaign
    bad = Perturbations(runs.q0.copy(), runs.p.copy(), runs.p_controller.copy())
    bad.p[23, 0] = 0.0  # zero mass: the plant's acceleration is not finite
    with pytest.raises(st.DivergenceError) as raised:
        simulate_batches(system, bad, reference, DT, N_STEPS, batch_size=10,
                         scheduler=cluster.scheduler_address)
    assert raised.value.sample == 23 and raised.value.step == 1


def test_an_unreachable_scheduler_is_a_clear_error(campaign, monkeypatch):
    monkeypatch.setenv("SENSITUBE_DASK_TIMEOUT", "1s")
    system, runs, reference = campaign
    with pytest.raises(ValueError, match="cannot reach the dask scheduler"):
        simulate_batches(system, runs.rows(0, 2), reference, DT, N_STEPS,
                         scheduler="tcp://127.0.0.1:9")


def test_systems_and_references_pickle(campaign):
    system, runs, reference = campaign
    copy = pickle.loads(pickle.dumps(system))
    again = pickle.loads(pickle.dumps(reference))
    a = system.propagate(runs.q0[0], runs.p[0], reference, DT, N_STEPS)
    b = copy.propagate(runs.q0[0], runs.p[0], again, DT, N_STEPS)
    np.testing.assert_array_equal(a.Psi, b.Psi)
    np.testing.assert_array_equal(a.Theta, b.Theta)


REDUCED = """
duration = 1.0
dt = 0.02
samples = 9
seed = 5
worst_case_times = [1.0]

[[case]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [1.0, 0.5, 1.5, 0.0, 0.0, 0.3]
"""


def test_validate_on_a_cluster_matches_the_in_process_summary(cluster, tmp_path):
    scenario = tmp_path / "reduced.toml"
    scenario.write_text(REDUCED)
    summaries = []
    for name, extra in (("here", []), ("there", ["--scheduler", cluster.scheduler_address])):
        out = tmp_path / name
        assert main(["validate", "--scenario", str(scenario), "--out", str(out), "--quiet",
                     *extra]) == 0
        summaries.append(json.loads((out / "summary.json").read_text()))
    assert summaries[0]["cases"] == summaries[1]["cases"]


# --------------------------------------------------------------------------- issue 25, 10
CAMPAIGN = REDUCED.replace("samples = 9", "samples = 300\nbatch_size = 10")


class RealCluster:
    """`dask scheduler` and two `dask worker --no-nanny` processes on 127.0.0.1 (each a
    process of its own, so that one can be SIGKILLed)."""

    def __init__(self, folder, workers=2, timeout=60):
        import os
        import subprocess
        import sys
        import time

        self.processes, self.workers = [], []
        schedule = folder / "scheduler.json"
        quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        env = dict(os.environ, PYTHONPATH=SRC)
        self.scheduler = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
             "--port", "0", "--no-dashboard", "--scheduler-file", str(schedule)],
            env=env, **quiet)
        self.processes.append(self.scheduler)
        deadline = time.monotonic() + timeout
        while not schedule.exists() or not schedule.read_text().strip():
            assert time.monotonic() < deadline and self.scheduler.poll() is None
            time.sleep(0.05)
        self.address = json.loads(schedule.read_text())["address"]
        assert self.address.startswith("tcp://127.0.0.1:")
        for i in range(workers):
            worker = subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", self.address,
                 "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                 "--name", f"w{i}"], env=env, **quiet)
            self.workers.append(worker)
            self.processes.append(worker)
        with distributed.Client(self.address, set_as_default=False, timeout="30s") as client:
            client.wait_for_workers(workers, timeout=timeout)

    def close(self):
        for process in self.processes:
            if process.poll() is None:
                process.kill()
            process.wait(timeout=30)


SRC = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "src")


def kill_after_first_batch(monkeypatch, process):
    """SIGKILL ``process`` once the cluster has handed over its first batch: mid-run."""
    import signal

    from sensitube.core import _distributed

    original, killed = _distributed.iterate_batches, []

    def iterate(*args, **kwargs):
        for item in original(*args, **kwargs):
            if not killed:
                process.send_signal(signal.SIGKILL)
                process.wait(timeout=30)
                killed.append(item[0])
            yield item

    monkeypatch.setattr(_distributed, "iterate_batches", iterate)
    return killed


def test_a_worker_killed_mid_campaign_changes_nothing_and_a_lost_scheduler_is_one_line(
        tmp_path, monkeypatch, capsys):
    """Real processes: a scheduler and two workers on 127.0.0.1. One worker SIGKILLed
    during `validate --scheduler`: the run finishes and its summary is the in-process
    run's. Then the scheduler SIGKILLed during a run: exit 2, one line, nothing written."""
    import os
    import time

    scenario = tmp_path / "campaign.toml"
    scenario.write_text(CAMPAIGN)
    argv = ["validate", "--scenario", str(scenario), "--quiet"]
    assert main(argv + ["--out", str(tmp_path / "here")]) == 0
    cluster = RealCluster(tmp_path)
    try:
        killed = kill_after_first_batch(monkeypatch, cluster.workers[0])
        assert main(argv + ["--out", str(tmp_path / "there"), "--scheduler",
                            cluster.address]) == 0
        assert killed and cluster.workers[0].returncode == -9
        here, there = (json.loads((tmp_path / name / "summary.json").read_text())
                       for name in ("here", "there"))
        assert here["cases"] == there["cases"] and here["totals"] == there["totals"]
        capsys.readouterr()

        kill_after_first_batch(monkeypatch, cluster.scheduler)
        start = time.monotonic()
        assert main(argv + ["--out", str(tmp_path / "lost"), "--scheduler",
                            cluster.address]) == 2
        assert time.monotonic() - start < 60
        error = capsys.readouterr().err.strip()
        assert len(error.splitlines()) == 1 and "Traceback" not in error, error
        assert cluster.address in error and "scheduler" in error and "case" not in error
        assert not (tmp_path / "lost").exists()
        assert not [name for name in os.listdir(tmp_path) if name.startswith(".sensitube")]
    finally:
        cluster.close()

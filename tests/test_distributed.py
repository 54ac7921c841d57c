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

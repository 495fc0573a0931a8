"""The batch layer: local processes and Dask clusters give the undisturbed, sequential result."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fracjoint.sim.cli import main
from fracjoint.sim.core import batch, cluster, runs
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate

SWEEP = ["--sweep", "controller.Ki=0.2:0.8:6", "--sweep", "model.scale.m=0.8,1.3"]
SHORT = ["simulation.T=1.5", 'operator.method="oustaloup"']


def _scenarios(count=8, method="oustaloup"):
    sc = load_scenario(overrides=["simulation.T=1.5", f'operator.method="{method}"'])
    return [sc.updated({"controller.Ki": 0.2 + 0.1 * i, "model.scale.m": 0.8 + 0.05 * i,
                        "controller.estimates.Jm": 0.2 + 0.2 * i}) for i in range(count)]


def _no_wall(m):
    return {k: v for k, v in m.items() if k != "wall_s"}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.needs_cc
@pytest.mark.parametrize("method", ["oustaloup", "gl"])
def test_metrics_batch_equals_one_simulate_per_scenario(method):
    """Kept operators, Functions, reference and library, and one C call per run: the
    metrics of a fresh simulate() per scenario, bit for bit, on 1 and 2 workers."""
    scenarios = _scenarios(6, method)
    expected = [_no_wall(simulate(sc, "compiled", progress=False).metrics) for sc in scenarios]
    for workers in (1, 2):
        got = batch.run_metrics(scenarios, "compiled", workers=workers, progress=False)
        assert [_no_wall(m) for m in got] == expected
    assert len({m["e_max"] for m in expected}) == len(expected)  # the runs differ


def test_batch_results_equal_simulate_with_recordings():
    scenarios = _scenarios(3)[:2]
    results = batch.run_batch(scenarios, "casadi", workers=2, progress=False)
    for sc, res in zip(scenarios, results, strict=True):
        ref = simulate(sc, "casadi", progress=False)
        assert _no_wall(res.metrics) == _no_wall(ref.metrics)
        for name, values in ref.signals.items():
            assert np.array_equal(res.signals[name], values), name
        assert np.array_equal(res.task, ref.task) and np.array_equal(res.t, ref.t)


def test_kept_pieces_follow_the_structure():
    """A changed step, order or link length gets its own operators and reference."""
    sc = load_scenario(overrides=SHORT)
    a = runs.loop_for(sc)
    b = runs.loop_for(sc.updated({"controller.Ki": 0.9, "model.scale.m": 2.0}))
    same = [x is y for x, y in zip(a.operators, b.operators, strict=True)]
    assert same == [True, True] and a.reference is b.reference and a.step is b.step
    c = runs.loop_for(sc.updated({"simulation.dt": 2e-3}))
    d = runs.loop_for(sc.updated({"controller.lambda1": 0.6}))
    e = runs.loop_for(sc.updated({"model.scale.l": 1.05}))
    assert c.reference.q.shape[0] == 751 and c.operators[0] is not a.operators[0]
    assert d.operators[0] is not a.operators[0] and d.reference is a.reference
    assert e.reference is not a.reference and not np.array_equal(e.reference.q, a.reference.q)


def _dies_once(marker: str, items: list) -> list:
    """A task whose first run kills its worker process (a worker lost mid-batch)."""
    path = Path(marker)
    if 3 in items and not path.exists():
        path.write_text("died")
        os._exit(1)
    return [i * i for i in items]


def test_local_pool_restarts_after_a_worker_dies(tmp_path):
    marker = tmp_path / "marker"
    out = batch.map_chunks(_dies_once, str(marker), list(range(10)), workers=2, chunk=2,
                           progress=False)
    assert marker.exists() and out == [i * i for i in range(10)]


def test_a_worker_error_is_bad_input_in_the_caller(capsys):
    assert main(["simulate", "--sweep", "controller.Kp=-1,0.1"]) == 2
    assert "controller.Kp" in capsys.readouterr().err


def test_unreachable_scheduler_is_bad_input_naming_it(monkeypatch, capsys):
    pytest.importorskip("distributed")
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", 2.0)
    address = f"tcp://127.0.0.1:{_free_port()}"
    assert main(["simulate", *SWEEP, "--scheduler", address]) == 2
    err = capsys.readouterr().err
    assert address in err and "--scheduler" in err and "Traceback" not in err
    monkeypatch.setenv("FRACJOINT_SCHEDULER", address)
    assert main(["stability", "region", "--x", "controller.Kp=0.05:0.5:3", "--y",
                 "controller.Ki=0.1:1:3", "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert "FRACJOINT_SCHEDULER" in err and address in err
    assert main(["simulate", *SWEEP, "--scheduler", "not an address"]) == 2


def test_scheduler_without_the_extra_exits_3(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails
    assert main(["simulate", *SWEEP, "--scheduler", "tcp://127.0.0.1:8786"]) == 3
    assert "pip install 'fracjoint[dask]'" in capsys.readouterr().err


@pytest.mark.needs_cc
def test_a_local_cluster_batch_equals_the_local_run(tmp_path):
    distributed = pytest.importorskip("distributed")
    scenarios = _scenarios(6)
    local = batch.run_metrics(scenarios, "compiled", workers=1, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as lc:
        remote = batch.run_metrics(scenarios, "compiled", scheduler=lc.scheduler_address,
                                   progress=False)
        region_args = ["stability", "region", "--x", "controller.Kp=0.05:0.5:4", "--y",
                       "controller.Ki=0.1:1.5:3", "--json"]
        assert main([*region_args, "--out", str(tmp_path / "r1"),
                     "--scheduler", lc.scheduler_address]) == 0
    assert [_no_wall(m) for m in remote] == [_no_wall(m) for m in local]
    assert main([*region_args, "--out", str(tmp_path / "r2")]) == 0
    assert ((tmp_path / "r1" / "region.csv").read_text()
            == (tmp_path / "r2" / "region.csv").read_text())


def _wait(predicate, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow
@pytest.mark.needs_cc
def test_real_cluster_sweep_survives_a_killed_worker(tmp_path):
    """`dask scheduler` and two `dask worker` processes on 127.0.0.1 (their own, empty
    build cache: each builds the library itself); a sweep through --scheduler; one worker
    killed while chunks are running: the sweep completes and equals the local run."""
    pytest.importorskip("distributed")
    dask = Path(sys.executable).with_name("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "FRACJOINT_CACHE": str(tmp_path / "worker-cache")}
    servers, cli = [], None

    def start(*args):  # each in its own session: killing the group takes its children
        p = subprocess.Popen([str(dask), *args, "--no-dashboard", "--host", "127.0.0.1"],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        servers.append(p)
        return p

    sweep = ["simulate", "--backend", "compiled", "--json", "--sweep",
             "controller.Ki=0.2:0.9:48", "--set", "simulation.dt=1e-4", "--set",
             'operator.method="oustaloup"']  # 1e5 steps a run, 8 chunks of 6 runs
    try:
        import distributed

        start("scheduler", "--port", str(port))
        workers = [start("worker", address, "--nthreads", "1", "--death-timeout", "60")
                   for _ in range(2)]
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
            cli = subprocess.Popen([sys.executable, "-m", "fracjoint.sim.cli", *sweep,
                                    "--scheduler", address, "--out", str(tmp_path / "sweep")],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

            groups = client.run(os.getpgrp)  # worker address -> its process group
            victim = next(a for a, g in groups.items() if g == workers[0].pid)

            def running_on_victim():  # some chunks done, one running on the victim
                return client.run_on_scheduler(lambda dask_scheduler: (
                    sum(str(k).startswith("fracjoint-") for k in dask_scheduler.tasks) < 8
                    and any(str(ts.key).startswith("fracjoint-")
                            for ts in dask_scheduler.workers[victim].processing)))

            _wait(lambda: cli.poll() is None and running_on_victim(), 120,
                  "a chunk running on the worker to kill, after the first finished ones")
            os.killpg(workers[0].pid, signal.SIGKILL)
            out, err = cli.communicate(timeout=180)
        assert cli.returncode == 0, err
    finally:
        if cli is not None and cli.poll() is None:
            cli.kill()
        for p in servers:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)
    remote = json.loads(out)["runs"]
    local = json.loads(subprocess.run([sys.executable, "-m", "fracjoint.sim.cli", *sweep],
                                      capture_output=True, text=True, check=True).stdout)["runs"]
    assert len(remote) == 48
    assert [_no_wall(r) for r in remote] == [_no_wall(r) for r in local]
    assert list((tmp_path / "worker-cache").glob("*/libfracjoint-*.so"))  # built by a worker

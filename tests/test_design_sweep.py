"""Experiment design and sweeps on the simulated rigs."""
from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import models
import protocols
from app.services.design import DesignError, candidate_values, design
from app.services.run_traces import trace_from_run
from app.services.sweep import SweepError, plan_sweep, run_sweep
from models.design import predicted_precision
from models.fit import fit_model
from protocols.engine import Runner, RunOptions
from rigs import build_rig

REPO = Path(__file__).resolve().parents[1]
SIGMA = 2.0 * math.sqrt(2e-4 ** 2 + (20 / 65536) ** 2 / 12)  # sim-3d load cell, N


def test_predicted_precision_matches_a_linear_model_exactly():
    """For a purely elastic packing with a=1 (F = k u, linear in k) the prediction is the
    textbook σ²/Σu² for k (no offset) — an independent closed form."""
    t = np.linspace(0, 100, 1001)
    u = 1e-3 * t / 100
    params = models.SDVESParams(a=1.0, k=50.0, c=0.0, tau=10.0, w=0.0, b=0.0, u_c=1e-3)
    prec = predicted_precision(t, u, params, sigma=1e-3, free=("k",), offset=False)
    assert prec.stderr["k"] == pytest.approx(1e-3 / math.sqrt(np.sum(u ** 2)), rel=1e-12)


def test_candidate_values_and_bad_entries():
    vals = candidate_values("p1", ["rate", "hold=0 s,10 min"])
    assert vals["rate"] == pytest.approx([3e-5 * f for f in (0.25, 0.5, 1, 2, 4)])
    assert vals["hold"] == [0.0, 600.0]
    with pytest.raises(DesignError, match="did you mean 'rate'"):
        candidate_values("p1", ["rat"])
    with pytest.raises(DesignError, match="no values"):
        candidate_values("p1", ["rate="])
    with pytest.raises(DesignError, match="stress-controlled"):
        design("p7", models.preset("2d-6d"), vary=["pressure"], sigma=1e-3, sample_rate=10)
    with pytest.raises(DesignError, match="longer than the budget"):
        design("p1", models.preset("1a"), vary=["hold=5000"], sigma=1e-3, sample_rate=1,
               budget=3000)


def _run_and_fit(tmp_path, proto, name):
    rig = build_rig("sim-3d", seed=11)
    out = tmp_path / name
    res = Runner(rig, proto, RunOptions(out_dir=out)).run()
    assert res.status == "completed", res.reason
    return fit_model("sdves", trace_from_run(out), offsets=True)


@pytest.mark.slow
def test_designed_protocol_beats_table_one_and_predictions_hold(tmp_path):
    """On sim-3d (truth: set 1a) a protocol designed within Protocol 1's duration gives a fit
    with smaller standard errors than Table I's Protocol 1, and the predicted errors match
    the fitted ones within a factor 1.5."""
    truth = models.preset("1a")
    table1 = protocols.standard(1)
    d = design("p1", truth, vary=["rate=3e-5,6e-5,1.2e-4", "strain=0.03,0.04",
                                  "hold=0,500,1000,2000"],
               sigma=SIGMA, sample_rate=100.0, budget=table1.duration)
    best = d.best
    assert best.duration <= table1.duration
    reference = next(c for c in d.candidates if c.settings == {"rate": 3e-5, "strain": 0.03,
                                                                "hold": 1000.0})
    assert best.precision.criterion < reference.precision.criterion
    fit_best = _run_and_fit(tmp_path, best.protocol, "designed")
    fit_ref = _run_and_fit(tmp_path, table1, "table1")
    free = ("a", "k", "c", "tau", "w", "b")
    for fit, cand in ((fit_best, best), (fit_ref, reference)):
        for p in free:
            ratio = fit.stderr[p] / cand.precision.stderr[p]
            assert 1 / 1.5 <= ratio <= 1.5, (cand.settings, p, ratio)
    smaller = [p for p in free if fit_best.stderr[p] < fit_ref.stderr[p]]
    assert len(smaller) >= 5, smaller


def test_sweep_is_resumable_and_the_same_on_every_executor(tmp_path):
    vary = ["strain=0.01,0.02"]
    truth = ["params=1a,2b"]
    serial = plan_sweep("p4", "sim-3d", vary=vary + ["cycles=1"], truth=truth,
                        out=tmp_path / "a", seed=3)
    assert len(serial.points) == 4
    with cf.ThreadPoolExecutor(1) as ex:
        rows_a = run_sweep(serial, ex)
    pooled = plan_sweep("p4", "sim-3d", vary=vary + ["cycles=1"], truth=truth,
                        out=tmp_path / "b", seed=3)
    with cf.ProcessPoolExecutor(2) as ex:
        rows_b = run_sweep(pooled, ex)
    keys = ("peak_force", "final_force", "min_force", "samples")
    assert [[r[k] for k in keys] for r in rows_a] == [[r[k] for k in keys] for r in rows_b]
    assert rows_a[0]["peak_force"] < rows_a[1]["peak_force"]  # 1 % < 2 % strain
    # resumable: remove one point's result and a half-written run, re-run: only it runs again
    (tmp_path / "a/points/0002/point.json").unlink()
    ran = []
    with cf.ThreadPoolExecutor(1) as ex:
        again = run_sweep(serial, ex, lambda d, n, row, skipped: ran.append((row["index"],
                                                                             skipped)))
    assert sorted(ran) == [(0, True), (1, True), (2, False), (3, True)]
    assert [r["peak_force"] for r in again] == [r["peak_force"] for r in rows_a]
    with open(tmp_path / "a/sweep.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [row["truth.params"] for row in table] == ["1a", "2b", "1a", "2b"]
    assert json.loads((tmp_path / "a/sweep.json").read_text())["points"][3]["index"] == 3


def test_sweep_on_a_dask_cluster_gives_the_same_table(tmp_path):
    distributed = pytest.importorskip("distributed")
    plan = dict(vary=["strain=0.01,0.02", "cycles=1"], seed=5)
    local = plan_sweep("p4", "sim-3d", out=tmp_path / "local", **plan)
    with cf.ProcessPoolExecutor(1) as ex:
        rows_local = run_sweep(local, ex)
    # worker threads in this process, reached over loopback TCP by the CLI's client
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        proc = subprocess.run([sys.executable, "-m", "app.cli", "sweep", "p4", "--rig",
                               "sim-3d", "--vary", "strain=0.01,0.02", "--vary", "cycles=1",
                               "--seed", "5", "--scheduler", cluster.scheduler_address,
                               "--out", str(tmp_path / "dask")], cwd=REPO,
                              capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rows_dask = json.loads((tmp_path / "dask/sweep.json").read_text())["points"]
    assert [r["peak_force"] for r in rows_dask] == [r["peak_force"] for r in rows_local]


@pytest.mark.parametrize("kw,match", [
    (dict(vary=["strain"]), "expected KEY=VALUE"),
    (dict(truth=["heigth=0.08,0.09"]), "has no key 'heigth'"),
    (dict(truth=["params.G=1,2"]), "has no table 'params'"),
    (dict(vary=["strain=0.01", "strain=0.02"]), "given twice"),
])
def test_bad_sweeps_are_refused_before_running(tmp_path, kw, match):
    with pytest.raises(SweepError, match=match):
        plan_sweep("p4", "sim-3d", out=tmp_path, **kw)


def test_sweep_refuses_a_real_rig(tmp_path):
    with pytest.raises(SweepError, match="simulated rigs"):
        plan_sweep("p1", str(REPO / "drivers/rigs/lab-3d.toml"), out=tmp_path)


def test_sweep_out_is_absolute_before_points_go_to_workers(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sweep = plan_sweep("p4", "sim-3d", vary=["cycles=1,2"], out="rel")
    assert sweep.out == tmp_path / "rel"
    assert all(Path(p.folder).is_absolute() and Path(p.folder).parent.parent == tmp_path / "rel"
               for p in sweep.points)


def test_sweep_without_a_scheduler_or_a_worker_fails_with_what_to_do(monkeypatch):
    distributed = pytest.importorskip("distributed")
    from app.services import sweep as sweep_mod

    with pytest.raises(SweepError, match=r"no dask scheduler there \(connection refused\)"):
        sweep_mod.make_executor(scheduler="tcp://127.0.0.1:9")      # nothing listens there
    monkeypatch.setattr(sweep_mod, "WORKER_TIMEOUT", 1.0)
    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        with pytest.raises(SweepError, match=r"no worker joined within 1 s; start workers"):
            sweep_mod.make_executor(scheduler=cluster.scheduler_address)


@pytest.mark.parametrize("twice", [False, True])
def test_ctrl_c_stops_a_sweep_cleanly_and_it_resumes(tmp_path, twice):
    """SIGINT while points run: queued points are cancelled, running ones stopped, exit 130,
    no traceback, no worker left; a second SIGINT ends it at once (also 130). The same
    command then resumes and completes every point."""
    import os
    import signal

    args = [sys.executable, "-m", "app.entry", "sweep", "p1", "--rig", "sim-3d", "--vary",
            "rate=1e-4,2e-4,3e-4,4e-4", "--jobs", "2", "--out", str(tmp_path / "s")]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert "points on 2 local worker processes →" in proc.stdout.readline()   # planned
    os.kill(proc.pid, signal.SIGINT)
    if twice:
        os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True)
    assert children.stdout == ""
    done = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rows = json.loads((tmp_path / "s/sweep.json").read_text())["points"]
    assert [r["status"] for r in rows] == ["completed"] * 4


def test_design_drops_candidates_near_the_force_limit_and_marks_extrapolation():
    """12 % strain on P1 is predicted to reach ~36 N: beyond 80 % of sim-3d's 15 N trip, it
    is no candidate; 6 % stays, marked as beyond the paper's largest strain (5.5 %), and
    ranks after the strains the paper tested."""
    params = models.preset("1a")
    kw = dict(sigma=4e-4, sample_rate=10.0, force_ceiling=0.8 * 15.0)
    d = design("p1", params, vary=["strain=0.03,0.12"], **kw)
    assert [c.settings["strain"] for c in d.candidates] == [0.03]
    assert any("1 rejected: predicted peak force above 12 N" in n for n in d.notes)
    d = design("p1", params, vary=["strain=0.06,0.03"], **kw)
    assert [c.settings["strain"] for c in d.candidates] == [0.03, 0.06]
    assert d.candidates[0].extrapolation == ""
    assert d.candidates[1].extrapolation.startswith("extrapolation: strain 6 % > 5.5 %")
    assert d.candidates[1].peak_force > d.candidates[0].peak_force


@pytest.mark.parametrize("argv,expected", [([], None), (["--jobs", "1"], 1)])
def test_sweep_jobs_default_to_the_cores_of_this_process(monkeypatch, tmp_path, capsys, argv,
                                                          expected):
    """`softrig sweep` without --jobs runs one worker process per core this process may use
    (its CPU affinity), and says so; --jobs N still wins."""
    import os

    from app import cli
    from app.services import sweep as sweep_module

    cores = len(os.sched_getaffinity(0))
    seen = []

    def make_executor(jobs, scheduler=None):   # records the size asked for, runs nothing
        seen.append(jobs)
        return cf.ThreadPoolExecutor(max_workers=1)

    monkeypatch.setattr(sweep_module, "make_executor", make_executor)
    monkeypatch.setattr(sweep_module, "run_sweep", lambda sweep, executor, progress: [])
    assert cli.main(["sweep", "p4", "--rig", "sim-3d", "--out", str(tmp_path / "s")]
                    + argv) == 0
    want = cores if expected is None else expected
    assert seen == [want]
    assert sweep_module.default_jobs() == cores
    plural = "es" if want > 1 else ""
    assert f"on {want} local worker process{plural} " in capsys.readouterr().out

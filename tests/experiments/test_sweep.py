"""The sweep machinery with fake races (dependency injection): grid, ids, filters, resume, failures,
atomic writes, Ctrl-C, local process pool and Ray."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from llampc.errors import LlampcInputError
from llampc.experiments import sweep as sw
from llampc.experiments.outputs import read_csv

ROOT = Path(__file__).resolve().parents[2]


def fake_race(spec):
    """A deterministic fake race: lap times from the seed, a short trace."""
    t = np.arange(1, 11) * 0.02
    laps = [7.0 + 0.5 * spec.seed, 7.5, 8.0]
    return SimpleNamespace(
        summary={"track": spec.track, "controller": spec.controller, "seed": spec.seed, "lap_times_s": laps,
                 "laps_target": 3, "step_time_ms": {"median": 1.0 + spec.seed, "mean": 2.0}},
        trace={"t": t, "x": np.sin(t + spec.seed), "on_track": np.ones(10, bool)})


def crashing_race(spec):
    if spec.controller_key == "apacrace":
        raise RuntimeError(f"apacrace exploded at seed {spec.seed}")
    return fake_race(spec)


def tiny_grid(seeds=(0, 1)):
    return sw.paper_grid({"oval": "oval"}, seeds=seeds, experiments=(1,))


# -- grid, run ids, filters ---------------------------------------------------------------------------
def test_paper_grid_has_every_cell_once_with_distinct_ids():
    grid = sw.paper_grid({"ethz": "/x/ethz.csv", "ethzmobil": "/x/ethzmobil.csv"})
    assert len(grid) == 2 * 3 * 5 * 10
    assert len({s.run_id for s in grid}) == len(grid)
    keys = {(s.track, s.experiment, s.controller_key, s.seed) for s in grid}
    assert len(keys) == len(grid)
    lla = [s for s in grid if s.controller_key == "lla20k"]
    assert all(s.settings["bank_size"] == 20000 and s.settings["window"] == 10 for s in lla)
    oracle = [s for s in grid if s.controller_key == "oracle"]
    assert all("bank_size" not in s.settings for s in oracle)
    # the settings are valid RaceSettings
    from llampc.experiments.runner import RaceSettings
    RaceSettings(**lla[0].settings)


def test_paper_method_columns_carry_their_settings_over_the_grids():
    ctrls = sw.paper_controllers((20000, 10000), min_curvature=True)
    assert [c.key for c in ctrls][-2:] == ["oracle-mc", "lla20k-mc"]
    grid = sw.paper_grid({"ethz": "/x/ethz.csv"}, seeds=(0,), experiments=(1,), controllers=ctrls,
                         base={"max_time": 5.0}, tables={"planner": {"speed_scale": 0.9}, "mpc": {"horizon": 20}})
    by = {s.controller_key: s for s in grid}
    mc, lla = by["lla20k-mc"], by["lla20k"]
    assert mc.tables["planner"] == {"speed_scale": 0.9, "reference": "min-curvature"}  # merged per table
    assert mc.tables["mpc"] == {"horizon": 20} and mc.settings["max_time"] == 5.0
    assert mc.settings["model_top_k"] == 1 and mc.settings["gamma"] == 0.3
    assert mc.tables["lookback"] == sw.PAPER_METHOD_LOOKBACK and "lookback" not in by["oracle-mc"].tables
    assert lla.tables == {"planner": {"speed_scale": 0.9}, "mpc": {"horizon": 20}}  # the others untouched
    assert "model_top_k" not in lla.settings and by["oracle-mc"].tables["planner"]["reference"] == "min-curvature"
    assert len({s.run_id for s in grid}) == len(grid)


def test_run_id_names_the_run_and_changes_with_any_setting():
    a = sw.paper_grid({"ethz": "ethz.csv"}, seeds=[3], experiments=(2,))[1]
    assert a.controller_key == "lla20k"
    assert a.run_id.startswith("ethz-paper-exp2-lla20k-N20000-W10-s3-L3-")
    b = sw.paper_grid({"ethz": "ethz.csv"}, seeds=[3], experiments=(2,), base={"speed_scale": 0.8})[1]
    c = sw.paper_grid({"ethz": "/elsewhere/ethz.csv"}, seeds=[3], experiments=(2,))[1]
    assert b.run_id != a.run_id  # another setting, another run
    assert c.run_id == a.run_id  # the same track read from another folder is the same run


def test_sweep_grids_cover_the_values():
    n = sw.sweep_n_grid(("ethz", "ethz.csv"), range(2))
    assert sorted({s.bank_size for s in n}) == list(sw.SWEEP_N_VALUES)
    assert sw.SWEEP_N_VALUES[0] == 10 and sw.SWEEP_N_VALUES[-1] == 20000
    ratios = np.diff(np.log(sw.SWEEP_N_VALUES))
    assert np.allclose(ratios, ratios.mean(), rtol=0.05)  # log-spaced
    w = sw.sweep_w_grid(("ethz", "ethz.csv"), range(1))
    assert [s.window for s in w] == list(sw.SWEEP_W_VALUES) and {s.bank_size for s in w} == {20000}
    assert {s.scenario for s in n + w} == {"paper-exp1"} and {s.group for s in w} == {"sweep-w"}


def test_filters_select_and_reject():
    grid = sw.paper_grid({"ethz": "a.csv", "ethzmobil": "b.csv"}, seeds=range(3))
    sel = sw.filter_grid(grid, sw.parse_filters(["track=ethz,controller=lla20k"]))
    assert len(sel) == 3 * 3 and {(s.track, s.controller_key) for s in sel} == {("ethz", "lla20k")}
    sel = sw.filter_grid(grid, sw.parse_filters(["controller=oracle|apacrace", "experiment=3", "seed=2"]))
    assert {(s.controller_key, s.experiment, s.seed) for s in sel} == {("oracle", 3, 2), ("apacrace", 3, 2)} \
        and len(sel) == 4
    assert len(sw.filter_grid(grid, sw.parse_filters(["controller=lla"]))) == 2 * 3 * 2 * 3
    with pytest.raises(LlampcInputError, match="unknown key 'contoller'.*did you mean 'controller'"):
        sw.parse_filters(["contoller=oracle"])
    with pytest.raises(LlampcInputError, match="track=monza: matches no run"):
        sw.filter_grid(grid, sw.parse_filters(["track=monza"]))
    with pytest.raises(LlampcInputError, match="KEY=VALUE"):
        sw.parse_filters(["ethz"])


# -- resume, failures, atomicity ----------------------------------------------------------------------
def test_resume_skips_finished_runs_and_retries_failed(tmp_path):
    calls = []

    def counting(spec):
        calls.append(spec.run_id)
        return crashing_race(spec)

    grid = tiny_grid()
    first = sw.run_sweep(grid, tmp_path, run_fn=counting)
    assert len(calls) == len(grid) == 10
    assert len(first.failed) == 2 and not first.skipped
    calls.clear()
    second = sw.run_sweep(grid, tmp_path, run_fn=counting)
    assert sorted(calls) == sorted(first.failed)  # only the failed runs again
    assert len(second.skipped) == 8
    calls.clear()
    third = sw.run_sweep(grid, tmp_path, run_fn=fake_race)  # now they succeed
    assert sorted(third.ran) == sorted(first.failed) and not third.failed
    for rid in first.failed:  # the stale error.json is gone
        assert not (tmp_path / "runs" / rid / "error.json").exists()
        assert (tmp_path / "runs" / rid / "summary.json").is_file()
    assert sw.run_sweep(grid, tmp_path, run_fn=counting).ran == [] and calls == []
    assert len(sw.run_sweep(grid, tmp_path, run_fn=fake_race, rerun=True).ran) == 10


def test_a_crashing_run_is_recorded_and_the_sweep_goes_on(tmp_path):
    grid = tiny_grid()
    res = sw.run_sweep(grid, tmp_path, run_fn=crashing_race)
    done = [s for s in grid if sw.run_status(tmp_path, s) == "done"]
    failed = [s for s in grid if sw.run_status(tmp_path, s) == "failed"]
    assert len(done) == 8 and {s.controller_key for s in failed} == {"apacrace"}
    err = json.loads((tmp_path / "runs" / failed[0].run_id / "error.json").read_text())
    assert err["error"] == f"RuntimeError: apacrace exploded at seed {failed[0].seed}"
    assert "Traceback" in err["traceback"] and "crashing_race" in err["traceback"]
    assert err["spec"]["controller_key"] == "apacrace"
    assert res.errors[failed[0].run_id] == err["error"]
    s = json.loads((tmp_path / "runs" / done[0].run_id / "summary.json").read_text())
    assert s["run_id"] == done[0].run_id and s["spec"]["seed"] == done[0].seed
    tr = read_csv(tmp_path / "runs" / done[0].run_id / "trace.csv")
    np.testing.assert_allclose(tr["x"], np.sin(np.arange(1, 11) * 0.02 + done[0].seed))


def test_no_partial_summary_when_writing_fails(tmp_path, monkeypatch):
    """A failure while summary.json is being written leaves no summary.json (and no temp file)."""
    real_replace = os.replace

    def failing_replace(src, dst):
        if str(dst).endswith("summary.json"):
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", failing_replace)
    spec = tiny_grid((0,))[0]
    r = sw.execute_run(spec, tmp_path, fake_race)
    d = tmp_path / "runs" / spec.run_id
    assert r["status"] == "failed" and "No space left" in r["error"]
    assert not (d / "summary.json").exists()
    assert not [p for p in d.iterdir() if p.name.startswith(".")]  # temp files removed
    assert sw.run_status(tmp_path, spec) == "failed"
    monkeypatch.setattr(os, "replace", real_replace)
    assert sw.run_sweep([spec], tmp_path, run_fn=fake_race).ran == [spec.run_id]  # retried
    assert sw.run_status(tmp_path, spec) == "done"


_INTERRUPT_SCRIPT = """
import os, signal, sys, time
from types import SimpleNamespace
import numpy as np
from llampc.experiments import sweep as sw

# a terminal's Ctrl-C: started from a background job SIGINT is inherited as ignored, and Python then
# installs no KeyboardInterrupt handler; restore it so the test does not depend on how it was started
signal.signal(signal.SIGINT, signal.default_int_handler)

def race(spec):
    if spec.seed >= 2:
        time.sleep(60)      # in flight when Ctrl-C comes
    t = np.arange(1, 6) * 0.02
    return SimpleNamespace(summary={{"lap_times_s": [1.0]}}, trace={{"t": t}})

if __name__ == "__main__":
    grid = sw.paper_grid({{"oval": "oval"}}, seeds=range(4), experiments=(1,))
    grid = [s for s in grid if s.controller_key == "oracle"]
    try:
        sw.run_sweep(grid, sys.argv[1], run_fn=race, workers={workers})
    except KeyboardInterrupt:
        print("INTERRUPTED", flush=True)
        sys.exit(130)
"""


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_stops_cleanly_and_loses_only_runs_in_flight(tmp_path, workers):
    mod = tmp_path / "interrupt_mod.py"
    mod.write_text(textwrap.dedent(_INTERRUPT_SCRIPT.format(workers=workers)))
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT / "src")]))
    p = subprocess.Popen([sys.executable, str(mod), str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(list(out.glob("runs/*/summary.json"))) < 2:
            time.sleep(0.1)
        assert len(list(out.glob("runs/*/summary.json"))) == 2
        time.sleep(0.5)  # the slow runs are in flight
        os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
        stdout, stderr = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, stderr.decode()[-2000:]
    assert b"INTERRUPTED" in stdout
    assert b"Traceback" not in stderr  # workers do not spill tracebacks
    grid = [s for s in tiny_grid(range(4)) if s.controller_key == "oracle"]
    status = {s.seed: sw.run_status(out, s) for s in grid}
    assert status == {0: "done", 1: "done", 2: "pending", 3: "pending"}
    assert not list(out.glob("runs/**/.*.tmp"))
    res = sw.run_sweep(grid, out, run_fn=fake_race)  # resume: only the lost runs
    assert sorted(res.ran) == sorted(s.run_id for s in grid if s.seed >= 2) and len(res.skipped) == 2


# -- backends -----------------------------------------------------------------------------------------
def _summaries(out, grid):
    return {s.run_id: {k: v for k, v in json.loads((Path(out) / "runs" / s.run_id / "summary.json").read_text()).items()}
            for s in grid}


def test_local_process_pool_matches_in_process(tmp_path):
    grid = [s for s in tiny_grid() if s.controller_key == "lla20k"]
    assert len(grid) == 2
    serial = sw.run_sweep(grid, tmp_path / "serial", run_fn=fake_race, workers=1)
    pool = sw.run_sweep(grid, tmp_path / "pool", run_fn=fake_race, workers=2)
    assert not serial.failed and not pool.failed and sorted(pool.ran) == sorted(s.run_id for s in grid)
    assert _summaries(tmp_path / "serial", grid) == _summaries(tmp_path / "pool", grid)
    # failures in workers are recorded too
    res = sw.run_sweep([s for s in tiny_grid() if s.controller_key == "apacrace"], tmp_path / "pool",
                       run_fn=crashing_race, workers=2)
    assert len(res.failed) == 2 and all("exploded" in e for e in res.errors.values())


def test_ray_backend_runs_the_same_tasks(tmp_path):
    ray = pytest.importorskip("ray")
    grid = [s for s in tiny_grid() if s.controller_key == "oracle"] + \
           [s for s in tiny_grid((0,)) if s.controller_key == "apacrace"]
    assert len(grid) == 3
    try:
        res = sw.run_sweep(grid, tmp_path / "ray", run_fn=crashing_race, workers=2, backend="ray")
    finally:
        ray.shutdown()
    assert len(res.ran) == 3 and len(res.failed) == 1
    ok = [s for s in grid if s.controller_key == "oracle"]
    sw.run_sweep(ok, tmp_path / "local", run_fn=fake_race)
    assert _summaries(tmp_path / "ray", ok) == _summaries(tmp_path / "local", ok)
    err = json.loads((tmp_path / "ray" / "runs" / grid[-1].run_id / "error.json").read_text())
    assert "exploded" in err["error"]


def test_ray_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(LlampcInputError, match=r"--backend ray needs Ray: pip install"):
        sw.run_sweep(tiny_grid((0,))[:1], tmp_path, run_fn=fake_race, backend="ray")


def test_bad_backend_and_workers(tmp_path):
    with pytest.raises(LlampcInputError, match="backend 'dask'"):
        sw.run_sweep([], tmp_path, backend="dask")
    with pytest.raises(LlampcInputError, match="workers = 0"):
        sw.run_sweep([], tmp_path, workers=0)


def test_progress_reaches_a_log_as_lines_and_can_be_turned_off(tmp_path, capsys):
    grid = tiny_grid((0,))                                    # 5 controllers, apacrace fails
    sw.run_sweep([s for s in grid if s.controller_key == "oracle"], tmp_path, run_fn=fake_race)
    capsys.readouterr()
    sw.run_sweep(grid, tmp_path, run_fn=crashing_race)       # stderr is not a terminal here
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert "\r" not in err and err.endswith("\n") and len(lines) >= 2
    assert lines[0].startswith("sweep:   0% 0/4 runs") and "ETA" in lines[0]
    assert lines[-1].startswith("sweep: 100% 4/4 runs") and "1 failed, +1 already done" in lines[-1]
    sw.run_sweep(grid, tmp_path, run_fn=crashing_race, progress=False)
    assert capsys.readouterr().err == ""


class _Ref:
    def __init__(self, value):
        self.value = value


class _FakeRay:
    """A stand-in for the ``ray`` module: tasks run at once in this process; records ``init``."""

    def __init__(self):
        self.inits, self.cancelled, self.initialized = [], [], False

    def is_initialized(self):
        return self.initialized

    def init(self, **kw):
        from llampc.control.factory import BANK_THREADS_ENV

        self.inits.append((kw, os.environ.get("PYTHONPATH"), os.environ.get(BANK_THREADS_ENV)))
        self.initialized = True

    def remote(self, **options):
        def wrap(fn):
            return SimpleNamespace(remote=lambda *a: _Ref(fn(*a)))
        return wrap

    def wait(self, refs, num_returns=1):
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref):
        return ref.value

    def cancel(self, ref, force=False):
        self.cancelled.append(ref)


def test_ray_backend_with_a_stand_in_for_ray(tmp_path, monkeypatch):
    from llampc.control.factory import BANK_THREADS_ENV

    fake = _FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.delenv(BANK_THREADS_ENV, raising=False)
    before = os.environ.get("PYTHONPATH")
    grid = [s for s in tiny_grid() if s.controller_key in ("oracle", "apacrace")]
    res = sw.run_sweep(grid, tmp_path / "ray", run_fn=crashing_race, workers=3, backend="ray")
    assert sorted(res.ran) == sorted(s.run_id for s in grid) and len(res.failed) == 2
    (kw, pythonpath, threads), = fake.inits
    assert kw["num_cpus"] == 3 and kw["include_dashboard"] is False and "address" not in kw
    assert threads == "1" and pythonpath.split(os.pathsep)[0]     # what the local workers inherit
    assert os.environ.get("PYTHONPATH") == before and BANK_THREADS_ENV not in os.environ  # restored
    ok = [s for s in grid if s.controller_key == "oracle"]
    sw.run_sweep(ok, tmp_path / "local", run_fn=fake_race)
    assert _summaries(tmp_path / "ray", ok) == _summaries(tmp_path / "local", ok)
    fake = _FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    sw.run_sweep(ok, tmp_path / "cluster", run_fn=fake_race, backend="ray", ray_address="ray://head:10001")
    (kw, _, threads), = fake.inits
    assert kw["address"] == "ray://head:10001" and "num_cpus" not in kw and threads is None


def test_a_run_shared_by_two_groups_runs_once_and_counts_in_both(tmp_path):
    from llampc.experiments.report import load_runs, sweep_points

    paper = [s for s in tiny_grid((0,)) if s.controller_key == "lla20k"]
    sweep = sw.sweep_n_grid(("oval", "oval"), [0], (100, 20000))
    grid = sw.dedupe(paper + sweep)
    assert len(grid) == 3 and len(sw.dedupe(grid, across_groups=True)) == 2  # N=20000 is the paper's run
    calls = []
    res = sw.run_sweep(grid, tmp_path, run_fn=lambda s: calls.append(s.run_id) or SimpleNamespace(
        trace={"t": np.arange(2.0)}, summary={"mpc_cost_mean": float(s.bank_size)}))
    assert sorted(calls) == sorted(set(calls)) and len(calls) == 2 and len(res.grid) == 2
    pts = sweep_points(load_runs(grid, tmp_path), "sweep-n", "N")
    assert [(p[0], p[1]) for p in pts] == [(100, 100.0), (20000, 20000.0)]


def test_prior_sweep_grid_pairs_fixed_bank_and_fit_with_few_seeds_at_large_n():
    g = sw.prior_sweep_grid(("ethz", "ethz.csv"), range(3))
    n = [s for s in g if s.group == "sweep-prior-n" and s.controller == "lla"]
    w = [s for s in g if s.group == "sweep-prior-w" and s.controller == "lla"]
    assert sorted({s.bank_size for s in n}) == sorted(sw.PRIOR_SWEEP_N_VALUES)
    assert sorted({s.window for s in w}) == sorted(sw.PRIOR_SWEEP_W_VALUES) and {s.bank_size for s in w} == {20000}
    assert {s.scenario for s in g} == {"paper-exp2"}
    for s in n + w:
        assert s.tables["bank"]["prior"] == "paper"
        fixed = s.controller_key.endswith("-prior-fixed")
        assert fixed != bool(s.tables.get("refine", {}).get("enabled"))
        assert (s.settings.get("mu_top_k"), s.settings.get("model_top_k")) == ((1, 1) if fixed else (None, None))
        assert (s.tables.get("lookback", {}).get("mu_correct") == "off") == fixed  # the bank alone, uncorrected
    seeds = {}
    for s in n:
        seeds.setdefault((s.bank_size, s.controller_key.endswith("-fixed")), set()).add(s.seed)
    assert seeds[(1000000, True)] == seeds[(1000000, False)] == {0}
    assert seeds[(100000, True)] == seeds[(100, False)] == {0, 1, 2}
    assert n[0].bank_size == 1000000  # the slowest races start first
    oracles = [s for s in g if s.controller == "oracle"]
    assert {s.group for s in oracles} == {"sweep-prior-n", "sweep-prior-w"} and {s.seed for s in oracles} == {0}
    # the fit at N = 20000, W = 10 is the paper grid's lla20k-prior run: one race for both
    paper = sw.paper_grid({"ethz": "ethz.csv"}, range(3), experiments=(2,),
                          controllers=sw.paper_controllers(honest_prior=True))
    shared = {s.run_id for s in paper} & {s.run_id for s in g}
    assert {i.split("-s")[0] for i in shared} >= {"ethz-paper-exp2-lla20k-prior-N20000-W10", "ethz-paper-exp2-oracle"}

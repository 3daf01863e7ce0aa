"""``nmpc sweep``: axis expansion, the local pool and Ray end to end, resume, failed
jobs as rows, the results table's schema."""

from __future__ import annotations

import json
import math

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from nmpc import NmpcError
from nmpc.cli.main import app
from nmpc.data.artefact import sha256_file
from nmpc.data.runlog import read_run
from nmpc.plant_fmu.build import ensure_fmu
from nmpc.report import compute_metrics
from nmpc.workflows.sweep import (
    BASE_COLUMNS,
    METRIC_COLUMNS,
    TIMING_METRICS,
    builtin_sweep_names,
    expand_jobs,
    load_sweep,
    parse_sweep,
    read_results,
    run_sweep,
)

SHORT = {"scenarios.nominal.duration_s": 2.0}


def _sweep(**extra):
    data = {"name": "t", "workflow": "smoke", "set": dict(SHORT)} | extra
    return parse_sweep(data)


def test_product_expansion_and_dotted_fields() -> None:
    sw = _sweep(axes={"controller": ["jacobian", "oracle"], "controller.Np": [3, 4, 5]})
    jobs = expand_jobs(sw)
    assert len(jobs) == 6
    combos = {(j.controller, j.workflow["controller"]["Np"]) for j in jobs}
    assert combos == {(c, n) for c in ("jacobian", "oracle") for n in (3, 4, 5)}
    assert all(j.workflow["scenarios"]["nominal"]["duration_s"] == 2.0 for j in jobs)
    assert len({j.job_id for j in jobs}) == 6
    assert all(j.model_key is None for j in jobs)  # model-free controllers


def test_random_draws_reproducible_and_in_range() -> None:
    rnd = {"n": 5, "controller.Q": {"uniform": [0.5, 2.0]}, "controller.Nc": {"choice": [1, 2]}}
    a = expand_jobs(_sweep(axes={"seed": [0, 1]}, random=rnd, seed=3))
    b = expand_jobs(_sweep(axes={"seed": [0, 1]}, random=rnd, seed=3))
    c = expand_jobs(_sweep(axes={"seed": [0, 1]}, random=rnd, seed=4))
    assert len(a) == 10
    assert [j.axes for j in a] == [j.axes for j in b]
    assert [j.axes for j in a] != [j.axes for j in c]
    qs = [j.workflow["controller"]["Q"] for j in a]
    assert all(0.5 <= q <= 2.0 for q in qs) and len(set(qs)) == 5
    assert {j.workflow["controller"]["Nc"] for j in a} <= {1, 2}


def test_events_relative_and_absolute() -> None:
    ev = [[], [{"t": 1.0, "scale": {"Dv": 3.0}}], {"t": 1.0, "set": {"payload_mass": 5.0}}]
    jobs = expand_jobs(_sweep(axes={"events": ev}))
    got = [j.workflow["scenarios"]["nominal"]["events"] for j in jobs]
    base_dv = 0.2  # PlantConfig default, not changed by smoke/paper
    assert got[0] == []
    assert got[1] == [{"t": 1.0, "set": {"Dv": pytest.approx(3 * base_dv)}}]
    assert got[2] == [{"t": 1.0, "set": {"payload_mass": 5.0}}]


def test_a_table_value_sets_the_fields_of_a_section_it_names() -> None:
    from nmpc.workflows.schema import load_workflow

    base = load_workflow("smoke").to_dict()
    online = [{"method": "rls"}, {"method": "ekf", "process_noise": 1e-5}, {"enabled": False}]
    vary = [{"Dv": [1.0, 3.0]}]
    jobs = expand_jobs(_sweep(axes={"online": online, "collect.vary": vary}))
    assert len(jobs) == 3
    for j, given in zip(jobs, online, strict=True):
        got = j.workflow["online"]
        assert {k: got[k] for k in given} == given
        # every field the value does not name keeps the workflow's value
        assert {k: v for k, v in got.items() if k not in given} == {
            k: v for k, v in base["online"].items() if k not in given
        }
        # a field whose value is a table is replaced, not merged
        assert j.workflow["collect"]["vary"] == {"Dv": [1.0, 3.0]}
    assert len({j.job_id for j in jobs}) == 3
    # a nested section (one scenario) is merged too
    (job,) = expand_jobs(_sweep(axes={"scenarios.nominal": [{"description": "short"}]}))
    assert job.workflow["scenarios"]["nominal"]["description"] == "short"
    assert job.workflow["scenarios"]["nominal"]["duration_s"] == 2.0


def test_bad_sweep_files_name_the_problem() -> None:
    with pytest.raises(NmpcError, match="axes.controller: unknown controller"):
        _sweep(axes={"controller": ["nope"]})
    with pytest.raises(NmpcError, match="no field 'controler'"):
        expand_jobs(_sweep(axes={"controler.Np": [1]}))
    with pytest.raises(NmpcError, match="controller.Np"):
        expand_jobs(_sweep(axes={"controller.Np": [0]}))
    with pytest.raises(NmpcError, match="bogus: unknown key"):
        parse_sweep({"workflow": "smoke", "bogus": 1})


def test_builtin_sweeps_expand() -> None:
    names = builtin_sweep_names()
    assert {"robustness", "horizon", "layouts"} <= set(names)
    for n in names:
        sw = load_sweep(n)
        assert expand_jobs(sw)
    assert len(expand_jobs(load_sweep("layouts"))) == 60  # 20 layouts x neuro/jacobian/qpik
    assert len(expand_jobs(load_sweep("event_times_fast50"))) == 5  # five event times


def test_a_folder_named_like_a_builtin_sweep_does_not_shadow_it(tmp_path, monkeypatch) -> None:
    """A sweep's own output folders include ``layouts/``: in such a folder, ``nmpc sweep
    layouts`` still means the built-in sweep (it said "sweep file not found")."""
    (tmp_path / "layouts").mkdir()
    monkeypatch.chdir(tmp_path)
    assert load_sweep("layouts").name == "layouts"
    (tmp_path / "mine.toml").mkdir()
    with pytest.raises(NmpcError, match="sweep file not found"):
        load_sweep("mine.toml")


FOUR = {"controller": ["jacobian"], "scenario": ["nominal", "payload"], "controller.Q": [1.0, 2.0]}


def _check_table(out, n):
    table = pq.read_table(out / "results.parquet")
    assert table.num_rows == n
    names = set(table.schema.names)
    assert set(BASE_COLUMNS) <= names and set(METRIC_COLUMNS) <= names
    assert {"axis.controller", "axis.scenario", "axis.controller.Q"} <= names
    meta = json.loads(table.schema.metadata[b"nmpc.sweep"])
    assert meta["config"]["workflow"] == "smoke" and len(meta["sha256"]) == 64
    return read_results(out)


def test_local_pool_end_to_end_metrics_match_the_run_logs(tmp_path) -> None:
    sw = _sweep(axes=FOUR, set=SHORT | {"scenarios.payload.duration_s": 2.0})
    res = run_sweep(sw, tmp_path / "s", workers=2)
    assert (res.jobs, res.ran, res.failed) == (4, 4, 0)
    df = _check_table(tmp_path / "s", 4)
    assert (df["status"] == "ok").all()
    for _, r in df.iterrows():
        log = read_run(tmp_path / "s" / r["mcap_path"])
        assert log.sha256 == r["mcap_sha256"]
        m = compute_metrics(log)  # the table holds exactly what nmpc report computes
        for k in METRIC_COLUMNS:
            src = "status" if k == "run_status" else k
            if isinstance(m.get(src), (list, dict)):
                assert json.loads(r[k]) == m[src]
            elif m.get(src) is None or (isinstance(m[src], float) and math.isnan(m[src])):
                assert r[k] is None or (isinstance(r[k], float) and math.isnan(r[k]))
            else:
                assert r[k] == m[src], k
        assert log.metadata["scenario"] == r["axis.scenario"]
        assert json.loads(log.metadata["workflow"])["controller"]["Q"] == r["axis.controller.Q"]
    # the set of axis combinations is the product
    assert {(r["axis.scenario"], r["axis.controller.Q"]) for _, r in df.iterrows()} == {
        (s, q) for s in ("nominal", "payload") for q in (1.0, 2.0)
    }
    # an existing table is never overwritten by accident
    with pytest.raises(NmpcError, match="--resume"):
        run_sweep(sw, tmp_path / "s", workers=1)


def test_resume_runs_only_missing_jobs_and_failed_job_is_a_row(tmp_path) -> None:
    # min_clearance = 0.3 m: the path itself is too near an obstacle -> refused before the run
    axes = {"controller": ["jacobian"], "controller.min_clearance": [0.02, 0.3], "seed": [0, 1]}
    sw = _sweep(axes=axes)
    jobs = expand_jobs(sw, sha256_file(ensure_fmu()))
    out = tmp_path / "s"
    first = run_sweep(_sweep(axes=axes | {"seed": [0]}), out, workers=1)
    assert (first.ran, first.failed) == (2, 1)
    df = read_results(out)
    bad = df[df["axis.controller.min_clearance"] == 0.3].iloc[0]
    assert bad["status"] == "failed" and "min_clearance = 0.3 m" in bad["error"]
    assert bad["rms_tracking_error_m"] is None or math.isnan(bad["rms_tracking_error_m"])
    done_before = set(df["job_id"])
    # "interrupted": the full sweep resumed runs only the two jobs without a row
    res = run_sweep(sw, out, workers=1, resume=True)
    assert (res.jobs, res.skipped, res.ran) == (4, 2, 2)
    df2 = read_results(out)
    assert set(df2["job_id"]) == {j.job_id for j in jobs}
    assert done_before < set(df2["job_id"])
    again = run_sweep(sw, out, workers=1, resume=True)
    assert again.ran == 0 and again.skipped == 4
    # --retry-failed runs the two failed jobs again (they fail again: the same refusal)
    retry = run_sweep(sw, out, workers=1, resume=True, retry_failed=True)
    assert (retry.ran, retry.skipped, retry.failed) == (2, 2, 2)
    assert len(read_results(out)) == 4


def test_ray_gives_the_same_metrics_as_the_local_pool(tmp_path) -> None:
    pytest.importorskip("ray", reason="ray is an optional extra (pip install 'nmpc-arm[ray]')")
    sw = _sweep(axes={"controller": ["jacobian"], "controller.Q": [1.0, 2.0]})
    run_sweep(sw, tmp_path / "local", workers=2)
    res = run_sweep(sw, tmp_path / "ray", workers=2, use_ray=True)
    assert res.executor == "ray:local" and res.ran == 2
    a = read_results(tmp_path / "local").set_index("job_id").sort_index()
    b = read_results(tmp_path / "ray").set_index("job_id").sort_index()
    cols = [c for c in METRIC_COLUMNS if c not in TIMING_METRICS]
    assert a.index.tolist() == b.index.tolist()
    assert a[cols].equals(b[cols])  # bit-identical, timings aside


def test_cli_sweep_json_and_errors(tmp_path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(
        'workflow = "smoke"\n[set]\n"scenarios.nominal.duration_s" = 2.0\n'
        '[axes]\ncontroller = ["jacobian"]\n'
    )
    r = CliRunner().invoke(
        app, ["sweep", str(f), "--out", str(tmp_path / "o"), "--json", "-j", "1"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["jobs"] == 1 and doc["ran"] == 1 and doc["failed_total"] == 0
    r = CliRunner().invoke(app, ["sweep", str(f), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "error:" in r.stderr and "--resume" in r.stderr
    f.write_text('workflow = "smoke"\n[axes]\ncontroller = "jacobian"\n')
    r = CliRunner().invoke(app, ["sweep", str(f), "--out", str(tmp_path / "p")])
    assert r.exit_code == 2 and "axes.controller: must be a non-empty list" in r.stderr


def test_summary_table_shows_a_table_axis_as_key_value_pairs() -> None:
    import pandas as pd

    from nmpc.cli.sweep import _summary

    online = ['{"method": "rls"}', '{"enabled": false, "window": 1}']
    df = pd.DataFrame(
        {
            "axis.online": online,
            "status": ["ok", "ok"],
            "rms_tracking_error_m": [0.01, 0.02],
            "max_tracking_error_m": [0.02, 0.03],
            "min_clearance_m": [0.04, 0.03],
            "collision_count": [0, 1],
            "violation_count": [0, 2],
            "axis.controller": ["neuro", "neuro"],
        }
    )
    table = _summary(df, "t")
    cells = list(table.columns[0].cells)
    assert sorted(cells) == ["enabled=false window=1", 'method="rls"']


def test_report_on_a_sweep_directory(tmp_path) -> None:
    sw = _sweep(axes={"controller": ["jacobian"], "controller.min_clearance": [0.02, 0.3]})
    run_sweep(sw, tmp_path / "s", workers=1)
    r = CliRunner().invoke(app, ["report", str(tmp_path / "s")])
    assert r.exit_code == 0, r.output
    page = (tmp_path / "s" / "report" / "index.html").read_text()
    assert "by controller.min_clearance" in page and "Failed jobs" in page
    job = read_results(tmp_path / "s").query("status == 'ok'").iloc[0]
    assert f'href="../{job["mcap_path"]}"' in page  # worst case linked to its run
    assert (tmp_path / "s" / "report" / "box_controller_min_clearance.png").is_file()
    r = CliRunner().invoke(app, ["report", str(tmp_path / "s")])
    assert r.exit_code == 2 and "--force" in r.stderr


def test_layouts_made_once_by_the_driver_and_a_missing_one_is_a_row(tmp_path) -> None:
    """Random layouts are made before the jobs, once per seed: two controllers on one
    layout share it, and a seed with no feasible layout under the rules gives failed rows
    with the reason (no job searches for it again)."""
    fast = {"n_spheres": 0, "max_tries": 3}
    sw = _sweep(axes={"controller": ["jacobian", "qpik"]}, layouts={"n": 1, "rules": fast})
    res = run_sweep(sw, tmp_path / "ok", workers=1)
    assert res.failed == 0 and sum(p.startswith("layout:") for p in res.prepared) == 1
    df = read_results(tmp_path / "ok")
    assert df["axis.layout"].nunique() == 1 and (df["status"] == "ok").all()
    assert len(list((tmp_path / "ok" / "layouts").glob("*.json"))) == 1
    # impossible rules: the path must stay farther out than the arm reaches
    bad = fast | {"min_radius_from_base": 1.5, "max_tries": 1}
    sw = _sweep(axes={"controller": ["jacobian", "qpik"]}, layouts={"n": 1, "rules": bad})
    res = run_sweep(sw, tmp_path / "bad", workers=1)
    df = read_results(tmp_path / "bad")
    assert res.failed == 2 and (df["status"] == "failed").all()
    assert df["error"].str.contains("layout").all(), df["error"].tolist()


def test_a_layout_is_shared_by_settings_the_generator_does_not_read(tmp_path) -> None:
    """The layout cache is keyed by what the generator reads: a weight or horizon axis
    shares one layout per seed, a clearance axis does not."""
    from nmpc.workflows.sweep import _layout_cache

    rules = {"layouts": {"n": 2, "rules": {"n_spheres": 0}}}

    def caches(axes):
        return {_layout_cache(j.spec(), tmp_path) for j in expand_jobs(_sweep(axes=axes, **rules))}

    assert len(caches({"controller.posture_weight": [0.0, 0.1], "controller.Np": [3, 4]})) == 2
    assert len(caches({"controller.min_clearance": [0.02, 0.03]})) == 4


def _sleep_and_report(path: str) -> None:
    import os
    import time

    with open(path, "w") as f:
        f.write(str(os.getpid()))
    time.sleep(60)


def _driver(path: str) -> None:
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    from nmpc.workflows.sweep import _pool_init

    with ProcessPoolExecutor(
        1, mp_context=mp.get_context("spawn"), initializer=_pool_init, initargs=(os.getpid(),)
    ) as pool:
        pool.submit(_sleep_and_report, path).result()


def test_pool_workers_exit_when_the_driver_is_killed(tmp_path) -> None:
    """A killed sweep leaves no worker running on (it would write the runs a resumed sweep
    runs again)."""
    import multiprocessing as mp
    import os
    import time

    path = tmp_path / "worker.pid"
    driver = mp.get_context("spawn").Process(target=_driver, args=(str(path),))
    driver.start()
    t0 = time.time()
    while not (path.exists() and path.read_text()) and time.time() - t0 < 60:
        time.sleep(0.1)
    worker = int(path.read_text())
    os.kill(worker, 0)  # running
    driver.kill()
    driver.join()
    t0 = time.time()
    alive = True
    while alive and time.time() - t0 < 10:
        time.sleep(0.2)
        try:
            os.kill(worker, 0)
            with open(f"/proc/{worker}/stat") as f:  # a zombie is gone too
                alive = f.read().split()[2] != "Z"
        except (ProcessLookupError, FileNotFoundError):
            alive = False
    assert not alive, "the worker outlived its driver"


def test_summary_ratios_pair_each_job_with_its_reference_on_the_same_axes() -> None:
    """``vs_oracle`` / ``vs_oracle_late``: each job's RMS over that of the reference job with
    the same other axes, median per group; none where the reference did not run or failed."""
    import pandas as pd

    from nmpc.workflows.sweep import summarize

    rows = []
    rms = {
        ("a", "oracle"): 2.0,
        ("a", "oracle_late"): 3.0,
        ("a", "neuro"): 6.0,
        ("b", "oracle"): 4.0,
        ("b", "neuro"): 5.0,
        ("c", "neuro"): 1.0,  # no reference ran
        ("d", "oracle"): 1.0,  # the reference failed
        ("d", "neuro"): 2.0,
    }
    for (scen, ctrl), v in rms.items():
        rows.append(
            {
                "axis.scenario": scen,
                "axis.controller": ctrl,
                "status": "error" if (scen, ctrl) == ("d", "oracle") else "ok",
                "rms_tracking_error_m": v,
                "max_tracking_error_m": v,
                "min_clearance_m": 0.04,
                "collision_count": 0,
                "violation_count": 0,
            }
        )
    got = {(g["scenario"], g["controller"]): g for g in summarize(pd.DataFrame(rows))}
    assert got[("a", "neuro")]["vs_oracle"] == pytest.approx(3.0)
    assert got[("a", "neuro")]["vs_oracle_late"] == pytest.approx(2.0)
    assert got[("a", "oracle_late")]["vs_oracle"] == pytest.approx(1.5)
    assert got[("a", "oracle")]["vs_oracle"] is None  # not against itself
    assert got[("b", "neuro")]["vs_oracle"] == pytest.approx(1.25)
    assert got[("b", "neuro")]["vs_oracle_late"] is None
    assert got[("c", "neuro")]["vs_oracle"] is None
    assert got[("d", "neuro")]["vs_oracle"] is None

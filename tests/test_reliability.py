"""Bad input and hostile environments: names that would escape the output tree, two runs on
one output directory, damaged cached artefacts, sizes and non-finite values, model files
that load but cannot run, mismatched datasets, errors that must stay one line, leftovers
and file modes, and timing-independent content hashes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from _model_data import make_dataset, small_workflow
from typer.testing import CliRunner

from nmpc import NmpcError
from nmpc.cli.main import app
from nmpc.data.artefact import (
    ArtefactError,
    atomic_dir,
    atomic_path,
    check_under,
    output_lock,
    safe_name,
)
from nmpc.workflows.schema import WorkflowError, load_workflow, parse_workflow

torch.set_num_threads(1)
runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]


def _one_line_error(res, exit_code: int = 2) -> str:
    """The single ``error:`` line of a failed CLI call (and no traceback)."""
    assert res.exit_code == exit_code, (res.exit_code, res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    err = res.stderr.strip()
    assert "Traceback" not in res.output
    assert err.startswith("error: "), err
    assert len(err.splitlines()) == 1, err
    return err


def _toml(tmp: Path, text: str, name: str = "wf.toml") -> Path:
    p = tmp / name
    p.write_text(textwrap.dedent(text), encoding="utf-8")
    return p


# -- 1. names and paths ----------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    ["../../../../x", "a/b", "a\\b", "", ".", "..", ".hidden", "-x", "a b", "x" * 65, "a\0b", "é"],
)
def test_safe_name_refuses(name):
    with pytest.raises(ArtefactError):
        safe_name(name)


@pytest.mark.parametrize("name", ["paper", "smoke-2", "a.b_c", "X" * 64])
def test_safe_name_accepts(name):
    assert safe_name(name) == name


def test_safe_name_refuses_non_strings():
    with pytest.raises(ArtefactError, match="string"):
        safe_name(3)


@pytest.mark.parametrize("bad", ["../../../../x", "a/b", "/tmp/x", "a\\u0000b", ""])
def test_workflow_name_cannot_become_a_path(tmp_path, monkeypatch, bad):
    monkeypatch.chdir(tmp_path)
    wf = _toml(tmp_path, f'name = "{bad}"\n[collect]\nepisodes = 2\nsteps_per_episode = 5\n')
    err = _one_line_error(runner.invoke(app, ["collect", str(wf), "--quiet"]))
    assert "name" in err
    written = list(tmp_path.rglob("*.parquet")) + list(Path("/tmp").glob("x.parquet"))
    assert not written


def test_scenario_name_cannot_become_a_path(tmp_path):
    wf = _toml(
        tmp_path,
        """
        extends = "smoke"
        [scenarios."../../escape"]
        duration_s = 1.0
        [simulate]
        scenarios = ["../../escape"]
        """,
    )
    err = _one_line_error(runner.invoke(app, ["pipeline", str(wf), "-o", str(tmp_path / "o")]))
    assert "scenario name" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "ref", ["../workflows/paper", "../controller/kinds", "/etc/nmpc-no-such", "paper/../paper"]
)
def test_extends_without_toml_is_only_a_builtin_name(tmp_path, ref):
    wf = _toml(tmp_path, f'extends = "{ref}"\n')
    with pytest.raises(WorkflowError, match="no workflow"):
        load_workflow(wf)


def test_extends_builtin_and_relative_file_still_work(tmp_path):
    base = _toml(tmp_path, 'extends = "paper"\nname = "base"\nTs = 0.25\n', "base.toml")
    child = _toml(tmp_path, f'extends = "{base.name}"\nname = "child"\n', "child.toml")
    wf = load_workflow(child)
    assert (wf.name, wf.Ts) == ("child", 0.25)


def test_builtin_lookup_refuses_paths():
    from nmpc.workflows.schema import builtin_workflow

    with pytest.raises(WorkflowError):
        builtin_workflow("../workflows/paper")
    with pytest.raises(WorkflowError):
        load_workflow("paper\0")


def test_check_under(tmp_path):
    root = tmp_path / "out"
    root.mkdir()
    assert check_under(root, root / "runs" / "a.mcap")
    with pytest.raises(ArtefactError, match="outside"):
        check_under(root, root / ".." / "x.mcap")
    (root / "link").symlink_to(tmp_path)
    with pytest.raises(ArtefactError, match="outside"):
        check_under(root, root / "link" / "x.mcap")


# -- 2. one run per output directory -----------------------------------------------------


def test_output_lock_refuses_a_second_holder(tmp_path):
    with (
        output_lock(tmp_path),
        pytest.raises(ArtefactError, match="another nmpc run"),
        output_lock(tmp_path),
    ):
        pass
    with output_lock(tmp_path):  # released
        pass


def test_second_pipeline_on_one_directory_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from nmpc.data.artefact import output_lock\n"
            f"with output_lock({str(out)!r}):\n"
            "    print('locked', flush=True)\n"
            "    time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        res = runner.invoke(app, ["pipeline", "smoke", "-o", str(out), "--quiet"])
        err = _one_line_error(res)
        assert "another nmpc run" in err
        assert not (out / "manifest.json").exists()
    finally:
        holder.kill()
        holder.wait()
    # a killed holder releases the lock
    with output_lock(out):
        pass


# -- 3. damaged cached artefacts ---------------------------------------------------------


@pytest.fixture
def fake_pipeline(tmp_path, monkeypatch):
    from test_pipeline import TOML, Fakes

    fakes = Fakes(tmp_path)
    fakes.install(monkeypatch)
    wf_file = tmp_path / "tiny.toml"
    wf_file.write_text(TOML.format(rms=0.05))
    return fakes, load_workflow(wf_file), tmp_path / "out"


def test_truncated_run_is_rerun_not_reused(fake_pipeline):
    from nmpc.workflows.pipeline import run_pipeline

    fakes, wf, out = fake_pipeline
    run_pipeline(wf, out, quiet=True)
    run = sorted((out / "runs").glob("nominal-neuro-*.mcap"))[0]
    data = run.read_bytes()
    run.write_bytes(data[: len(data) // 3])
    fakes.calls.clear()
    messages: list[str] = []
    res = run_pipeline(wf, out, quiet=True, log=messages.append)
    assert res.damaged == ["simulate:nominal:neuro"]
    # the rewritten run has the same key and bytes: the report made from it stays valid
    assert fakes.calls == ["simulate:nominal:neuro"]
    assert run.read_bytes() == data
    assert any("damaged" in m and "simulate:nominal:neuro" in m for m in messages)
    # the next run trusts the rewritten file again
    fakes.calls.clear()
    assert run_pipeline(wf, out, quiet=True).ran == []


def test_damaged_model_and_manifest_entry(fake_pipeline):
    from nmpc.workflows.pipeline import run_pipeline

    fakes, wf, out = fake_pipeline
    run_pipeline(wf, out, quiet=True)
    model_json = next((out / "models").glob("*/model.json"))
    model_json.write_text('{"edited": true}')
    fakes.calls.clear()
    res = run_pipeline(wf, out, quiet=True)
    assert "train" in res.damaged and fakes.calls[0] == "train"
    # an entry without a recorded sha256 is not trusted either
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["artefacts"]["collect"]["sha256"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    fakes.calls.clear()
    run_pipeline(wf, out, quiet=True)
    assert fakes.calls[0] == "collect"


def test_only_refuses_a_damaged_upstream(fake_pipeline):
    from nmpc.workflows.pipeline import run_pipeline

    _, wf, out = fake_pipeline
    run_pipeline(wf, out, quiet=True)
    ds = next((out / "datasets").glob("*.parquet"))
    ds.write_bytes(b"garbage")
    with pytest.raises(NmpcError, match="changed since it was written"):
        run_pipeline(wf, out, quiet=True, only=["report"])


@pytest.mark.parametrize("doc", ["[1, 2]", "null", "not json"])
def test_manifest_that_is_not_an_object_only_costs_a_rerun(fake_pipeline, doc):
    from nmpc.workflows.pipeline import run_pipeline

    fakes, wf, out = fake_pipeline
    run_pipeline(wf, out, quiet=True)
    (out / "manifest.json").write_text(doc)
    fakes.calls.clear()
    run_pipeline(wf, out, quiet=True)
    assert "collect" in fakes.calls


# -- 4. and 5. bounds and non-finite values in the workflow ------------------------------


@pytest.mark.parametrize(
    ("data", "key", "limit"),
    [
        ({"collect": {"episodes": 1_000_000_000}}, "collect.episodes", "100000"),
        ({"collect": {"episodes": 100_000, "steps_per_episode": 1000}}, "collect", "2000000"),
        ({"controller": {"Np": 10_000, "Nc": 1}}, "controller.Np", "100"),
        ({"simulate": {"log_rate_hz": 1e12}}, "simulate.log_rate_hz", "10000"),
        ({"model": {"hidden": [400_000_000]}}, "model.hidden", "1024"),
        ({"model": {"hidden": [4] * 9}}, "model.hidden", "8"),
        ({"scenarios": {"nominal": {"duration_s": 1e9}}}, "duration_s", "1000000"),
        (
            {
                "Ts": 0.001,
                "plant": {"solver_step": 1e-4},
                "scenarios": {"nominal": {"duration_s": 200.0}},
            },
            "steps",
            "100000",
        ),
        ({"seed": 10**20}, "seed", "4294967295"),
        ({"train": {"max_epochs": 10**9}}, "train.max_epochs", "100000"),
        ({"online": {"window": 10**9}}, "online.window", "100000"),
    ],
)
def test_upper_bounds_name_key_and_limit(data, key, limit):
    with pytest.raises(WorkflowError) as exc:
        parse_workflow(data)
    assert key in str(exc.value) and limit in str(exc.value), str(exc.value)


@pytest.mark.parametrize(
    "toml",
    [
        "[controller]\nDP_min = nan",
        "[controller]\nDO_min = -inf",
        "[controller]\nV_max = inf",
        "[plant]\nV_max = nan",
        "[scenarios.nominal]\nduration_s = inf",
        "[simulate]\nlog_rate_hz = inf",
        "[path]\nwaypoints = [[0.5, 0.0, nan], [0.5, 0.1, 0.2]]",
        "[simulate]\nq0_deg = [0.0, 0.0, inf, 0.0]",
        "[checks]\nmin_clearance_m = nan",
        "Ts = nan",
    ],
)
def test_non_finite_values_are_refused_in_one_line(tmp_path, toml):
    wf = _toml(tmp_path, 'extends = "smoke"\n' + toml + "\n")
    err = _one_line_error(
        runner.invoke(app, ["collect", str(wf), "-o", str(tmp_path / "d.parquet")])
    )
    assert "finite" in err
    assert not (tmp_path / "d.parquet").exists()


def test_collect_refuses_what_does_not_fit_in_memory():
    from nmpc.data.collect import check_memory, dataset_estimate

    cfg = small_workflow(episodes=100, steps=1000).collect
    rows, need = dataset_estimate(cfg)
    assert rows == 100_000 and need > rows * 8 * 30
    check_memory(cfg, available=need + 1)
    with pytest.raises(NmpcError, match="GB of memory"):
        check_memory(cfg, available=need - 1)


# -- 4.-6. model files ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("d") / "ds.parquet", episodes=4, steps=30)


@pytest.fixture(scope="module")
def model_dir(dataset, tmp_path_factory) -> Path:
    from nmpc.controller.train import train

    out = tmp_path_factory.mktemp("m") / "model"
    return train(dataset, small_workflow(max_epochs=3), out, seed=0, quiet=True)


def _edited_model(model_dir: Path, tmp: Path, edit) -> Path:
    import shutil

    dst = tmp / "edited"
    shutil.copytree(model_dir, dst)
    doc = json.loads((dst / "model.json").read_text())
    text = edit(doc)
    (dst / "model.json").write_text(text if isinstance(text, str) else json.dumps(doc))
    return dst


def _set_stat(name, i, j, value):
    def edit(doc):
        doc["normalisation"][name][i][j] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (_set_stat("x_std", 0, 0, 0.0), "x_std must be > 0"),
        (_set_stat("y_std", 1, 0, -1.0), "y_std must be > 0"),
        (_set_stat("x_mean", 2, 3, float("nan")), "cannot read"),  # json.dumps writes NaN
        (lambda d: d.update(hidden=[400_000_000]), "hidden.*1024"),
        (lambda d: d.update(hidden="10"), "hidden must be a list"),
        (lambda d: d.update(Ts=0.0), "Ts must be"),
        (lambda d: d.update(Ts="0.5"), "Ts must be a number"),
        (lambda d: d.pop("normalisation"), "missing key"),
        (lambda d: "[1, 2, 3]", "JSON object"),
        (lambda d: '{"format": Infinity}', "non-finite"),
    ],
)
def test_model_files_that_cannot_run_are_refused_on_load(model_dir, tmp_path, edit, match):
    from nmpc.controller.model import ModelError, load_model

    bad = _edited_model(model_dir, tmp_path, edit)
    with pytest.raises(ModelError, match=match):
        load_model(bad)


def test_non_finite_weights_are_refused_on_load_and_save(model_dir, tmp_path):
    from safetensors.torch import load_file, save_file

    from nmpc.controller.model import ModelError, load_model, save_model

    bad = _edited_model(model_dir, tmp_path, lambda d: None)
    state = load_file(str(bad / "weights.safetensors"))
    key = sorted(state)[0]
    state[key][0] = float("inf")
    save_file(state, str(bad / "weights.safetensors"))
    with pytest.raises(ModelError, match="non-finite"):
        load_model(bad)
    model = load_model(model_dir)
    with torch.no_grad():
        next(model.parameters())[0] = float("nan")
    with pytest.raises(ModelError, match="non-finite"):
        save_model(model, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_model_json_never_holds_nan_or_infinity(model_dir, tmp_path):
    from nmpc.controller.model import load_model, save_model

    model = load_model(model_dir)
    out = save_model(model, tmp_path / "m", meta={"metrics": {"rmse": float("inf")}})
    text = (out / "model.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text)["metrics"]["rmse"] is None


def test_cli_simulate_refuses_a_zero_scale_model_in_one_line(model_dir, tmp_path):
    bad = _edited_model(model_dir, tmp_path, _set_stat("x_std", 0, 0, 0.0))
    res = runner.invoke(
        app, ["simulate", "paper", "--model", str(bad), "-o", str(tmp_path / "r.mcap"), "-q"]
    )
    assert "x_std" in _one_line_error(res)


def test_failed_learner_update_falls_back_and_is_reported():
    from nmpc.controller.closed_loop import ClosedLoopController

    class Broken:
        predictor = "old weights"

        def update(self, *a):
            raise NmpcError("online learner: a measurement has non-finite values")

    class Nmpc:
        predictor = None

    ctrl = ClosedLoopController(Nmpc(), Broken())
    z = np.zeros(4)
    ctrl.observe(z, z, z, z, z)
    assert ctrl.learn_error is not None and "non-finite" in ctrl.learn_error
    assert ctrl.nmpc.predictor == "old weights"


# -- 5. and 7. datasets --------------------------------------------------------------------


def _rewrite(src: Path, dst: Path, frame_edit=None, meta_edit=None) -> Path:
    import pyarrow.parquet as pq

    table = pq.read_table(src)
    meta = dict(table.schema.metadata)
    if frame_edit is not None:
        import pyarrow as pa

        frame = table.to_pandas()
        frame_edit(frame)
        table = pa.Table.from_pandas(frame, schema=table.schema, preserve_index=False)
    if meta_edit is not None:
        meta_edit(meta)
    pq.write_table(table.replace_schema_metadata(meta), dst)
    return dst


def test_absurd_dataset_values_are_refused(dataset, tmp_path):
    from nmpc.data.dataset import DatasetError, read_dataset

    def big_v(f):
        f.loc[3, "V2"] = 1e300

    bad = _rewrite(dataset, tmp_path / "big.parquet", frame_edit=big_v)
    with pytest.raises(DatasetError, match="'V2'.*1e\\+300.*limit 1000"):
        read_dataset(bad)
    cfg = _toml(tmp_path, 'extends = "paper"\n')
    res = runner.invoke(app, ["train", str(cfg), str(bad), "-o", str(tmp_path / "m")])
    assert "V2" in _one_line_error(res)


def test_metadata_seed_that_is_not_an_integer(dataset, tmp_path):
    from nmpc.data.dataset import DatasetError, read_dataset

    bad = _rewrite(
        dataset, tmp_path / "s.parquet", meta_edit=lambda m: m.update({b"nmpc.seed": b"abc"})
    )
    with pytest.raises(DatasetError, match="nmpc.seed must be an integer"):
        read_dataset(bad)


def test_train_refuses_a_dataset_of_another_Ts(dataset, tmp_path):
    cfg = _toml(tmp_path, 'extends = "paper"\nTs = 0.1\n')
    res = runner.invoke(app, ["train", str(cfg), str(dataset), "-o", str(tmp_path / "m")])
    err = _one_line_error(res)
    assert "Ts = 0.5 s" in err and "Ts = 0.1 s" in err
    assert not (tmp_path / "m").exists()


def test_train_refuses_a_time_column_of_another_Ts(dataset, tmp_path):
    from nmpc.controller.train import TrainError, load_transitions

    def strip_ts(m):
        wf = json.loads(m[b"nmpc.workflow"])
        del wf["Ts"]
        m[b"nmpc.workflow"] = json.dumps(wf).encode()

    def retime(f):
        f["t"] = f["k"] * 0.1

    bad = _rewrite(dataset, tmp_path / "t.parquet", frame_edit=retime, meta_edit=strip_ts)
    from nmpc.controller.train import check_dataset_fits

    tr = load_transitions(bad)[0]
    with pytest.raises(TrainError, match="time steps of Ts = 0.1 s"):
        check_dataset_fits(bad, tr, small_workflow())


# -- 8. one-line errors ----------------------------------------------------------------------


def test_train_output_equal_to_its_input(dataset, tmp_path):
    import shutil

    ds = tmp_path / "ds.parquet"
    shutil.copy(dataset, ds)
    before = ds.read_bytes()
    cfg = _toml(tmp_path, 'extends = "paper"\n')
    res = runner.invoke(app, ["train", str(cfg), str(ds), "-o", str(ds), "--force"])
    assert "is the input" in _one_line_error(res)
    assert ds.read_bytes() == before


@pytest.mark.parametrize("where", ["dir", "proc", "file-parent"])
def test_output_paths_that_cannot_be_written(tmp_path, where):
    wf = _toml(tmp_path, 'extends = "smoke"\n[collect]\nepisodes = 2\nsteps_per_episode = 5\n')
    if where == "dir":
        out = tmp_path / "adir"
        out.mkdir()
        args = ["--force"]
    elif where == "proc":
        out = Path("/proc/nmpc-no-such/ds.parquet")
        args = []
    else:
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "ds.parquet"
        args = []
    res = runner.invoke(app, ["collect", str(wf), "-o", str(out), "-q", *args])
    _one_line_error(res)
    if where == "dir":
        assert out.is_dir() and not list(out.iterdir())


def test_atomic_writes_refuse_the_other_file_type_and_leave_no_old(tmp_path):
    f = tmp_path / "x"
    f.write_text("file")
    with pytest.raises(ArtefactError, match="not a directory"), atomic_dir(f, force=True):
        pass
    d = tmp_path / "d"
    d.mkdir()
    with pytest.raises(ArtefactError, match="is a directory"), atomic_path(d, force=True):
        pass
    with atomic_dir(d, force=True) as tmp:
        (tmp / "a").write_text("new")
    assert (d / "a").read_text() == "new"
    assert f.read_text() == "file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "x"]


def test_mcap_with_run_topics_but_other_fields(tmp_path):
    from mcap.writer import Writer

    from nmpc.data.runlog import TOPICS, RunLogError, read_run

    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("nmpc.run", {"workflow": "{}"})
        for topic in TOPICS:
            sid = w.register_schema(name=topic, encoding="jsonschema", data=b"{}")
            ch = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            for i in range(3):
                w.add_message(ch, log_time=i, publish_time=i, data=json.dumps({"x": i}).encode())
        w.finish()
    with pytest.raises(RunLogError, match="run-log fields"):
        read_run(p)
    res = runner.invoke(app, ["report", str(p), "-o", str(tmp_path / "rep")])
    assert "run-log fields" in _one_line_error(res)


@pytest.mark.parametrize("seed", ["-1", "100000000000000000000", "4294967296"])
def test_simulate_seed_out_of_range(tmp_path, seed):
    res = runner.invoke(
        app,
        ["simulate", "smoke", "-c", "jacobian", "--seed", seed, "-o", str(tmp_path / "r.mcap")],
    )
    assert "seed" in _one_line_error(res)
    assert not list(tmp_path.iterdir())


def test_pipeline_seed_out_of_range(tmp_path):
    res = runner.invoke(
        app, ["pipeline", "smoke", "--seed", "100000000000000000000", "-o", str(tmp_path)]
    )
    assert "seed" in _one_line_error(res)


@pytest.mark.parametrize(
    "args",
    [
        ["bogus"],
        ["collect"],
        ["simulate", "smoke", "--seed", "1e20"],
        ["train", "x.parquet", "--no-such-option"],
        ["pipeline", "--only"],
    ],
)
def test_usage_errors_are_one_line(args):
    res = runner.invoke(app, args)
    _one_line_error(res)
    assert "╭" not in res.output


def test_help_and_version_still_exit_0():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and "nmpc-arm" in res.stdout
    assert runner.invoke(app, ["train", "--help"]).exit_code == 0


def _run_limited(args: list[str], limit: int, cwd: Path) -> subprocess.CompletedProcess:
    code = (
        "import resource, sys\n"
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n"
        "from nmpc.cli.main import main\n"
        f"sys.argv = ['nmpc', *{args!r}]\n"
        "main()\n"
    )
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300, env=env
    )


@pytest.mark.skipif(
    not hasattr(os, "setrlimit") and sys.platform != "linux", reason="needs RLIMIT_FSIZE"
)
def test_file_too_large_in_collect_and_train(dataset, tmp_path):
    wf = _toml(tmp_path, 'extends = "paper"\n[collect]\nepisodes = 4\nsteps_per_episode = 30\n')
    res = _run_limited(
        ["collect", str(wf), "-o", str(tmp_path / "d.parquet"), "-q"], 2000, tmp_path
    )
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("error: ") and len(res.stderr.strip().splitlines()) == 1, (
        res.stderr
    )
    assert not (tmp_path / "d.parquet").exists()
    res = _run_limited(
        ["train", str(wf), str(dataset), "-o", str(tmp_path / "m"), "-q"], 1000, tmp_path
    )
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("error: ") and len(res.stderr.strip().splitlines()) == 1, (
        res.stderr
    )
    assert not (tmp_path / "m").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


# -- 9. leftovers and modes ------------------------------------------------------------------


def test_partial_run_log_is_not_overwritten_without_force(tmp_path):
    from nmpc.data.runlog import RunWriter, partial_path

    out = tmp_path / "run.mcap"
    part = partial_path(out)
    part.write_bytes(b"what a crash left")
    wf = load_workflow("smoke").to_json()
    with pytest.raises(ArtefactError, match="interrupted"):
        RunWriter(out, {"workflow": wf})
    res = runner.invoke(app, ["simulate", "smoke", "-c", "jacobian", "-o", str(out), "-q"])
    assert "partial" in _one_line_error(res)
    assert part.read_bytes() == b"what a crash left"
    with RunWriter(out, {"workflow": wf}, force=True) as log:
        log.plant_state(0.0, np.zeros(4), np.zeros(4), np.zeros(3), 0.0, np.zeros((5, 3)))
    assert out.exists() and not part.exists()


def test_stale_temporaries_of_dead_writers_are_cleaned(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale_file = tmp_path / f".ds.parquet.{dead.pid}.abc123.tmp"
    stale_file.write_text("killed write")
    live = tmp_path / f".ds.parquet.{os.getpid()}.zzz.tmp"
    live.write_text("a write in progress")
    other = tmp_path / f".other.parquet.{dead.pid}.abc.tmp"
    other.write_text("another artefact's")
    (tmp_path / ".m.old").mkdir()
    stale_dir = tmp_path / f".m.{dead.pid}.q1.tmp"
    stale_dir.mkdir()
    with atomic_path(tmp_path / "ds.parquet") as tmp:
        tmp.write_text("x")
    with atomic_dir(tmp_path / "m") as tmp:
        (tmp / "a").write_text("x")
    assert not stale_file.exists() and not stale_dir.exists() and not (tmp_path / ".m.old").exists()
    assert live.exists() and other.exists()


def test_artefacts_have_the_umask_mode(model_dir, tmp_path):
    from nmpc.controller.model import load_model, save_model
    from nmpc.plant_fmu.build import build_fmu

    old = os.umask(0o022)
    try:
        out = save_model(load_model(model_dir), tmp_path / "m")
        fmu = build_fmu(tmp_path / "fmu")
    finally:
        os.umask(old)
    for f in (out / "weights.safetensors", out / "model.json", fmu):
        assert f.stat().st_mode & 0o777 == 0o644, (f, oct(f.stat().st_mode))
    assert out.stat().st_mode & 0o777 == 0o755


# -- 10. reproducible content hashes -----------------------------------------------------


def test_same_seed_same_content_hash(tmp_path):
    from nmpc.controller.closed_loop import simulate
    from nmpc.controller.train import train
    from nmpc.data.artefact import sha256_dir, sha256_file
    from nmpc.data.content import content_sha256
    from nmpc.report import make_report

    wf = small_workflow(episodes=3, steps=20, max_epochs=2)
    data = wf.to_dict()
    data["scenarios"] = {"nominal": {"duration_s": 1.5}}
    data["simulate"]["scenarios"] = ["nominal"]
    data["checks"]["min_learning_gain"] = {}  # its scenario is gone
    wf = parse_workflow(data)
    arts = []
    for i in range(2):
        d = tmp_path / f"r{i}"
        ds = make_dataset(d / "ds.parquet", episodes=3, steps=20, seed=7)
        m = train(ds, wf, d / "model", seed=7, quiet=True)
        run = simulate(wf, m, "nominal", "frozen", d / "run.mcap", seed=7, quiet=True)
        rep = make_report([run], d / "report", formats=("html",), dpi=30)
        arts.append((ds, m, run, rep))
    (ds0, m0, r0, p0), (ds1, m1, r1, p1) = arts
    # the files record how long things took ...
    assert sha256_dir(m0) != sha256_dir(m1)
    assert sha256_file(r0) != sha256_file(r1)
    # ... the content hash does not
    for a, b in ((ds0, ds1), (m0, m1), (r0, r1), (p0, p1)):
        assert content_sha256(a) == content_sha256(b), a
    # and it does see the content
    ds2 = make_dataset(tmp_path / "other.parquet", episodes=3, steps=20, seed=8)
    assert content_sha256(ds2) != content_sha256(ds0)
    doc = json.loads((m0 / "model.json").read_text())
    assert doc["dataset"]["content_sha256"] == content_sha256(ds0)
    assert read_run_meta(r0)["model_content_sha256"] == content_sha256(m0)


def read_run_meta(path: Path) -> dict:
    from nmpc.data.runlog import read_run

    return read_run(path).metadata


# -- fuzz: any bad TOML value is exit 2 and one line -------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if v != v:
            return "nan"
        if v in (float("inf"), float("-inf")):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def _leaf_keys() -> list[tuple[str, ...]]:
    from pydantic import BaseModel

    from nmpc.workflows.schema import Workflow

    keys: list[tuple[str, ...]] = []
    for name, f in Workflow.model_fields.items():
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            keys += [(name, sub) for sub in ann.model_fields]
        else:
            keys.append((name,))
    keys += [("scenarios", "nominal", "duration_s"), ("scenarios", "nominal", "events")]
    return keys


BAD_VALUES = [
    float("nan"),
    float("inf"),
    float("-inf"),
    1e300,
    -1e300,
    10**18,
    -(10**18),
    -1,
    0,
    "abc",
    "",
    "../../x",
    "a\u0000b",
    True,
    [],
    [1.0, float("nan")],
    [[1, 2]],
    {"a": 1},
    [{"t": float("inf"), "set": {}}],
]


def test_fuzz_workflow_values_give_one_line_and_exit_2(tmp_path):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    existing = tmp_path / "exists.parquet"
    existing.write_text("x")
    keys = _leaf_keys()
    assert len(keys) > 100
    tried: list[int] = [0]

    @settings(
        max_examples=250,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(
        st.lists(
            st.tuples(st.sampled_from(keys), st.sampled_from(BAD_VALUES)), min_size=1, max_size=3
        )
    )
    def one(edits):
        tables: dict[tuple[str, ...], dict[str, object]] = {}
        for key, value in edits:
            tables.setdefault(key[:-1], {})[key[-1]] = value
        lines = ['extends = "smoke"']
        lines += [f"{k[0]} = {_toml_value(v)}" for k, v in tables.get((), {}).items()]
        for table, kv in tables.items():
            if not table:
                continue
            lines.append("[" + ".".join(table) + "]")
            lines += [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in kv.items()]
        wf = tmp_path / "fuzz.toml"
        wf.write_text("\n".join(lines) + "\n", encoding="utf-8")
        res = runner.invoke(app, ["collect", str(wf), "-o", str(existing), "-q"])
        err = _one_line_error(res)
        tried[0] += 1
        non_finite = any(isinstance(v, float) and not np.isfinite(v) for _, v in edits)
        if "exists; pass --force" in err:  # accepted: only values that are valid somewhere
            assert not non_finite, (lines, err)

    one()
    assert tried[0] >= 100

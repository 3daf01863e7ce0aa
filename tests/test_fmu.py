"""The FMU file: build and cache, modelDescription, fmpy validation, a second importer, CLI."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from nmpc import NmpcError
from nmpc.cli.main import app
from nmpc.plant_fmu import build

SPEC_NAMES = {
    "input": [f"V{i}" for i in range(1, 5)],
    "output": [f"q{i}" for i in range(1, 5)]
    + [f"dq{i}" for i in range(1, 5)]
    + [f"ddq{i}" for i in range(1, 5)]
    + ["ee_x", "ee_y", "ee_z"],
    "fixed": [f"q{i}_0" for i in range(1, 5)] + [f"dq{i}_0" for i in range(1, 5)] + ["solver_step"],
    "tunable": [
        "payload_mass",
        "m2",
        "m3",
        "m4",
        "l2",
        "l3",
        "l4",
        "I1",
        "Ra",
        "KT",
        "KE",
        "Jm",
        "Bm",
        "r",
        "Dv",
        "Dd",
        "friction_eps",
        "V_max",
        "g",
    ],
}

runner = CliRunner()


def test_fmpy_validate_reports_no_problems(fmu_path):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []


def test_model_description_has_exactly_the_spec_variables(fmu_path):
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    got = {"input": [], "output": [], "fixed": [], "tunable": []}
    for v in md.modelVariables:
        key = v.causality if v.causality in ("input", "output") else v.variability
        got[key].append(v.name)
        assert v.type == "Real"
    assert got == SPEC_NAMES
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    # the header table and the XML agree (value references, starts)
    table = {v.name: v for v in build.variables()}
    for v in md.modelVariables:
        assert table[v.name].vr == v.valueReference
        if v.start is not None:
            assert float(v.start) == table[v.name].start


def test_fmu_archive_layout(fmu_path):
    names = set(zipfile.ZipFile(fmu_path).namelist())
    assert {
        "modelDescription.xml",
        "binaries/linux64/NmpcArm.so",
        "sources/model.c",
        "sources/fmi2.c",
        "sources/model.h",
    } <= names


def test_libcosimpy_gives_the_same_trajectory(fmu_path, plant, rng):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    vr = {v.name: v.vr for v in build.variables()}
    q0, dq0 = [0.1, 0.4, -0.5, 0.3], [0.2, 0.0, -0.1, 0.0]
    Vs = rng.uniform(-12, 12, (20, 4))
    ex = CosimExecution.from_step_size(int(0.1e9))  # ns
    idx = ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu_path), instance_name="arm"))
    man = CosimManipulator.create_override()
    obs = CosimObserver.create_last_value()
    ex.add_manipulator(man)
    ex.add_observer(obs)
    for i in range(4):
        ex.real_initial_value(idx, vr[f"q{i + 1}_0"], q0[i])
        ex.real_initial_value(idx, vr[f"dq{i + 1}_0"], dq0[i])
    ex.real_initial_value(idx, vr["payload_mass"], 3.0)
    out_vrs = [vr[f"q{i}"] for i in range(1, 5)] + [vr[f"dq{i}"] for i in range(1, 5)]
    in_vrs = [vr[f"V{i}"] for i in range(1, 5)]

    p = plant(params={"payload_mass": 3.0})
    p.reset(q0, dq0)
    worst = 0.0
    for V in Vs:
        assert man.slave_real_values(idx, in_vrs, V.tolist())
        assert ex.step()
        got = np.array(obs.last_real_values(idx, out_vrs))
        m = p.step(V, 0.1)
        worst = max(worst, np.max(np.abs(got - np.concatenate([m.q, m.dq]))))
    assert np.max(np.abs(m.q - q0)) > 0.1
    assert worst <= 1e-12, worst


def test_cache_reuses_and_hash_covers_sources(fmu_path, tmp_path, monkeypatch):
    assert build.ensure_fmu() == fmu_path
    assert fmu_path.parent.name == build.source_hash()[:16]
    monkeypatch.setenv("NMPC_CACHE_DIR", str(tmp_path / "cache"))
    p1 = build.ensure_fmu()
    assert p1.is_relative_to(tmp_path / "cache" / "fmu")
    mtime = p1.stat().st_mtime_ns
    assert build.ensure_fmu() == p1 and p1.stat().st_mtime_ns == mtime  # cached, not rebuilt


def test_build_out_dir_refuses_overwrite_without_force(tmp_path):
    p = build.build_fmu(tmp_path)
    assert p == tmp_path / "NmpcArm.fmu"
    with pytest.raises(NmpcError, match="exists; pass --force"):
        build.build_fmu(tmp_path)
    assert build.build_fmu(tmp_path, force=True) == p
    assert not [f for f in tmp_path.iterdir() if f.name.endswith(".tmp")]


def test_no_c_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    with pytest.raises(NmpcError, match="no C compiler found"):
        build.build_fmu(tmp_path)
    assert not (tmp_path / "NmpcArm.fmu").exists()


def test_cli_build_prints_path_last(tmp_path):
    res = runner.invoke(app, ["fmu", "build", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == str(tmp_path / "NmpcArm.fmu")
    res = runner.invoke(app, ["fmu", "build", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "error:" in res.output and "--force" in res.output


def test_cli_info_lists_variables(fmu_path):
    res = runner.invoke(app, ["fmu", "info", str(fmu_path)])
    assert res.exit_code == 0, res.output
    for name in ("V1", "ddq4", "ee_z", "payload_mass", "solver_step", "tunable", "rad/s"):
        assert name in res.output


def test_cli_validate(fmu_path, tmp_path):
    res = runner.invoke(app, ["fmu", "validate", str(fmu_path)])
    assert res.exit_code == 0 and "no problems" in res.output
    # an FMU whose modelDescription lost a start value must fail validation
    broken = tmp_path / "broken.fmu"
    with zipfile.ZipFile(fmu_path) as src, zipfile.ZipFile(broken, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = data.replace(b' start="0.5"', b"", 1)
            dst.writestr(item, data)
    res = runner.invoke(app, ["fmu", "validate", str(broken)])
    assert res.exit_code == 1 and "problem" in res.output


@pytest.mark.parametrize("cmd", ["info", "validate"])
def test_cli_bad_fmu_is_one_line_exit_2(cmd, tmp_path):
    res = runner.invoke(app, ["fmu", cmd, str(tmp_path / "missing.fmu")])
    assert res.exit_code == 2
    assert res.output.strip() == f"error: FMU not found: {tmp_path / 'missing.fmu'}"
    bad = tmp_path / "bad.fmu"
    bad.write_text("junk")
    res = runner.invoke(app, ["fmu", cmd, str(bad)])
    assert res.exit_code == 2 and res.output.startswith("error: not a valid FMU")
    assert len(res.output.strip().splitlines()) == 1


def test_built_fmu_gets_the_umask_mode(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        path = build.build_fmu(tmp_path)
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644

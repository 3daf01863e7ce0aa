"""``nmpc collect`` on the real FMU plant: rows, determinism, supervisor, coverage, CLI."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from typer.testing import CliRunner

from nmpc import __version__
from nmpc.cli.main import app
from nmpc.data.collect import collect
from nmpc.data.dataset import read_dataset
from nmpc.workflows.schema import WorkflowError, builtin_workflow, parse_workflow


def _workflow(**collect_over):
    base = builtin_workflow("paper").to_dict()
    base["collect"] = {**base["collect"], "episodes": 3, "steps_per_episode": 30, **collect_over}
    return parse_workflow(base, source="test")


@pytest.fixture(scope="module")
def arm(fmu_path):
    """One plant reused by every collection in this module."""
    from nmpc.plant_fmu.plant import Plant

    wf = builtin_workflow("paper")
    params = wf.plant.fmu_parameters()
    params.pop("solver_step")
    with Plant(fmu_path, params=params, solver_step=wf.plant.solver_step) as p:
        yield p


@pytest.fixture(scope="module")
def small(tmp_path_factory, arm):
    wf = _workflow()
    out = tmp_path_factory.mktemp("ds") / "small.parquet"
    collect(wf, out, seed=11, quiet=True, plant=arm)
    return wf, read_dataset(out)


def test_rows_chain_within_episodes(small):
    wf, ds = small
    f = ds.frame
    n_ep, n_k = wf.collect.episodes, wf.collect.steps_per_episode
    assert len(f) == n_ep * n_k
    np.testing.assert_array_equal(f["episode"].to_numpy(), np.repeat(np.arange(n_ep), n_k))
    np.testing.assert_array_equal(f["k"].to_numpy(), np.tile(np.arange(n_k), n_ep))
    np.testing.assert_allclose(f["t"].to_numpy(), f["k"].to_numpy() * wf.Ts)
    for e, g in f.groupby("episode"):
        for name in ("q", "dq"):
            cur = g[[f"{name}{i}" for i in range(1, 5)]].to_numpy()
            nxt = g[[f"{name}{i}_next" for i in range(1, 5)]].to_numpy()
            np.testing.assert_array_equal(nxt[:-1], cur[1:], err_msg=f"episode {e} {name}")
        # each episode starts at rest
        assert np.all(g[[f"dq{i}" for i in range(1, 5)]].to_numpy()[0] == 0.0)


def test_metadata(small, arm):
    wf, ds = small
    md = ds.metadata
    assert md["seed"] == 11
    assert md["fmu_sha256"] == arm.fmu_sha256
    assert md["workflow"] == wf.to_dict()
    assert md["version"] == __version__
    assert md["collect"]["samples"] == len(ds.frame)


def test_rows_are_true_transitions(small, arm):
    """Replaying a row on the plant from its (q, dq) with its V gives its (q_next, dq_next)."""
    wf, ds = small
    tr = ds.transitions()
    params = wf.plant.fmu_parameters()
    params.pop("solver_step")
    for i in np.random.default_rng(0).choice(len(tr), 8, replace=False):
        arm.reset(tr.q[i], tr.dq[i], params={**params, "payload_mass": tr.payload_mass[i]})
        m = arm.step(tr.V[i], wf.Ts)
        np.testing.assert_allclose(m.q, tr.q_next[i], atol=1e-9)
        np.testing.assert_allclose(m.dq, tr.dq_next[i], atol=1e-7)


def test_supervisor_keeps_box_and_speed(small):
    wf, ds = small
    tr = ds.transitions()
    c = wf.collect
    lo, hi = np.radians(c.q_low_deg), np.radians(c.q_high_deg)
    assert ds.metadata["collect"]["unresolved"] == 0
    for q in (tr.q, tr.q_next):
        assert np.all(q >= lo) and np.all(q <= hi)
    assert np.all(np.abs(tr.dq_next) <= np.radians(c.dq_max_deg_s))
    assert np.all(np.abs(tr.V) <= wf.plant.V_max)
    assert np.all(tr.payload_mass == wf.plant.payload_mass)  # random payload is off by default


def test_deterministic_by_seed(tmp_path, arm, small):
    wf, ds = small
    a = collect(wf, tmp_path / "a.parquet", seed=11, quiet=True, plant=arm)
    b = collect(wf, tmp_path / "b.parquet", seed=12, quiet=True, plant=arm)
    da, db = read_dataset(a), read_dataset(b)
    assert da.data_sha256 == ds.data_sha256  # byte-identical data pages
    assert da.frame.equals(ds.frame)
    assert db.data_sha256 != da.data_sha256
    assert not np.allclose(db.frame["V1"].to_numpy(), da.frame["V1"].to_numpy())


def test_random_payload(tmp_path, arm):
    wf = _workflow(random_payload=True, payload_max_kg=5.0, episodes=4, steps_per_episode=4)
    ds = read_dataset(collect(wf, tmp_path / "p.parquet", seed=3, quiet=True, plant=arm))
    per_ep = ds.frame.groupby("episode")["payload_mass"]
    assert (per_ep.nunique() == 1).all()
    masses = per_ep.first().to_numpy()
    assert np.all((masses >= 0) & (masses <= 5.0)) and len(set(masses)) == 4


def _fk(q: np.ndarray, l2=0.5, l3=0.4, l4=0.3) -> np.ndarray:
    """End-effector position, SPEC §1 (standard DH, alpha1 = 90 deg)."""
    q1, q2, q3, q4 = q
    rad = l2 * np.cos(q2) + l3 * np.cos(q2 + q3) + l4 * np.cos(q2 + q3 + q4)
    z = l2 * np.sin(q2) + l3 * np.sin(q2 + q3) + l4 * np.sin(q2 + q3 + q4)
    return np.array([np.cos(q1) * rad, np.sin(q1) * rad, z])


def _path_postures(wf) -> np.ndarray:
    """Elbow-up IK solutions of points along the paper path, wrist angles -60..-30 deg."""
    w = np.array(wf.path.waypoints + ((wf.path.waypoints[0],) if wf.path.closed else ()))
    pts = np.concatenate([np.linspace(w[i], w[i + 1], 12) for i in range(len(w) - 1)])
    sols = []
    for phi in np.radians([-60.0, -45.0, -30.0]):
        guess = np.radians([0.0, 90.0, -90.0, -40.0])
        for p in pts:
            res = least_squares(
                lambda q, p=p, phi=phi: np.r_[_fk(q) - p, q[1] + q[2] + q[3] - phi],
                guess,
                xtol=1e-12,
                ftol=1e-12,
            )
            assert np.linalg.norm(_fk(res.x) - p) < 1e-6 and res.x[2] < 0  # reached, elbow up
            sols.append(res.x)
            guess = res.x
    return np.array(sols)


def test_coverage_of_the_paper_path(tmp_path, arm):
    """The default excitation visits the joint ranges the rectangle path needs.

    Independent oracle: numerical IK (scipy) of points along the path. The
    dataset's per-joint range must contain every IK posture, and the needed
    range of each joint must be covered densely (every 5-degree bin visited at
    least 20 times), and most IK postures must have a sample within 0.35 rad.
    """
    wf = builtin_workflow("paper")  # the shipped collection settings, not a reduced copy
    ds = read_dataset(collect(wf, tmp_path / "c.parquet", quiet=True, plant=arm))
    q = ds.transitions().q
    need = _path_postures(wf)
    lo, hi = need.min(0), need.max(0)
    assert np.all(q.min(0) <= lo) and np.all(q.max(0) >= hi), (np.degrees(lo), np.degrees(hi))
    for j in range(4):
        edges = np.arange(lo[j], hi[j] + np.radians(5.0), np.radians(5.0))
        counts, _ = np.histogram(q[:, j], bins=edges)
        assert np.all(counts >= 20), (
            f"joint {j + 1}: sparse bins {np.degrees(edges[:-1][counts < 20])}"
        )
    # joint-space neighbours of the postures themselves (not only the marginals)
    nearest = np.array([np.min(np.linalg.norm(q - p, axis=1)) for p in need])
    assert np.mean(nearest < 0.35) > 0.9, np.percentile(nearest, [50, 90, 100])


def test_near_hold_samples_are_present(small):
    """The tracking controller moves slowly: many rows must be nearly at rest."""
    _, ds = small
    speed = np.abs(ds.transitions().dq_next).max(axis=1)
    assert np.mean(speed < np.radians(5.0)) > 0.1


def test_cli_writes_and_refuses_overwrite(tmp_path):
    wf_file = tmp_path / "wf.toml"
    wf_file.write_text('extends = "smoke"\n[collect]\nepisodes = 2\nsteps_per_episode = 5\n')
    out = tmp_path / "d.parquet"
    runner = CliRunner()
    res = runner.invoke(app, ["collect", str(wf_file), "--out", str(out), "--seed", "5", "--quiet"])
    assert res.exit_code == 0, res.output
    ds = read_dataset(out)
    assert len(ds.frame) == 10 and ds.metadata["seed"] == 5
    res = runner.invoke(app, ["collect", str(wf_file), "--out", str(out), "--quiet"])
    assert res.exit_code == 2 and "--force" in res.stderr
    res = runner.invoke(app, ["collect", str(wf_file), "--out", str(out), "--force"])
    assert res.exit_code == 0, res.output
    assert "10 samples" in res.stdout
    assert read_dataset(out).metadata["seed"] == 0  # the workflow's seed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.parquet", "wf.toml"]


def test_workers_give_the_same_rows(tmp_path, arm, small):
    wf, ds = small
    out = collect(wf, tmp_path / "w.parquet", seed=11, quiet=True, plant=arm, workers=2)
    dw = read_dataset(out)
    assert dw.data_sha256 == ds.data_sha256
    assert dw.metadata["collect"]["workers"] == 2


def test_vary_scales_parameters_per_episode(tmp_path, arm):
    """A degenerate range [3, 3] is the plant with the parameter tripled, exactly (the same
    transitions as collecting from that plant); a real range gives one factor per episode
    within it, shared by names joined with '+'."""
    base = _workflow(episodes=2, steps_per_episode=6)
    tripled = base.model_copy(
        update={"plant": base.plant.model_copy(update={"Dv": 3 * base.plant.Dv})}
    )
    varied = _workflow(episodes=2, steps_per_episode=6, vary={"Dv": (3.0, 3.0)})
    a = read_dataset(collect(tripled, tmp_path / "a.parquet", seed=5, quiet=True, plant=arm))
    b = read_dataset(collect(varied, tmp_path / "b.parquet", seed=5, quiet=True, plant=arm))
    n = read_dataset(collect(base, tmp_path / "n.parquet", seed=5, quiet=True, plant=arm))
    cols = [c for c in a.frame.columns if c.startswith(("q", "dq"))]
    np.testing.assert_array_equal(a.frame[cols].to_numpy(), b.frame[cols].to_numpy())
    assert not np.array_equal(a.frame[cols].to_numpy(), n.frame[cols].to_numpy())
    with pytest.raises(WorkflowError, match="not a plant parameter"):
        _workflow(vary={"payload_mass": (1.0, 2.0)})
    with pytest.raises(WorkflowError, match="appears twice"):
        _workflow(vary={"KT+KE": (0.5, 1.0), "KE": (1.0, 2.0)})


def test_nominal_episodes_are_the_last_and_keep_the_others_draws(tmp_path, arm):
    """The last `nominal_episodes` run on the plant as configured; the other episodes are
    exactly those of the same collection without them (their draws do not move)."""
    kw = {"random_payload": True, "payload_max_kg": 5.0, "episodes": 3, "steps_per_episode": 4}
    plain = _workflow(**kw)
    with_nom = _workflow(**kw, nominal_episodes=1)
    a = read_dataset(collect(plain, tmp_path / "a.parquet", seed=2, quiet=True, plant=arm)).frame
    b = read_dataset(collect(with_nom, tmp_path / "b.parquet", seed=2, quiet=True, plant=arm))
    b = b.frame
    assert b[b["episode"] == 2]["payload_mass"].eq(plain.plant.payload_mass).all()
    assert a[a["episode"] == 2]["payload_mass"].iloc[0] != plain.plant.payload_mass
    early_a, early_b = a[a["episode"] < 2], b[b["episode"] < 2]
    assert early_a.reset_index(drop=True).equals(early_b.reset_index(drop=True))


def test_payload_switches_change_the_plant_mid_episode(tmp_path, arm):
    """With `payload_switches`, each drawn episode carries on across new payloads: the rows
    before the first switch are those of the collection without switches (the excitation
    stream does not move), every row is a true transition of the plant its payload names
    (replayed on the plant, the row after a switch included), the rows after each switch
    are an episode of their own numbered after the collected ones, and the nominal
    episodes never switch."""
    kw = {"random_payload": True, "payload_max_kg": 20.0, "episodes": 3, "steps_per_episode": 24}
    plain = _workflow(**kw, nominal_episodes=1)
    wf = _workflow(**kw, nominal_episodes=1, payload_switches=2)
    a = read_dataset(collect(plain, tmp_path / "a.parquet", seed=4, quiet=True, plant=arm)).frame
    ds = read_dataset(collect(wf, tmp_path / "b.parquet", seed=4, quiet=True, plant=arm))
    b = ds.frame
    assert len(b) == len(a) == 3 * 24
    assert sorted(b["episode"].unique()) == [0, 1, 2, 3, 4, 5, 6]  # 3 collected + 2 x 2 switches
    for e in (0, 1):
        rows = b[(b["episode"] == e) | (b["episode"] >= 3) & (b.index // 24 == e)]
        assert len(rows) == 24 and rows["k"].tolist() == list(range(24))
        segs = rows["episode"].to_numpy()
        assert segs[0] == e and (np.diff(segs) >= 0).all()
        assert list(np.unique(segs[1:][np.diff(segs) > 0])) == [3 + 2 * e, 4 + 2 * e]
        # each plant holds for at least half of a third of the episode
        assert np.bincount(segs)[np.unique(segs)].min() >= 24 // 6
        assert rows.groupby("episode")["payload_mass"].nunique().eq(1).all()
        assert rows["payload_mass"].nunique() == 3
        first = rows[rows["episode"] == e]
        np.testing.assert_array_equal(
            first.drop(columns="episode").to_numpy(),
            a[a["episode"] == e].iloc[: len(first)].drop(columns="episode").to_numpy(),
        )
    assert b[b["episode"] == 2]["payload_mass"].eq(wf.plant.payload_mass).all()
    tr = ds.transitions()
    params = wf.plant.fmu_parameters()
    params.pop("solver_step")
    switch_rows = np.flatnonzero(np.r_[False, np.diff(tr.episode) != 0] & (tr.k > 0))
    assert switch_rows.size == 4
    for i in np.r_[switch_rows, np.random.default_rng(1).choice(len(tr), 6, replace=False)]:
        arm.reset(tr.q[i], tr.dq[i], params={**params, "payload_mass": tr.payload_mass[i]})
        m = arm.step(tr.V[i], wf.Ts)
        np.testing.assert_allclose(m.q, tr.q_next[i], atol=1e-9)
        np.testing.assert_allclose(m.dq, tr.dq_next[i], atol=1e-7)

"""The figure script end to end (quick settings): every file is written, and the claims
report's numbers are recomputed from the datasets read back from disk."""

import dataclasses
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

import hosmjax as hj
import paper_figures
from paper_figures import FIGURES
from paper_figures._claims import _position_alpha, compute_claims, parse_claims_json
from paper_figures._simulate import BATCHES

ROOT = Path(__file__).resolve().parents[1]


def _git_status() -> str | None:
    """`git status` of the checkout's figure script, docs and README, the places a figure
    run could write besides its --out (None outside a git checkout)."""
    try:
        return subprocess.run(["git", "status", "--porcelain", "--untracked-files=all", "--",
                               "paper_figures", "docs", "README.md", "sweeps"], cwd=ROOT,
                              capture_output=True, text=True, check=True).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory):
    # the script `hosmjax figures` runs (in this process, so that the tests below reuse its
    # compiled programs; tests/test_cli.py runs the command itself)
    out = tmp_path_factory.mktemp("figs")
    before = _git_status()
    assert paper_figures.main(["--out", str(out), "--quick"]) == 0
    assert _git_status() == before  # nothing written outside --out
    return out


@pytest.mark.slow  # a second reproduction, on a short horizon
def test_full_figures_write_nothing_outside_out(tmp_path, monkeypatch):
    """`hosmjax figures --out DIR` without --quick (the full settings' code path, on a short
    horizon) leaves the checkout as it was: the README's copies are `make figures`' alone."""
    import paper_figures._simulate as sim

    monkeypatch.setattr(sim, "FULL", dataclasses.replace(sim.QUICK, quick=False))
    before = _git_status()
    if before is None:
        pytest.skip("not a git checkout")
    assert paper_figures.main(["--out", str(tmp_path)]) == 0
    assert _git_status() == before
    assert (tmp_path / "claims.md").is_file()


def test_a_bad_output_or_gains_file_is_refused_before_simulating(tmp_path, capsys, monkeypatch):
    import paper_figures._simulate as sim

    def boom(*a, **k):
        raise AssertionError("simulated before the output was checked")

    monkeypatch.setattr(sim, "simulate_all", boom)
    (tmp_path / "file").write_text("keep me")
    for out in (tmp_path / "file", tmp_path / "file" / "sub"):
        with pytest.raises(SystemExit) as exc:
            paper_figures.main(["--out", str(out), "--quick"])
        assert exc.value.code == 2
        assert "is not a directory" in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "keep me"
    (tmp_path / "bad.json").write_text('{"gamma": [1, 2')
    for gains, needle in ((tmp_path / "none.json", "cannot read"), (tmp_path / "bad.json", "JSON")):
        with pytest.raises(SystemExit) as exc:
            paper_figures.main(["--out", str(tmp_path / "o"), "--quick", "--gains", str(gains)])
        assert exc.value.code == 2
        assert needle in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_writes_every_file(quick_out):
    for n in FIGURES:
        for ext in ("png", "pdf", "nc"):
            p = quick_out / f"{n}.{ext}"
            assert p.is_file() and p.stat().st_size > 0, p
    for b in BATCHES:
        assert (quick_out / "data" / f"{b}.nc").is_file()
    text = (quick_out / "claims.md").read_text()
    assert "| claim | test | number | rule | verdict |" in text


def _close(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        if math.isinf(a) or math.isinf(b):
            return a == b
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-300)
    return a == b


def test_claims_recomputed_from_saved_datasets(quick_out):
    batches = {b: hj.read_dataset(quick_out / "data" / f"{b}.nc") for b in BATCHES}
    rows = compute_claims(batches)
    stated = parse_claims_json((quick_out / "claims.md").read_text())
    assert len(rows) == len(stated)
    for r, s in zip(rows, stated, strict=True):
        assert r["claim"] == s["claim"]
        assert r["verdict"] == s["verdict"]
        assert r["verdict"] in ("holds", "holds partly", "does not hold", "not testable")
        assert _close(r["values"], s["values"]), r["claim"]


def test_redraw_from_saved_datasets(quick_out):
    before = (quick_out / "claims.md").read_text()
    for n in FIGURES:
        (quick_out / f"{n}.png").unlink()
    assert paper_figures.main(["--out", str(quick_out), "--redraw"]) == 0
    assert all((quick_out / f"{n}.png").is_file() for n in FIGURES)
    assert (quick_out / "claims.md").read_text() == before


def test_redraw_refuses_datasets_lacking_a_variable(quick_out, tmp_path, capsys):
    """Datasets of an older version, whose full-rate disturbance batch lacks a variable the
    claims read: `--redraw` refuses them in one line naming the file and the variable."""
    import shutil

    shutil.copytree(quick_out / "data", tmp_path / "data")
    path = tmp_path / "data" / "disturbance_fullrate.nc"
    hj.write_dataset(hj.read_dataset(path).drop_vars("rotor_forces"), path)
    with pytest.raises(SystemExit) as exc:
        paper_figures.main(["--out", str(tmp_path), "--redraw"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "disturbance_fullrate.nc: rotor_forces" in err and "Traceback" not in err


@pytest.mark.slow  # a second reproduction (quick), with tuned gains; the Monte Carlo study
# with a gains file is a default test
def test_quick_figures_with_tuned_gains(tmp_path):
    """`hosmjax figures --quick --gains FILE`: every loop runs with the file's gains, the
    datasets, the figures and the claims report say so (after the default run above the
    simulations reuse its compiled programs)."""
    import json

    tuned = hj.TunableGains.from_values(gamma=(4.0, 3.0, 2.0, 1.8), alpha=(1.3, 1.2),
                                        filter_time_constant=0.03,
                                        position_poles=(-4.0, -4.5, -5.5, -6.0),
                                        yaw_poles=(-4.0, -6.0))  # fmt: skip
    path = hj.save_gains(tuned, tmp_path / "tuned.json")
    out = tmp_path / "figs"
    assert paper_figures.main(["--quick", "--out", str(out), "--gains", str(path)]) == 0
    record = tuned.to_dict()
    for b in BATCHES:
        ds = hj.read_dataset(out / "data" / f"{b}.nc")
        # equal to the last bits (the file's gains pass through their log coordinates)
        assert hj.same_gains(json.loads(ds.attrs["gains"]), record)
        assert ds.attrs["gains_source"] == str(path)
        loop = json.loads(ds.attrs["loop"])  # the loop that was simulated
        obs = loop["observer"]  # per axis: (gamma_1..3, alpha_4) of x, y, z; (gamma_4, alpha_6)
        gamma, alpha = record["gamma"], record["alpha"]
        if b == "fd_fullrate":  # the finite-difference baseline has no observer gains to set
            assert "position_gains" not in obs, obs
        else:
            np.testing.assert_allclose(obs["position_gains"], [gamma[:3] + alpha[:1]] * 3,
                                       rtol=1e-12)  # fmt: skip
            np.testing.assert_allclose(obs["yaw_gains"], [gamma[3], alpha[1]], rtol=1e-12)
        np.testing.assert_allclose(loop["controller"]["gains"]["position"],
                                   record["lambda_position"], rtol=1e-12)  # fmt: skip
    assert all((out / f"{n}.png").is_file() for n in FIGURES)
    text = (out / "claims.md").read_text()
    assert "Tuned gains, not the paper's" in text and str(path) in text
    assert "gamma = (4, 3, 2, 1.8), alpha = (1.3, 1.2)" in text
    # the premise |xi| < alpha (a row of the full run) is judged with the tuned bound
    assert _position_alpha(hj.read_dataset(out / "data" / "main.nc")) == pytest.approx(1.3)
    with pytest.raises(SystemExit):  # --redraw takes the gains from the datasets
        paper_figures.main(["--out", str(out), "--redraw", "--gains", str(path)])

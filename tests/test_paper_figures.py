"""The figure script end to end (quick settings): every file is written, and the claims
report's numbers are recomputed from the datasets read back from disk."""

import math

import pytest

import hosmjax as hj
import paper_figures
from paper_figures import FIGURES
from paper_figures._claims import compute_claims, parse_claims_json
from paper_figures._simulate import BATCHES


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("figs")
    assert paper_figures.main(["--out", str(out), "--quick"]) == 0
    return out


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

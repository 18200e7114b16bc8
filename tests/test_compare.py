"""Comparison studies: the same sampled cases through several designs."""

import numpy as np
import pytest
import xarray as xr
from small_studies import small_study

import hosmjax as hj
from hosmjax._cli import main

BASE = small_study(
    "tiny_compare", seed=9, settle_time=0.2, noise="[0.0, 1e-3]", estimate_scale=0.0
)
COMPARE = BASE + """
[compare]
designs = ["observer", "extended_state"]
"""


def test_designs_share_their_cases_and_equal_their_own_studies(tmp_path):
    """Each design's dataset equals the study run on its own with that [loop] key; every
    design sees the same sampled inputs; the table's failure counts and percentiles are
    those of the datasets."""
    path = tmp_path / "c.toml"
    path.write_text(COMPARE)
    results = hj.run_compare(path, tmp_path / "out", chunk_size=6)
    assert list(results) == ["observer", "extended_state"]
    own = hj.run_study(hj.parse_study(BASE + '\n[loop]\nderivative_source = "extended_state"\n'),
                       tmp_path / "own", chunk_size=6)  # fmt: skip
    keep = [v for v in own.data_vars if v != "loop.derivative_source"]
    xr.testing.assert_equal(results["extended_state"][keep], own[keep])
    a, b = results["observer"], results["extended_state"]
    for name in ("plant.m", "noise.std", "grid_point"):
        xr.testing.assert_equal(a[name], b[name])
    finite = np.isfinite(a.estimation_rms.values)
    assert not np.allclose(a.estimation_rms.values[finite], b.estimation_rms.values[finite])

    rows = hj.comparison_rows(results)
    assert [(r["value"], r["design"]) for r in rows] == [
        (v, d) for d in ("observer", "extended_state") for v in ("0", "0.001")
    ]
    for r in rows:
        ds = results[r["design"]]
        sel = np.isclose(ds["noise.std"].values[:, 0], float(r["value"]))
        assert r["n"] == sel.sum() == 3
        assert r["failed"] == int(np.sum(ds.status.values[sel] != 0))
        ok = sel & (ds.status.values == 0)
        want = np.percentile(ds.tracking_rms_position.values[ok], (50, 95))
        np.testing.assert_allclose(r["tracking_rms_position"], want, rtol=1e-12)
    table, paths = hj.compare_report(tmp_path / "out", results)
    assert (tmp_path / "out" / "comparison.md").read_text().strip() == table
    assert table.count("\n") == 1 + len(rows)
    assert any(p.endswith("comparison_noise_std.png") for p in paths)


@pytest.mark.parametrize(
    "extra, match",
    [
        ("[compare]\n", "needs a \\[compare\\] table with `designs`"),
        ('[compare]\ndesigns = ["observer", "luenberger"]\n', "must be one of"),
        ('[compare]\ndesigns = ["observer"]\n', "at least two designs"),
        ('[compare]\ndesigns = ["observer", "true"]\nsweep = "x"\n', "unknown keys"),
        ('[compare.designs.a]\nderivative_source = "true"\n[compare.designs.b]\nbandwidth = 3\n',
         "compare.designs.b.bandwidth is not a \\[loop\\] key"),
    ],
)  # fmt: skip
def test_bad_comparison_files_name_the_key(extra, match):
    with pytest.raises(ValueError, match=match):
        hj.parse_compare(BASE + extra)


def test_compare_command(tmp_path, capsys):
    """`hosmjax compare FILE --out DIR` runs, prints the table and writes it with the
    plots; a second run refuses the existing output unless --resume."""
    path = tmp_path / "c.toml"
    path.write_text(COMPARE)
    out = tmp_path / "cmp"
    # the chunk size of the test above: the compiled programs are reused
    argv = ["compare", str(path), "--out", str(out), "--no-progress", "--chunk-size", "6"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "| noise.std | 0.001 | extended_state |" in text
    assert (out / "comparison.md").exists() and (out / "comparison_noise_std.png").exists()
    assert main(argv) == 2
    assert "use --force" in capsys.readouterr().err
    assert main([*argv, "--resume"]) == 0

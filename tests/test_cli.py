"""The command line's one error path: expected failures print one line naming the file or
option and exit with 2 (130 for Ctrl-C), outputs are checked before any work."""

import os

import pytest

from hosmjax import _cli
from hosmjax._cli import main as cli_main


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail the test if a simulation starts: the output checks must come first."""

    def boom(*a, **k):
        raise AssertionError("the simulation ran before the output was checked")

    monkeypatch.setattr("hosmjax._scenarios.run_scenarios", boom)


def test_simulate_refuses_a_plot_suffix_for_the_dataset(tmp_path, capsys, no_simulation):
    # `--out c.png` used to write the netCDF to c.png and overwrite it with the plot
    assert cli_main(["simulate", "--out", str(tmp_path / "c.png")]) == 2
    _one_line_error(capsys, "--out", ".nc")
    assert not (tmp_path / "c.png").exists()


def test_simulate_checks_the_output_before_simulating(tmp_path, capsys, no_simulation):
    d = tmp_path / "run.nc"
    d.mkdir()
    assert cli_main(["simulate", "--out", str(d)]) == 2
    _one_line_error(capsys, "is a directory")
    (tmp_path / "file").write_text("")
    assert cli_main(["simulate", "--out", str(tmp_path / "file" / "sub" / "c.nc")]) == 2
    _one_line_error(capsys, "is not a directory")
    (tmp_path / "c.nc").write_text("keep me")
    assert cli_main(["simulate", "--out", str(tmp_path / "c.nc")]) == 2
    _one_line_error(capsys, "exists", "--force")
    assert (tmp_path / "c.nc").read_text() == "keep me"
    (tmp_path / "d.png").write_text("keep me too")
    assert cli_main(["simulate", "--out", str(tmp_path / "d.nc")]) == 2
    _one_line_error(capsys, "--plot", "d.png", "--force")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_simulate_refuses_a_read_only_directory(tmp_path, capsys, no_simulation):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert cli_main(["simulate", "--out", str(ro / "c.nc")]) == 2
        _one_line_error(capsys, "not writable")
    finally:
        ro.chmod(0o700)


def test_os_errors_are_one_line_naming_the_file(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    assert cli_main(["montecarlo", str(missing), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, str(missing))
    assert cli_main(["montecarlo", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, str(tmp_path))


def test_interrupt_exits_130_with_how_to_go_on(monkeypatch, tmp_path, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(_cli, "_cmd_montecarlo", interrupted)
    assert cli_main(["montecarlo", "s.toml", "--out", str(tmp_path)]) == 130
    _one_line_error(capsys, "interrupted", "--resume")


def test_unexpected_errors_keep_their_traceback(monkeypatch, tmp_path):
    def bug(args):
        raise KeyError("a bug")

    monkeypatch.setattr(_cli, "_cmd_montecarlo", bug)
    with pytest.raises(KeyError):
        cli_main(["montecarlo", "s.toml", "--out", str(tmp_path)])


def test_help_texts_show_their_defaults(capsys):
    with pytest.raises(SystemExit):
        cli_main(["simulate", "--help"])
    out = " ".join(capsys.readouterr().out.split())  # unwrapped
    assert "(default: 60.0)" in out and "(default: literal)" in out


def test_figures_write_the_readme_copies_only_when_asked(tmp_path, capsys):
    import paper_figures

    args = paper_figures.build_parser().parse_args(["--out", str(tmp_path)])
    assert not args.readme_copies  # `hosmjax figures` and a bare run write only into --out
    for extra in (["--quick"], ["--gains", str(tmp_path / "g.json")]):
        with pytest.raises(SystemExit) as exc:
            paper_figures.main(["--out", str(tmp_path), "--readme-copies", *extra])
        assert exc.value.code == 2
        assert "--readme-copies" in capsys.readouterr().err


@pytest.mark.parametrize("argv, option", [(["--duration", "0"], "--duration"),
                                          (["--dt", "0"], "--dt"),
                                          (["--log-every", "0"], "--log-every"),
                                          (["--noise=-1"], "--noise")])  # fmt: skip
def test_simulate_options_are_checked_by_their_names(tmp_path, capsys, no_simulation, argv,
                                                     option):  # fmt: skip
    assert cli_main(["simulate", "--out", str(tmp_path / "c.nc"), *argv]) == 2
    _one_line_error(capsys, option)


def test_montecarlo_options_are_checked_by_their_names(tmp_path, capsys):
    study = tmp_path / "s.toml"  # never read: the options are checked first
    assert cli_main(["montecarlo", str(study), "--out", str(tmp_path), "--chunk-size", "0"]) == 2
    _one_line_error(capsys, "--chunk-size")
    assert cli_main(["montecarlo", str(study), "--out", str(tmp_path), "--devices", "999"]) == 2
    _one_line_error(capsys, "--devices", "xla_force_host_platform_device_count")

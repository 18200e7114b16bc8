"""The command line's one error path: expected failures print one line naming the file or
option and exit with 2 (130 for Ctrl-C), outputs are checked before any work."""

import argparse
import json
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


def test_output_directory_that_is_a_file_is_one_line_before_any_work(tmp_path, capsys):
    """`montecarlo`, `compare` and `tune` refuse an --out that is a file (or lies under one)
    before they read their study or start JAX's backend, and leave the file as it was."""
    (tmp_path / "file").write_text("keep me")
    for command in ("montecarlo", "compare", "tune"):
        # the study file is not read: the output is checked first
        for out in (tmp_path / "file", tmp_path / "file" / "sub"):
            assert cli_main([command, str(tmp_path / "none.toml"), "--out", str(out)]) == 2
            _one_line_error(capsys, f"hosmjax {command}: error: --out", "is not a directory")
    assert (tmp_path / "file").read_text() == "keep me"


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
    # a report of a study directory that is not there says so (not "holds no chunk files")
    assert cli_main(["report", str(tmp_path / "no_study")]) == 2
    _one_line_error(capsys, str(tmp_path / "no_study"), "is not a directory")
    assert cli_main(["report", str(tmp_path)]) == 2
    _one_line_error(capsys, str(tmp_path), "holds no chunk files")


def test_a_cluster_run_without_dask_is_one_line(monkeypatch, tmp_path, capsys):
    (tmp_path / "s.toml").write_text("[study]\ncases = 2\n")
    monkeypatch.setattr("hosmjax._cluster.distributed", None)  # the extra not installed
    argv = ["montecarlo", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"),
            "--cluster", "local:2"]  # fmt: skip
    assert cli_main(argv) == 2
    _one_line_error(capsys, "pip install 'hosmjax[cluster]'")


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


def test_oversized_requests_are_refused_before_any_work(tmp_path, capsys, no_simulation):
    """A billion-case study and a 5,000 s trajectory logged at every step are refused with
    their memory estimate and the way out (--yes), before anything is planned or run."""
    from tests.test_montecarlo import STUDY

    huge = tmp_path / "huge.toml"
    huge.write_text(STUDY.replace("cases = 3\n", "cases = 1000000000\n"))
    out = tmp_path / "out"
    assert cli_main(["montecarlo", str(huge), "--out", str(out)]) == 2
    _one_line_error(capsys, "2000000000 cases", "GiB", "--yes")
    assert not out.exists()
    argv = ["simulate", "--duration", "5000", "--log-every", "1", "--out", str(tmp_path / "c.nc")]
    assert cli_main(argv) == 2
    _one_line_error(capsys, "5000000 samples", "--log-every", "--yes")


def test_tune_refuses_an_existing_run_unless_resumed_or_forced(tmp_path, capsys, monkeypatch):
    """One overwrite rule: a directory holding a tuning run is refused, --resume needs the
    same tuning file (compared by value, comments aside) and XLA setting, and names what
    differs, --force clears it. All before any simulation."""
    from hosmjax._tuning import prepare_tuning_output

    study = tmp_path / "t.toml"
    text = open("sweeps/tuning.toml").read()
    study.write_text(text)
    out = tmp_path / "run"
    prepare_tuning_output(study, out, steps=2)
    (out / "history_gradient.json").write_text("[]")
    assert cli_main(["tune", str(study), "--out", str(out), "--steps", "2"]) == 2
    _one_line_error(capsys, "holds a tuning run", "--resume", "--force")
    study.write_text("# a comment changes nothing\n" + text)
    prepare_tuning_output(study, out, resume=True, steps=2)  # the same run: accepted
    with pytest.raises(ValueError, match=r"--steps \(2 -> 3\)"):
        prepare_tuning_output(study, out, resume=True, steps=3)
    study.write_text(text.replace("budget_s = 300.0", "budget_s = 200.0"))
    with pytest.raises(ValueError, match=r"tuning.budget_s \(300.0 -> 200.0\)"):
        prepare_tuning_output(study, out, resume=True, steps=2)
    study.write_text(text)
    # XLA's multi-output fusion (on in this run) picks the gradient's plant solver: a run
    # started with it resumes only with it; a run.json without the record (an older version,
    # which ran without the fusion) resumes only without it
    record = json.loads((out / "run.json").read_text())
    assert record.pop("xla") == {"multi_output_fusion": True}
    with monkeypatch.context() as m:
        m.setenv("XLA_FLAGS", "")
        with pytest.raises(ValueError, match=r"XLA multi_output_fusion \(True -> False\)"):
            prepare_tuning_output(study, out, resume=True, steps=2)
        (out / "run.json").write_text(json.dumps(record))
        prepare_tuning_output(study, out, resume=True, steps=2)
    with pytest.raises(ValueError, match=r"XLA multi_output_fusion \(False -> True\)"):
        prepare_tuning_output(study, out, resume=True, steps=2)
    (out / "jax_cache").mkdir()  # the command line's compilation cache: --force clears it
    (out / "jax_cache" / "entry").write_bytes(b"")
    prepare_tuning_output(study, out, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["run.json"]



def test_a_tuning_run_that_ended_before_any_result_blocks_no_later_run(tmp_path, capsys):
    """A bad tuning file is refused in one line before anything is written; a run that ended
    before its first result (only its run.json: an error while its batches were built, an
    interrupt while compiling) resumes with the same file, and is otherwise replaced by the
    next run, its compiled programs too (as with --force)."""
    import json

    from hosmjax._tuning import prepare_tuning_output

    text = open("sweeps/tuning.toml").read()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("budget_s = 300.0", "budget_s = 0.0"))
    out = tmp_path / "run"
    assert cli_main(["tune", str(bad), "--out", str(out)]) == 2
    _one_line_error(capsys, "tuning.budget_s must lie in (0.0, inf); got 0.0")
    assert not out.exists()
    study = tmp_path / "t.toml"
    study.write_text(text)
    prepare_tuning_output(study, out, steps=2)
    (out / "jax_cache").mkdir()  # the command line's compilation cache
    prepare_tuning_output(study, out, resume=True, steps=2)  # the same run resumes: cache kept
    assert (out / "jax_cache").is_dir()
    study.write_text(text.replace("budget_s = 300.0", "budget_s = 200.0"))
    prepare_tuning_output(study, out, resume=True)  # another run: not refused, cache removed
    assert json.loads((out / "run.json").read_text()) == {
        "tuning_file": study.read_text(), "overrides": {}, "xla": {"multi_output_fusion": True}
    }
    assert not (out / "jax_cache").exists()


def _tiny_tuning(tmp_path):
    text = (open("sweeps/tuning.toml").read()
            .replace("duration = 8.0", "duration = 0.3")
            .replace("settle_time = 2.0", "settle_time = 0.1")
            .replace("cases = 96 ", "cases = 4 ")
            .replace("train_cases = 128", "train_cases = 2")
            .replace("valid_cases = 64", "valid_cases = 2")
            .replace("test_cases = 256", "test_cases = 2")
            .replace("settle = 2.0", "settle = 0.1"))  # fmt: skip
    assert "duration = 0.3" in text and "train_cases = 2" in text and "cases = 4 " in text
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return path


@pytest.mark.slow  # three tuning processes, each compiling the gradient's programs
def test_tune_interrupted_by_sigint_resumes_to_the_same_gains(tmp_path):
    """SIGINT to a running `hosmjax tune` (after its first gradient iteration is
    checkpointed): exit 130 with the way to go on; `--resume` then ends with the gains file
    of an uninterrupted run, byte for byte."""
    import pickle
    import subprocess
    import sys

    from tests.test_montecarlo import _env, interrupt_when

    path = _tiny_tuning(tmp_path)
    env = _env(tmp_path)
    cmd = [sys.executable, "-m", "hosmjax", "tune", str(path), "--methods", "gradient",
           "--steps", "4", "--budget", "100000"]  # fmt: skip
    ref = subprocess.run([*cmd, "--out", str(tmp_path / "ref")], env=env, capture_output=True)
    assert ref.returncode == 0, ref.stderr.decode()[-2000:]
    out = tmp_path / "run"
    ckpt = out / "checkpoint_gradient.pkl"

    def first_iteration_saved():
        try:
            return len(pickle.loads(ckpt.read_bytes())["history"]) >= 2
        except (OSError, EOFError, pickle.UnpicklingError, KeyError):
            return False

    code, err = interrupt_when([*cmd, "--out", str(out)], env, first_iteration_saved)
    assert code == 130, err[-2000:]
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    assert not (out / "gains_gradient.json").exists()
    resumed = subprocess.run([*cmd, "--out", str(out), "--resume"], env=env,
                             capture_output=True)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr.decode()[-2000:]
    same = (out / "gains_gradient.json").read_bytes() == (
        tmp_path / "ref" / "gains_gradient.json").read_bytes()  # fmt: skip
    assert same


def test_figures_and_bench_refuse_an_earlier_run_without_force(tmp_path, capfd):
    """The overwrite rule of every command: an earlier run's output is kept unless --force
    (checked before any simulation or benchmark starts). `hosmjax figures` runs the figure
    script in a process of its own: its exit code and message come through."""
    (tmp_path / "figs" / "data").mkdir(parents=True)
    (tmp_path / "figs" / "claims.md").write_text("an earlier run")
    assert cli_main(["figures", "--quick", "--out", str(tmp_path / "figs")]) == 2
    err = capfd.readouterr().err
    assert "holds an earlier run" in err and "--force" in err and "--redraw" in err
    assert (tmp_path / "figs" / "claims.md").read_text() == "an earlier run"
    (tmp_path / "suite.json").write_text("{}")
    assert cli_main(["bench", "--quick", "--out", str(tmp_path / "suite.json")]) == 2
    _one_line_error(capfd, "exists", "--force")
    assert (tmp_path / "suite.json").read_text() == "{}"


def test_no_fusion_is_refused_where_xla_flags_turn_the_fusion_on(monkeypatch, capsys):
    """`--no-fusion` cannot take back what ``XLA_FLAGS`` turns on (the test run's flags do):
    a command-line process refuses it in one line, naming where it comes from."""
    import hosmjax as hj

    assert hj.multi_output_fusion()
    monkeypatch.setattr(hj, "split_host_devices", lambda *a: None)  # JAX has started here
    monkeypatch.setattr("sys.argv", ["hosmjax", "tune", "sweeps/tuning.toml", "--out",
                                     "unused", "--no-fusion"])  # fmt: skip
    assert cli_main() == 2
    _one_line_error(capsys, "--no-fusion", "XLA_FLAGS", hj.MULTI_OUTPUT_FUSION)
    assert cli_main(["bench", "--no-fusion", "--out", "unused.json"]) == 2
    _one_line_error(capsys, "--no-fusion", "XLA_FLAGS")


@pytest.mark.parametrize("extra, expected", [([], True), (["--no-compile-cache"], False)])
def test_a_command_line_process_keeps_its_programs_in_out(monkeypatch, tmp_path, capsys,
                                                          extra, expected):  # fmt: skip
    """A command-line process (no `argv`) of `montecarlo`, `compare` or `tune` asks for the
    compilation cache in OUT/jax_cache before any work, unless --no-compile-cache; a call
    from Python (`argv` given) changes no setting."""
    import hosmjax as hj

    asked = []
    monkeypatch.setattr(hj, "use_compilation_cache", asked.append)
    monkeypatch.setattr(hj, "split_host_devices", lambda: None)  # JAX has started here
    out = tmp_path / "run"
    argv = ["tune", "sweeps/tuning.toml", "--out", str(out), "--steps", "0", *extra]
    monkeypatch.setattr("sys.argv", ["hosmjax", *argv])
    assert cli_main() == 2  # --steps 0 is refused, after the cache is set
    _one_line_error(capsys, "--steps")
    assert asked == ([out / hj.COMPILE_CACHE] if expected else [])
    assert cli_main(argv) == 2
    _one_line_error(capsys, "--steps")
    assert len(asked) == int(expected)


def test_tune_methods_are_the_library_methods():
    """`hosmjax tune --methods` spells its choices out (the parser is built before JAX is
    imported); they are the tuning module's methods, none missing and none extra."""
    from hosmjax._tuning import METHODS

    commands = next(a for a in _cli.build_parser()._actions
                    if isinstance(a, argparse._SubParsersAction))  # fmt: skip
    methods = next(a for a in commands.choices["tune"]._actions if a.dest == "methods")
    assert tuple(methods.choices) == METHODS

"""The command line as a user drives it: exit codes and one-line errors."""

import subprocess
import sys

import pytest

from fake_results import make_fake_results

CLI = [sys.executable, "-m", "bip_opt.cli"]


def run(*args, **kw):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=300, **kw)


def test_help_of_every_subcommand():
    for sub in ("model", "step", "sweep", "plot", "view"):
        out = run(sub, "--help")
        assert out.returncode == 0 and "usage: bip-opt" in out.stdout


def test_model_summary():
    out = run("model")
    assert out.returncode == 0
    assert "total mass 104.81 kg" in out.stdout


def test_print_config_is_the_default_toml():
    import tomllib

    out = run("step", "--print-config")
    assert out.returncode == 0
    assert tomllib.loads(out.stdout)["gait"]["speed_m_s"] == 0.75


@pytest.mark.parametrize(
    "toml,needle",
    [
        ("[gait]\nspeed = 1.0\n", "gait.speed"),
        ("[gait]\ndsp_fraction = 2.0\n", "dsp_fraction"),
        ("[toe_off]\nhip_y_m = 0.95\n", "unreachable"),
        ("[gait]\nfriction_coefficient = -1.0\n", "friction_coefficient"),
    ],
)
def test_bad_config_exit_2_one_line(tmp_path, toml, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    out = run("step", "cyclic", "--config", str(cfg), "--out", str(tmp_path / "res"))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in out.stderr
    assert not (tmp_path / "res").exists()  # nothing written before validation


def test_debug_shows_traceback(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[gait]\nspeed = 1.0\n")
    out = run("--debug", "step", "--config", str(cfg))
    assert out.returncode != 0 and "Traceback" in out.stderr


def test_plot_and_view_errors_and_success(tmp_path):
    out = run("plot", str(tmp_path / "missing"))
    assert out.returncode == 2 and "missing" in out.stderr and "Traceback" not in out.stderr
    out = run("view", str(tmp_path / "missing"), "--static-html", str(tmp_path / "a.html"))
    assert out.returncode == 2
    d = tmp_path / "res"
    make_fake_results(d)
    out = run("plot", str(d), "--formats", "png", "--no-gif")
    assert out.returncode == 0, out.stderr
    assert (d / "plots" / "torques.png").exists()
    out = run("view", str(d), "--static-html", str(tmp_path / "a.html"))
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "a.html").stat().st_size > 100_000


def test_print_config_checks_and_prints_the_config_file(tmp_path):
    import tomllib

    from bip_opt.gait.config import load_config

    out = run("walk", "--print-config", "--config", str(tmp_path / "nonexistent.toml"))
    assert out.returncode == 2 and "nonexistent.toml" in out.stderr and "file not found" in out.stderr
    cfg = tmp_path / "mine.toml"
    cfg.write_text("[gait]\nspeed_m_s = 0.6\n[solver]\nclosure_levels = [1e3]\n")
    out = run("walk", "--print-config", "--config", str(cfg))
    assert out.returncode == 0, out.stderr
    printed_dict = tomllib.loads(out.stdout)
    assert printed_dict["gait"] == load_config(cfg).to_dict()["gait"]
    assert printed_dict["toe_off"]["hip_vx_m_s"] == "auto"  # follows the gait, as in the defaults
    printed = tmp_path / "printed.toml"
    printed.write_text(out.stdout)
    assert load_config(printed) == load_config(cfg)  # the printout loads back to the same configuration


@pytest.mark.parametrize("what", ["directory", "non-UTF-8 file"])
def test_bad_config_path_exit_2(tmp_path, what):
    path = tmp_path
    if what != "directory":
        path = tmp_path / "latin1.toml"
        path.write_bytes(b"[gait]\nspeed_m_s = 0.6 # \xe9\n")
    out = run("step", "--config", str(path), "--out", str(tmp_path / "res"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and str(path) in out.stderr


def test_a_stop_that_an_extension_turns_into_another_exception_still_exits_130(monkeypatch, capsys):
    """Ctrl-C in the middle of matplotlib's drawing came out of pybind11 as a TypeError
    ("incompatible function arguments") and the run exited 3, as a bug: a stop that reached
    the run makes it exit 130 whatever exception it then ends with."""
    import signal

    from bip_opt import cli

    def drawing(args):
        try:
            cli._on_stop(signal.SIGINT, None)
        except KeyboardInterrupt:
            raise TypeError("affine_transform(): incompatible function arguments") from None

    monkeypatch.setattr(cli, "_cmd_model", drawing)
    assert cli.main(["model"]) == cli.EXIT_INTERRUPTED
    assert "interrupted" in capsys.readouterr().err

    def bug(args):
        raise TypeError("a bug")

    monkeypatch.setattr(cli, "_cmd_model", bug)
    assert cli.main(["model"]) == cli.EXIT_INTERNAL  # without a stop, still a bug

"""The command line as a user drives it: exit codes and one-line errors."""

import subprocess
import sys

import pytest

from fake_results import make_fake_results

CLI = [sys.executable, "-m", "bip_opt.cli"]


def run(*args, **kw):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=300, **kw)


def test_help_of_every_subcommand():
    for sub in ("model", "step", "plot", "view"):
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

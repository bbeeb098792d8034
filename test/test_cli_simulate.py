"""``stage-simulate`` as a user runs it: a subprocess, JSON on stdout, exit 2 on bad arguments
(the argument checks also in process, one per range)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / ".venv" / "bin" / "stage-simulate"


def cli(*args, timeout=120):
    command = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "stage_control.cli.simulate"]
    return subprocess.run(command + list(args), capture_output=True, text=True, timeout=timeout, cwd=ROOT)


KEYS = ("settled", "settling_time_s", "final_error_m", "overshoot_m", "resets", "limit_cycle",
        "limit_cycle_amplitude_m")


def test_json_has_the_documented_keys_and_agrees_with_the_band():
    result = cli("--preset", "single_mass", "--strategy", "reset_pid", "--duration", "20", "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    for key in KEYS:
        assert key in data
    assert isinstance(data["settled"], bool) and isinstance(data["resets"], int)
    assert data["settled"] and data["resets"] >= 1
    assert abs(data["final_error_m"]) <= data["band_m"]
    assert data["settling_time_s"] is not None and 0.0 <= data["settling_time_s"] <= 20.0
    assert data["limit_cycle"] is False and data["limit_cycle_amplitude_m"] is None


def test_overrides_reach_the_controller():
    result = cli("--preset", "flexible_benchmark", "--strategy", "pd", "--kc", "4000",
                 "--duration", "0.5", "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["controller"]["kp"] == 4000.0
    assert data["controller"]["kd"] == pytest.approx(4000.0 * 0.02)
    assert data["settling_time_s"] is None and data["settled"] is False


@pytest.mark.parametrize("args, named, allowed", [
    (("--alpha", "1.5"), "--alpha", "[0, 1]"),
    (("--dt", "0"), "--dt", "[1e-06, 0.1]"),
    (("--preset", "nano_stage", "--target", "0.5"), "target", "[-0.02, 0.02]"),
    (("--duration", "-1"), "--duration", "(0, 3600]"),
    (("--kp", "nan"), "--kp", "(0, inf)"),
    (("--strategy", "bang_bang"), "--strategy", "pid"),
])
def test_bad_arguments_exit_2_naming_argument_and_range(args, named, allowed, capsys):
    """The console script's own ``main``, in process (the process's exit code: next test)."""
    from stage_control.cli import simulate as simulate_cli
    with pytest.raises(SystemExit) as exited:
        simulate_cli.main(list(args))
    assert exited.value.code == 2
    out, err = capsys.readouterr()
    assert named in err and allowed in err
    assert out == ""


def test_a_bad_argument_exits_2_from_the_console_script():
    result = cli("--alpha", "1.5")
    assert result.returncode == 2
    assert "--alpha" in result.stderr and "[0, 1]" in result.stderr
    assert result.stdout == ""


def test_plot_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    target = tmp_path / "run.png"
    result = cli("--preset", "single_mass", "--strategy", "pid", "--duration", "2", "--plot", str(target))
    assert result.returncode == 0, result.stderr
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(target) in result.stdout


@pytest.mark.parametrize("module, argv", [
    ("analyze", ["bags", "--plot", "plots"]), ("simulate", ["--duration", "0.01", "--plot", "x.png"]),
    ("repeat", ["--plot", "x.png"]), ("identify", ["frf", "bags", "--plot", "plots"]),
    ("tune", ["--plot", "x.png"]), ("montecarlo", ["--plot", "x.png"])])
def test_plot_without_matplotlib_exits_2_naming_the_option(module, argv, monkeypatch, capsys, tmp_path):
    import importlib

    from stage_control.bags import plotting
    monkeypatch.setattr(plotting, "require_matplotlib", lambda: "matplotlib is not installed")
    monkeypatch.chdir(tmp_path)
    main = importlib.import_module(f"stage_control.cli.{module}").main
    assert main(argv) == 2
    assert "--plot: matplotlib is not installed" in capsys.readouterr().err

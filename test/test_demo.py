"""``stage-demo``, the README's main job, on a short hold: real bring-ups, real bags, the table."""
from __future__ import annotations

import subprocess

import yaml

from ros_helpers import bin_path, fresh_domain, ros_env
from stage_control import interface
from stage_control.bags import analysis
from stage_control.cli import demo
from stage_control.nodes.bringup import resolve_config


def test_the_demo_runs_each_controller_through_the_stage_and_reports_from_its_bags(tmp_path):
    output = tmp_path / "demo"
    done = subprocess.run([bin_path("stage-demo"), "--output", str(output), "--alphas", "1",
                           "--timeout", "3", "--hold", "3"], env=ros_env(fresh_domain()),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (done.stdout, done.stderr)
    runs = analysis.load_runs([output / "bags"])
    assert [run.goal["strategy"] for run in runs] == ["pid", "reset_pid"]
    # the Fig. 3.8 model, with the spindle orientation of the demo's setup reaching the plant
    setup = yaml.safe_load(resolve_config(demo.DEMO_SETUP).read_text())["/**/plant"]["ros__parameters"]
    for run in runs:
        assert run.node_config("plant")["parameters"]["preset"] == "nano_stage_fig38"
        assert run.plant["friction"][0]["ripple_phase"] == setup["friction_motor.ripple_phase"] > 0.0
    table = done.stdout[done.stdout.index("from the bags"):].splitlines()
    rows = {line.split()[0] + (" " + line.split()[1] if line.startswith("reset") else ""): line.split()
            for line in table if line.startswith(("pid ", "reset_pid "))}
    assert set(rows) == {"pid", "reset_pid alpha=1"}
    # the table's bag column is what stage-analyze gets from the same bags
    for run in runs:
        label = "pid" if run.goal["strategy"] == "pid" else "reset_pid alpha=1"
        row = rows[label]
        code = row[1] if label == "pid" else row[2]
        assert code == (run.result["code"] if run.result else "-")
        if run.result["code"] == interface.SUCCEEDED:
            t_in = float(row[2] if label == "pid" else row[3])
            assert abs(t_in - run.metrics().in_position_s) < 5e-4
    assert any(output.glob("plots/*.png")) or "plots skipped" in done.stdout

"""Identification through the running nodes and recorded bags (nano_stage simulated, truth known).

One bring-up with the recorder runs, in this order: three constant-velocity runs
upwards, a force ramp up and one down (breakaway), three constant-velocity runs
downwards, a 6 s noise experiment at 0.1 mm/s under PD (Sec. 2.3.1) and a 3 s multisine
(six periods of 0.5 s).  The
bags are then analysed by the ``stage-identify`` console script.  The stage runs as
``stage-bringup`` starts it by default (loop and recorder composed in one process,
lockstep): about 14 s of stage time in all, kept short for the shared machine.  (The
in-process tests of test_identification.py use the full 40 s record of Table 2.2.)
"""
from __future__ import annotations

import json
import signal
import subprocess

import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop
from stage_control import interface
from stage_sim.presets import get_preset

NANO = get_preset("nano_stage")
PD = {"strategy": "pd", "kp": 1.0e7, "kd": 2.0e3, "ki": 0.0}
LAW = NANO.plant.friction[0]


def _identify(*args) -> dict:
    done = subprocess.run([bin_path("stage-identify"), *args, "--json"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("identification")
    folders = {name: root / name for name in ("cv", "ramps", "noise", "multisine")}
    domain = fresh_domain()
    stage = start([bin_path("stage-bringup"), "--record-dir", str(root / "all")], domain)
    probe = RosProbe(domain, "identification_test")
    from stage_control.nodes.client import StageClient
    client = StageClient(probe.node, executor=probe.executor)
    answers = {}
    position = NANO.start
    try:
        assert client.wait_for_server(30.0)
        topic = f"/stage/{interface.CONTROLLER_STATE}"
        assert probe.spin_until(lambda: probe.node.count_subscribers(topic) >= 1, 30.0)

        def run(name, target, **settings):
            answer = client.request_move(target, **PD, **settings)
            assert answer.accepted, (name, answer.reason)
            result = client.wait_result(answer.goal_id, 120.0)
            assert result is not None and result["code"] == interface.SUCCEEDED, (name, result)
            assert result["message"].startswith(f"experiment {settings['experiment']} done")
            answers.setdefault(name, []).append(answer.goal_id)
            return result

        refusals = {
            "output_limit": dict(experiment="noise", excitation_rms=500.0),
            "Nyquist": dict(experiment="noise", excitation_band_high=700.0),
            "fewer than 2 periods": dict(experiment="multisine", multisine_period=20.0),
            "ramp_force_max": dict(experiment="force_ramp", ramp_force_max=1.0e3),
            "experiment=": dict(experiment="chirp"),
            "reset_dwell=0.0005: shorter than 2 sample periods": dict(experiment="force_reset", reset_dwell=5e-4),
            "reset_held_fraction=1.5 is outside": dict(experiment="force_reset", reset_held_fraction=1.5),
            "reset_alpha=2.0: the reset force may reach": dict(experiment="force_reset", reset_alpha=2.0),
        }
        for words, settings in refusals.items():
            answer = client.request_move(1.0e-3, **PD, **settings)
            assert not answer.accepted and words in answer.reason, (words, answer.reason)
        for speed, seconds in ((5e-5, 0.6), (2e-4, 0.6), (1e-3, 0.6)):
            position += speed * seconds
            run("cv", position, experiment="constant_velocity", experiment_velocity=speed)
        for direction in (1, -1):
            result = run("ramps", position + direction * 2e-6, experiment="force_ramp",
                         ramp_rate=20.0, ramp_force_max=15.0)
            position = result["final_error_m"] + position + direction * 2e-6
        for speed, seconds in ((5e-5, 0.5), (2e-4, 0.5), (1e-3, 0.5)):
            position -= speed * seconds
            run("cv", position, experiment="constant_velocity", experiment_velocity=speed)
        run("noise", position + 6e-4, experiment="noise", excitation_rms=2.0, excitation_band_low=1.0,
            excitation_band_high=450.0, experiment_velocity=1e-4)
        position += 6e-4
        run("multisine", position + 3e-4, experiment="multisine", excitation_rms=2.0,
            excitation_band_low=2.0, excitation_band_high=450.0, multisine_period=0.5,
            experiment_velocity=1e-4)
    finally:
        probe.close()
        code, out, err = stop(stage, signal.SIGTERM, timeout=30.0)  # recorder drained, bags closed
    assert code == 0, err
    assert "composed in one process" in out, out
    for name, goal_ids in answers.items():
        folders[name].mkdir()
        for goal_id in goal_ids:
            (bag,) = (root / "all").glob(f"*_goal{goal_id:04d}_*")
            bag.rename(folders[name] / bag.name)
    return folders


def test_noise_experiment_gives_resonance_stiffness_and_damping(bags, tmp_path):
    from stage_control.identification import fit
    truth = fit.linear_plant(fit.parameter_values(NANO.plant))
    # start far from the truth: k 1.5x, d 0.5x
    start = f"stiffness={1.5 * truth.stiffness},damping={0.5 * truth.damping}"
    # ``fit`` is ``frf`` (the same summary and plots) that also writes the fitted preset;
    # ``frf`` alone runs on the multisine below
    preset_file = tmp_path / "fitted.json"
    summary = _identify("fit", str(bags["noise"]), "--start", start, "--plot", str(tmp_path / "plots"),
                        "--output", str(preset_file))
    assert summary["method"] == "three_point"
    assert abs(summary["resonance_hz"] / fit.resonance_hz(truth) - 1.0) < 0.03
    assert abs(summary["k_fit"] / truth.stiffness - 1.0) < 0.10
    assert abs(summary["d_fit"] / truth.damping - 1.0) < 0.30
    assert summary["coherence_min_near_resonance"] > 0.9
    assert (tmp_path / "plots" / "frf_bode.png").stat().st_size > 0
    assert summary["preset_file"] == str(preset_file)
    simulated = subprocess.run([bin_path("stage-simulate"), "--preset-file", str(preset_file),
                                "--duration", "1", "--json"], capture_output=True, text=True, timeout=120)
    assert simulated.returncode == 0, simulated.stderr
    assert json.loads(simulated.stdout)["preset"] == "nano_stage_identified"


def test_multisine_experiment_is_analysed_by_lpm_with_less_variance_than_welch(bags):
    from stage_control.identification import fit
    truth = fit.linear_plant(fit.parameter_values(NANO.plant))
    summary = _identify("frf", str(bags["multisine"]), "--start",
                        f"stiffness={1.5 * truth.stiffness},damping={0.5 * truth.damping}")
    assert summary["methods"] == ["lpm", "three_point"] and summary["method"] == "lpm"
    assert abs(summary["resonance_hz"] / fit.resonance_hz(truth) - 1.0) < 0.03
    assert abs(summary["k_fit"] / truth.stiffness - 1.0) < 0.10
    assert abs(summary["d_fit"] / truth.damping - 1.0) < 0.30
    print(f"LPM / Welch variance near the resonance, same 3 s record: "
          f"{summary['lpm_over_welch_variance']:.3f}")
    assert summary["lpm_over_welch_variance"] < 1.0
    assert summary["crest_factor"] > 1.0


def test_breakaway_and_friction_curve_from_the_recorded_runs(bags):
    breakaway = _identify("breakaway", str(bags["ramps"]))
    assert abs(breakaway["static_friction_pos_n"] / LAW.static_pos - 1.0) < 0.05
    assert abs(breakaway["static_friction_neg_n"] / LAW.static_neg - 1.0) < 0.05
    curve = _identify("friction-curve", str(bags["cv"]), "--static",
                      str(breakaway["static_friction_pos_n"]), str(breakaway["static_friction_neg_n"]))
    viscous = sum(NANO.plant.ground_damping) + LAW.viscous
    for direction in curve["directions"]:
        coulomb = LAW.coulomb_pos if direction["direction"] > 0 else LAW.coulomb_neg
        assert abs(direction["coulomb_n"] / coulomb - 1.0) < 0.05, direction
        assert abs(direction["viscous_ns_per_m"] / viscous - 1.0) < 0.10, direction


def test_every_bag_has_one_time_base_and_its_metadata_says_how_long_the_move_took(bags):
    # /diagnostics is stamped in wall time; the loop's topics in stage time.  A bag that
    # indexed both said it lasted 57 years (ros2 bag info, rosbags, Foxglove alike).
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from ruamel.yaml import YAML
    from stage_control.bags import analysis
    paths = sorted(bag for folder in bags.values() for bag in folder.iterdir())
    assert len(paths) >= 10
    diagnostics = 0
    for path in paths:
        (run,) = analysis.load_runs([path], true_state=False)
        move_s = run.result["end_time_s"] - run.goal["start_time_s"]
        with AnyReader([path]) as reader:
            start, end = reader.start_time, reader.end_time - 1   # rosbags' end is exclusive
            diagnostics += sum(c.msgcount for c in reader.connections if c.topic == "/diagnostics")
        assert abs((end - start) * 1e-9 - move_s) <= 1.0, (path.name, (end - start) * 1e-9, move_s)
        info = YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["duration"]["nanoseconds"] == end - start
        assert info["starting_time"]["nanoseconds_since_epoch"] == start
        spans = []
        for storage in path.glob("*.mcap"):
            with storage.open("rb") as stream:
                statistics = make_reader(stream).get_summary().statistics
            if statistics.message_count:
                spans.append((statistics.message_start_time, statistics.message_end_time))
        assert (min(s for s, _ in spans), max(e for _, e in spans)) == (start, end)
    assert diagnostics > 0, "no /diagnostics recorded: the check above proves nothing"


def test_bags_without_what_the_analysis_needs_are_refused_and_nothing_is_written(bags, tmp_path):
    output = tmp_path / "never.json"
    done = subprocess.run([bin_path("stage-identify"), "fit", str(bags["cv"]), "--output", str(output)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "excitation" in done.stderr and not output.exists()
    done = subprocess.run([bin_path("stage-identify"), "frf", str(tmp_path)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and "metadata.yaml" in done.stderr

"""``stage-demo``: the simulated nano stage settling under PID and reset PID, recorded and analysed.

For each controller (PID, then reset PID for every ``--alphas`` value) it brings
the simulated nano stage with the Fig. 3.8 friction model (preset
``nano_stage_fig38``, shipped setup ``nano_stage_fig38_demo``) up from rest
(plant, encoders and controller composed in one process, the recorder beside
it, lockstep), commands the same 1 um move through
the setpoint service, waits for the result, keeps the stage holding the setpoint
until ``--hold`` seconds of stage time have passed since the move started (120 s,
the span of Fig. 3.8, so that a controller that is in position once but keeps
hunting shows as such: the controller reports each exit from the band on
``controller/events``) and shuts the stage down, which closes that run's bag.
Then it analyses the bags alone and prints both criteria per controller: the
first in-position (``t_in``, what ``SUCCEEDED`` means) and settled for good
(``t_s``: never left the band again up to the end of the hold), next to the
in-process simulation of the same setup (the preset, friction and start the
plant recorded in the bag), and writes the plots.  One start is one run: the Fig. 3.8 ranking is a
claim about the median over varied starts, which ``stage-repeat`` measures.
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from pathlib import Path

from stage_control.cli.common import finite_float
from stage_control.cli.session import BringupFailed, local_environment, stage_session

TARGET_M = 1.0e-6
#: shipped setup: nano_stage_fig38 with a continuous recorder, so the bag keeps the held samples
DEMO_SETUP = "nano_stage_fig38_demo"
#: the hold ends at the last controlled sample at or before its end (s)
HOLD_TOLERANCE_S = 0.01


def _alphas(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None
    bad = [v for v in values if not 0.0 <= v <= 1.0]
    if not values or bad:
        raise argparse.ArgumentTypeError(f"{text!r}: every alpha must lie in [0, 1]")
    return values


def run_one(strategy: str, alpha: float | None, bags: Path, timeout: float, hold: float,
            env: dict) -> dict | None:
    """Bring the stage up, make the move, hold to ``hold`` s of stage time, shut down; the result."""
    try:
        with stage_session(DEMO_SETUP, bags, env, "stage_demo") as session:
            settings = {"strategy": strategy, "goal_timeout": timeout}
            if alpha is not None:
                settings["alpha"] = alpha
            answer = session.client.request_move(TARGET_M, **settings)
            if not answer.accepted:
                print(f"  refused: {answer.reason}")
                return None
            started = time.monotonic()
            result = session.client.wait_result(answer.goal_id, timeout * 20.0 + 60.0, tag=answer.tag)
            if result is not None:
                # the controller watches the band, and a lockstep clock runs, to the goal's timeout
                session.run_to(result["start_time_s"] + min(hold, timeout) - HOLD_TOLERANCE_S,
                               hold * 20.0 + 60.0)
                result["wall_s"] = time.monotonic() - started
                result["held_to_s"] = session.stage_time
            return result
    except BringupFailed as error:
        print(f"  {error}")
        return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stage-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--output", default="demo_output", help="folder for bags/ and plots/")
    parser.add_argument("--alphas", type=_alphas, default=[0.0, 0.3, 0.8, 1.0],
                        help="reset scaling factors to run (default 0,0.3,0.8,1)")
    parser.add_argument("--timeout", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                        default=120.0, help="goal timeout in stage seconds (default 120)")
    parser.add_argument("--hold", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                        default=120.0, help="stage seconds from the start of each move to the "
                                            "end of its run (default 120, as Fig. 3.8)")
    args = parser.parse_args(argv)
    output = Path(args.output).resolve()
    bags = output / "bags"
    if bags.is_dir():
        shutil.rmtree(bags)  # the demo's own folder: each run of the demo starts afresh
    bags.mkdir(parents=True)
    env = local_environment()
    runs = [("pid", None)] + [("reset_pid", alpha) for alpha in args.alphas]
    print(f"stage-demo: {_setup_preset()} ({DEMO_SETUP}), {TARGET_M * 1e6:g} um move, band 10 nm, "
          f"timeout {args.timeout:g} s, held to {args.hold:g} s; "
          f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}", flush=True)
    results = []
    for strategy, alpha in runs:
        label = strategy + ("" if alpha is None else f" alpha={alpha:g}")
        print(f"- {label}: ", end="", flush=True)
        result = run_one(strategy, alpha, bags, args.timeout, args.hold, env)
        if result is None:
            print("no result")
            return 1
        entered = result.get("in_position_s")
        print(f"{result['code']} (in position {'-' if entered is None else f'{entered:.3f} s'}, "
              f"{result.get('resets', 0)} resets; held to {result['held_to_s']:.1f} s; "
              f"{result['wall_s']:.1f} s wall)", flush=True)
        results.append((strategy, alpha, result))
    return report(results, bags, output / "plots", args.timeout, args.hold)


def report(results, bags: Path, plots: Path, timeout: float, hold: float) -> int:
    """Analyse the bags, compare with the in-process simulation, write the plots."""
    from stage_control.bags import analysis
    from stage_control.bags.plotting import require_matplotlib
    from stage_control.simulation import build_scenario, simulate
    runs = analysis.load_runs(sorted(analysis.bag_folders([bags])),
                              true_state=not require_matplotlib())
    if len(runs) != len(results):
        print(f"stage-demo: {len(runs)} recorded runs for {len(results)} moves", file=sys.stderr)
        return 1
    print("\nfrom the bags (stage-analyze) and from the in-process simulation of the same setup:")
    header = (f"{'controller':<20} {'code':<10} {'t_in [s]':>9} {'t_s bag [s]':>11} "
              f"{'t_s sim [s]':>11} {'left':>4} {'resets':>6} {'e_end [nm]':>10} "
              f"{'overshoot [nm]':>14}")
    print(header)
    print("-" * len(header))
    for (strategy, alpha, result), run in zip(results, runs):
        summary = run.summary()
        settled_at = summary["settled_at_s"]
        settle = None if settled_at is None else settled_at - summary["reference_end_s"]
        last = run.held if run.held and len(run.held["time"]) else run.state
        end_error = float(last["measured_carriage"][-1]) - summary["target_m"]
        span = float(last["time"][-1]) - float(run.state["time"][0])
        scenario = build_scenario(recorded_preset(run), strategy, alpha=alpha, target=TARGET_M)
        simulated = simulate(dataclasses.replace(scenario, duration=span)).metrics().settling_time_s
        label = strategy + ("" if alpha is None else f" alpha={alpha:g}")
        print(f"{label:<20} {result['code']:<10} {_seconds(summary['in_position_s']):>9} "
              f"{_seconds(settle):>11} {_seconds(simulated):>11} {summary['left_band']:4d} "
              f"{summary['resets']:6d} {end_error * 1e9:10.1f} {summary['overshoot_m'] * 1e9:14.1f}")
    print(f"\nt_in: first in the 10 nm band for 0.5 s (the move's SUCCEEDED; '-': not within "
          f"{timeout:g} s); t_s: in the band from then on to the end of the {hold:g} s hold "
          f"('-': never); left: exits from the band after the result (controller/events); "
          f"resets: until the result; e_end: at the end of the hold")
    problem = require_matplotlib()
    if problem:
        print(f"plots skipped: {problem}")
    else:
        written = analysis.write_plots(runs, plots)
        print(f"plots: {len(written)} PNG files in {plots}/")
    print(f"bags:  {bags}/ (analyse again with: stage-analyze {bags} --plot {plots})")
    return 0


def recorded_preset(run):
    """The preset the plant of ``run`` ran: its preset with the friction laws and the start
    position it recorded (the demo's setup turns the spindle by a ``ripple_phase``)."""
    from stage_control.interface import PLANT_NODE
    from stage_sim.friction import FrictionLaw
    from stage_sim.presets import get_preset
    recorded = run.node_config(PLANT_NODE)
    preset = get_preset(recorded["parameters"]["preset"])
    laws = tuple(None if law is None else FrictionLaw(**law) for law in recorded["plant"]["friction"])
    return dataclasses.replace(preset, plant=dataclasses.replace(preset.plant, friction=laws),
                               start=float(recorded["parameters"]["initial_position"]))


def _setup_preset() -> str:
    """The plant's preset in the demo's shipped setup."""
    import yaml
    from stage_control.nodes.bringup import node_parameters, resolve_config
    from stage_control.interface import PLANT_NODE
    return str(node_parameters(yaml.safe_load(resolve_config(DEMO_SETUP).read_text()), PLANT_NODE)["preset"])


def _seconds(value) -> str:
    return "-" if value is None else f"{value:.3f}"


if __name__ == "__main__":
    sys.exit(main())

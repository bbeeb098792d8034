"""``stage-tune``: extremum-seeking tuning of reset PID over repeated moves on the simulated stage (Sec. 5.2).

In process on the compiled kernel: every round makes ``--moves-per-round``
moves of ``--step`` m from seeded starts (within ``--start-spread`` m) with the
commanded set, each watched for ``--window`` s, while the static friction level
drifts over the moves (a ramp from ``--level-start`` to ``--level-end`` times
the preset's, with seeded ``--level-jitter``).  The round's robust cost (the
``--quantile`` of the settling times, a penalty for an unsettled move and for
consecutive-reset episodes) feeds the extremum-seeking law, which commands the
next set, always inside the bounds, the linear stability range and Assumption 1.
A move that faults stops tuning; the last safe set is restored and the exit
status is 3.

Prints one line per round (cost, settled fraction, commanded set, estimate);
``--csv FILE`` writes one row per move, ``--plot FILE`` cost, parameters and
friction level over the moves.  ``--compare`` also runs every alpha of a grid
held fixed on the same last ``--last-moves`` moves and prints the tuned
quantile against the best fixed alpha (chosen in hindsight) and alpha = 0.3.
``--nodes`` makes every move through the ROS nodes instead: per move it
brings up the stage (``stage-bringup`` of ``--config``, lockstep, recorder in
continuous mode into its own bag folder under ``--record-dir``) with the
move's friction level and start written into the plant's parameters,
commands the move through the setpoint service with the commanded set, holds
the setpoint for the window, shuts the stage down and scores the move from its
bag alone.  Lockstep runs reproduce the in-process kernel, so both ways give
the same tuning run.  Bad arguments exit with status 2.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys

import numpy as np

from stage_control.cli.common import finite_float, plotting_refused
from stage_control.interface import json_safe

SAFE_ADVICE_ALPHA = 0.3      # the thesis' "use a low alpha" (Sec. 5.2), as a fixed reference


def parse_assignments(text: str) -> dict:
    """``name=value,...`` with finite values."""
    out = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name, _, value = part.partition("=")
        try:
            number = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: expected name=value") from None
        if not np.isfinite(number):
            raise argparse.ArgumentTypeError(f"{part!r}: the value must be finite")
        out[name.strip()] = number
    return out


def build_parser() -> argparse.ArgumentParser:
    from stage_control.tuning.cost import CostSpec
    from stage_control.tuning.extremum_seeking import SeekerGains
    gains, cost = SeekerGains(), CostSpec()
    parser = argparse.ArgumentParser(prog="stage-tune", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="nano_stage", help="preset (default nano_stage)")
    parser.add_argument("--strategy", default="reset_pid", choices=("reset_pid", "damped_reset"))
    parser.add_argument("--tune", default="alpha",
                        help="tuned parameters, comma-separated from alpha, eta1, eta2, kc, ki (default alpha)")
    parser.add_argument("--start", type=parse_assignments, default={},
                        help="start values, e.g. alpha=0.3,eta2=1 (default alpha=0.3, the rest the preset's)")
    parser.add_argument("--bounds", type=parse_assignments, default={},
                        help="bounds as name_low=..,name_high=.. (default: default_bounds)")
    parser.add_argument("--rounds", type=int, default=30, help="tuning rounds (default 30)")
    parser.add_argument("--moves-per-round", type=int, default=8, help="moves per round (default 8)")
    parser.add_argument("--step", type=finite_float(0.0, 1.0e-3, strict_low=True, unit="m"), default=1.0e-6,
                        help="move length in m (default 1e-6)")
    parser.add_argument("--window", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"), default=10.0,
                        help="stage seconds watched per move (default 10)")
    parser.add_argument("--start-spread", type=finite_float(0.0, 1.0e-3, unit="m"), default=1.0e-6,
                        help="starts drawn within this many m (default 1e-6, Sec. 3.5.4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of starts and drift (default 0)")
    parser.add_argument("--level-start", type=finite_float(0.1, 10.0), default=1.0,
                        help="friction level factor at the first move (default 1)")
    parser.add_argument("--level-end", type=finite_float(0.1, 10.0), default=1.1,
                        help="friction level factor at the last move (default 1.1)")
    parser.add_argument("--level-jitter", type=finite_float(0.0, 0.5), default=0.0,
                        help="standard deviation of the seeded per-move jitter of the level (default 0)")
    parser.add_argument("--amplitude", type=finite_float(0.0, 0.5, strict_low=True), default=gains.amplitude,
                        help=f"perturbation amplitude, normalised (default {gains.amplitude})")
    parser.add_argument("--gain", type=finite_float(0.0, strict_low=True), default=gains.gain,
                        help=f"gradient gain, normalised per s of cost (default {gains.gain})")
    parser.add_argument("--max-step", type=finite_float(0.0, 1.0, strict_low=True), default=gains.max_step,
                        help=f"largest step per round, normalised (default {gains.max_step})")
    parser.add_argument("--washout", type=finite_float(0.0, 1.0, strict_low=True), default=gains.washout,
                        help=f"high-pass forgetting factor (default {gains.washout})")
    parser.add_argument("--quantile", type=finite_float(0.0, 1.0, strict_low=True), default=cost.quantile,
                        help=f"quantile of the settling times in the cost (default {cost.quantile})")
    parser.add_argument("--unsettled-penalty", type=finite_float(0.0, 3600.0, unit="s"),
                        default=cost.unsettled_penalty_s,
                        help=f"s added to the window for a move not settled (default {cost.unsettled_penalty_s})")
    parser.add_argument("--burst-penalty", type=finite_float(0.0, 3600.0, unit="s"), default=cost.burst_penalty_s,
                        help=f"s per consecutive-reset episode per move (default {cost.burst_penalty_s})")
    parser.add_argument("--compare", action="store_true",
                        help="also run fixed alphas on the last moves (hindsight grid) and alpha = 0.3")
    parser.add_argument("--grid", type=int, default=21, help="alphas of the --compare grid (default 21)")
    parser.add_argument("--last-moves", type=int, help="moves scored by --compare (default 40, or all if fewer)")
    parser.add_argument("--csv", metavar="FILE", help="write one row per move")
    parser.add_argument("--plot", metavar="FILE", help="write a PNG of cost and parameters over the moves")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--nodes", action="store_true",
                        help="make every move through the nodes (one bring-up and one bag per move)")
    parser.add_argument("--config", default="nano_stage_demo",
                        help="--nodes: parameter file or shipped setup (default nano_stage_demo)")
    parser.add_argument("--record-dir", default="tune_bags", help="--nodes: folder of the bags (default tune_bags)")
    return parser


#: the plant's friction parameters of the contact on each mass (msg_docs/parameters.md)
_FRICTION_FIELDS = ("static_pos", "static_neg", "coulomb_pos", "coulomb_neg")
_TUNED_FIELDS = ("alpha", "eta1", "eta2", "kp", "ki", "kd", "kd_motor")
HOLD_TOLERANCE_S = 0.01


def _move_parameters(base: dict, schedule, move: int, window: float) -> dict:
    """The parameter file of one move: the move's start and friction level on the plant, the window on
    the controller, the recorder in continuous mode."""
    from stage_control.nodes.bringup import node_parameters
    from stage_control.interface import CONTROLLER_NODE, JOINTS, PLANT_NODE, RECORDER_NODE, friction_parameter
    from stage_control.tuning.uncertainty import varied_friction
    preset = schedule.preset
    start, level = float(schedule.starts()[move]), float(schedule.levels()[move])
    varied = varied_friction(preset, level=level)
    data = {key: {"ros__parameters": dict(value.get("ros__parameters", {}))} for key, value in base.items()}
    plant = node_parameters(data, PLANT_NODE)
    plant["initial_position"] = start
    for joint, law in zip(JOINTS[-preset.plant.dof:], varied.plant.friction):
        if law is not None:
            for name in _FRICTION_FIELDS:
                plant[friction_parameter(joint, name)] = float(getattr(law, name))
    controller = node_parameters(data, CONTROLLER_NODE)
    controller["band_watch_time"] = float(window)
    controller["goal_timeout"] = float(window)
    # one bag per bring-up with the held samples after the result, whatever the setup's recorder mode
    recorder = node_parameters(data, RECORDER_NODE)
    if recorder is None:
        recorder = data.setdefault(f"/**/{RECORDER_NODE}", {"ros__parameters": {"use_sim_time": True}})[
            "ros__parameters"]
    recorder["mode"] = "continuous"
    return data


def _node_move(schedule, config, move: int, base: dict, folder, window: float, burst_gap: float, env: dict):
    """One move through a freshly brought-up stage; its :class:`MoveOutcome` read from its bag.

    A stage that does not come up, a refused move, no result or a FAULT result is a faulted
    move (tuning stops and keeps the last safe set)."""
    from pathlib import Path

    import yaml

    from stage_control.bags import analysis
    from stage_control.cli.session import BringupFailed, stage_session
    from stage_control.metrics import consecutive_reset_episodes, settling_time
    from stage_control.tuning.moves import MoveOutcome
    folder = Path(folder)
    bags = folder / f"move{move:05d}"
    bags.mkdir(parents=True, exist_ok=True)
    parameters = folder / f"move{move:05d}.yaml"
    parameters.write_text(yaml.safe_dump(_move_parameters(base, schedule, move, window)))
    start, level = float(schedule.starts()[move]), float(schedule.levels()[move])
    try:
        with stage_session(parameters, bags, env, "stage_tune") as session:
            settings = {"strategy": config.strategy, "goal_timeout": window,
                        **{name: float(getattr(config, name)) for name in _TUNED_FIELDS}}
            answer = session.client.request_move(start + schedule.step, **settings)
            if not answer.accepted or answer.goal_id is None:
                print(f"stage-tune: move {move}: {answer.reason}", file=sys.stderr)
                return MoveOutcome(move, None, 0, 0, True, level)
            result = session.client.wait_result(answer.goal_id, window * 50.0 + 60.0)
            if result is not None:
                session.run_to(float(result["start_time_s"]) + window - HOLD_TOLERANCE_S,
                               window * 50.0 + 60.0)
    except BringupFailed as error:
        print(f"stage-tune: move {move}: {error}", file=sys.stderr)
        return MoveOutcome(move, None, 0, 0, True, level)
    if result is None or result.get("code") == "FAULT":
        return MoveOutcome(move, None, 0, 0, True, level)
    run = next(r for r in analysis.load_runs([bags], true_state=False) if r.goal_id == answer.goal_id)
    goal = run.goal
    held = run.held if run.held and len(run.held["time"]) else None

    def series(name):
        return np.concatenate((run.state[name], held[name])) if held else np.asarray(run.state[name])
    time, measured, count = series("time"), series("measured_carriage"), series("resets")
    begin = float(goal["start_time_s"])
    keep = time <= begin + window + HOLD_TOLERANCE_S
    time, measured, count = time[keep], measured[keep], count[keep]
    settle = settling_time(time - begin, measured - float(goal["setpoint_m"]),
                           float(goal["reference_end_s"]) - begin, float(goal["band_m"]), float(goal["dwell_s"]))
    # the controller's reset counter of every sample, held ones included (their events belong to no goal)
    resets = list(time[1:][np.diff(count) > 0]) + ([float(time[0])] if count.size and count[0] > 0 else [])
    resets.sort()
    return MoveOutcome(move, settle, len(resets), consecutive_reset_episodes(resets, burst_gap), False, level)


def node_runner(schedule, config_name: str, record_dir: str, window: float, burst_gap: float):
    """A runner for :func:`~stage_control.tuning.session.tune` that makes each move through the nodes.

    ``ValueError`` if the setup's plant runs another preset than the schedule's (the in-process
    tuning and the nodes would then move different stages)."""
    import yaml

    from stage_control.nodes.bringup import node_parameters, resolve_config
    from stage_control.cli.session import local_environment
    from stage_control.interface import PLANT_NODE
    base = yaml.safe_load(resolve_config(config_name).read_text())
    plant_preset = (node_parameters(base, PLANT_NODE) or {}).get("preset", "nano_stage")
    if plant_preset != schedule.preset.name:
        raise ValueError(f"--config={config_name!r} runs the plant preset {plant_preset!r}, "
                         f"not --preset={schedule.preset.name!r}; give a setup of that preset")
    env = local_environment()

    def run(configs, moves):
        return [[_node_move(schedule, config, move, base, record_dir, window, burst_gap, env) for move in moves]
                for config in configs]
    return run


def _settings(args, parser):
    """The tuning setup and the move schedule, or a parser error naming the bad argument."""
    from stage_control.simulation import build_scenario
    from stage_control.tuning.cost import CostSpec
    from stage_control.tuning.extremum_seeking import SeekerGains
    from stage_control.tuning.moves import MoveSchedule
    from stage_control.tuning.safe_set import Bound
    from stage_control.tuning.session import TuneSetup, default_bounds
    from stage_sim.presets import PRESETS
    if args.preset not in PRESETS:
        parser.error(f"--preset={args.preset!r}: allowed values are {', '.join(PRESETS)}")
    if not 1 <= args.rounds <= 10_000:
        parser.error(f"--rounds={args.rounds}: must be in [1, 10000]")
    if not 1 <= args.moves_per_round <= 1000:
        parser.error(f"--moves-per-round={args.moves_per_round}: must be in [1, 1000]")
    if not 2 <= args.grid <= 201:
        parser.error(f"--grid={args.grid}: must be in [2, 201]")
    names = [n.strip() for n in args.tune.split(",") if n.strip()]
    try:
        bounds = default_bounds(args.preset, args.strategy, names)
        overridden = []
        for bound in bounds:
            low = args.bounds.get(f"{bound.name}_low", bound.low)
            high = args.bounds.get(f"{bound.name}_high", bound.high)
            overridden.append(Bound(bound.name, low, high))
        unknown = set(args.bounds) - {f"{b.name}_{end}" for b in bounds for end in ("low", "high")}
        if unknown:
            parser.error(f"--bounds: unknown {', '.join(sorted(unknown))}; allowed: name_low, name_high "
                         f"for the tuned {', '.join(names)}")
        defaults = build_scenario(args.preset, args.strategy).controller
        start = {n: float(getattr(defaults, n)) if n != "kc" else float(defaults.kp) for n in names}
        if "alpha" in start:
            start["alpha"] = SAFE_ADVICE_ALPHA
        unknown = set(args.start) - set(names)
        if unknown:
            parser.error(f"--start: {', '.join(sorted(unknown))} not tuned (tuned: {', '.join(names)})")
        start.update(args.start)
        setup = TuneSetup(args.strategy, tuple(overridden), start,
                          SeekerGains(args.amplitude, args.gain, args.max_step, args.washout),
                          CostSpec(args.quantile, args.unsettled_penalty, args.burst_penalty),
                          args.moves_per_round, args.rounds)
        schedule = MoveSchedule(PRESETS[args.preset], setup.moves, args.step, args.window, args.seed,
                                args.start_spread, args.level_start, args.level_end, args.level_jitter)
        from stage_control.tuning.session import safe_set_for
        safe_set_for(args.preset, setup)       # refuses an unsafe start
    except ValueError as error:
        parser.error(str(error))
    if args.last_moves is None:
        args.last_moves = min(40, setup.moves)
    if not 1 <= args.last_moves <= setup.moves:
        parser.error(f"--last-moves={args.last_moves}: must be in [1, {setup.moves}] (rounds x moves per round)")
    return setup, schedule


def _format_set(theta: dict) -> str:
    return " ".join(f"{name}={value:.4g}" for name, value in theta.items())


def compare(args, setup, schedule, result) -> dict:
    """The tuned quantile of the last moves against fixed alphas on the same moves."""
    from stage_control.tuning.session import fixed_sets, quantile_of_moves, schedule_runner
    made = result.move_outcomes()
    last = made[-args.last_moves:]
    moves = [o.move for o in last]
    alphas = [float(a) for a in np.round(np.linspace(0.0, 1.0, args.grid), 6)]
    if SAFE_ADVICE_ALPHA not in alphas:
        alphas.append(SAFE_ADVICE_ALPHA)
    others = {k: v for k, v in result.final_set.items() if k != "alpha"}
    runner = schedule_runner(schedule, setup.cost.burst_gap_s, workers=2)
    outcomes = fixed_sets(args.preset, setup.strategy, [{**others, "alpha": a} for a in alphas], moves, runner)
    scores = {a: quantile_of_moves(o, args.window, setup.cost) for a, o in zip(alphas, outcomes)}
    best = min(scores, key=scores.get)
    return {"moves": moves, "tuned_quantile_s": quantile_of_moves(last, args.window, setup.cost),
            "best_fixed_alpha": best, "best_fixed_quantile_s": scores[best],
            "safe_advice_alpha": SAFE_ADVICE_ALPHA, "safe_advice_quantile_s": scores[SAFE_ADVICE_ALPHA],
            "fixed_quantile_s": {f"{a:g}": s for a, s in sorted(scores.items())}}


def write_csv(path: str, result) -> None:
    names = list(result.records[0].commanded) if result.records else []
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["round", "move", "friction_level", *names, "settling_time_s", "resets",
                         "consecutive_reset_episodes", "round_cost_s", *[f"estimate_{n}" for n in names]])
        for record in result.records:
            for o in record.outcomes:
                writer.writerow([record.iteration, o.move, f"{o.level:.6g}",
                                 *[f"{record.commanded[n]:.9g}" for n in names],
                                 "" if o.settling_time_s is None else f"{o.settling_time_s:.6g}",
                                 o.resets, o.episodes, f"{record.cost:.6g}",
                                 *[f"{record.estimate[n]:.9g}" for n in names]])


def write_plot(path: str, result, comparison: dict | None) -> None:
    """Cost per round, each tuned parameter (commanded and estimate) and the friction level, over moves."""
    from stage_control.bags.plotting import _pyplot
    plt = _pyplot()
    names = list(result.records[0].commanded)
    figure, axes = plt.subplots(len(names) + 2, 1, sharex=True, figsize=(8, 2.0 * (len(names) + 2)))
    per = len(result.records[0].outcomes)
    first_move = np.array([r.outcomes[0].move for r in result.records])
    axes[0].step(first_move, [r.cost for r in result.records], where="post", color="tab:blue")
    if comparison:
        axes[0].axhline(comparison["best_fixed_quantile_s"], color="tab:green", linestyle="--",
                        label=f"best fixed alpha={comparison['best_fixed_alpha']:g} (last moves)")
        axes[0].legend(fontsize=7)
    axes[0].set_ylabel("round cost [s]")
    for axis, name in zip(axes[1:], names):
        axis.step(first_move, [r.commanded[name] for r in result.records], where="post", color="0.6",
                  label="commanded")
        axis.plot(first_move + per, [r.estimate[name] for r in result.records], color="tab:red", label="estimate")
        axis.set_ylabel(name)
        axis.legend(fontsize=7)
    moves = result.move_outcomes()
    axes[-1].plot([o.move for o in moves], [o.level for o in moves], color="tab:brown")
    axes[-1].set_ylabel("friction level")
    axes[-1].set_xlabel("move")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.plot and plotting_refused("stage-tune"):
        return 2
    setup, schedule = _settings(args, parser)
    from stage_control.tuning.session import schedule_runner, tune

    def report(record) -> None:
        if not args.json:
            print(f"{record.iteration:5d} {record.outcomes[0].move:6d} {record.cost:9.3f} "
                  f"{record.settled_fraction:8.2f}  {_format_set(record.commanded):<28} "
                  f"-> {_format_set(record.estimate)}", flush=True)

    if not args.json:
        print(f"stage-tune: {args.preset}, {args.strategy}, tuning {', '.join(setup.start)}; "
              f"{setup.iterations} rounds x {setup.moves_per_iteration} moves of {args.step * 1e6:g} um, "
              f"{args.window:g} s each; friction level {args.level_start:g} -> {args.level_end:g} (seed {args.seed})")
        print(f"{'round':>5} {'move':>6} {'cost [s]':>9} {'settled':>8}  {'commanded':<28}    estimate")
    if args.nodes:
        try:
            runner = node_runner(schedule, args.config, args.record_dir, args.window, setup.cost.burst_gap_s)
        except FileNotFoundError as error:
            parser.error(f"--config: {error}")
        except ValueError as error:
            parser.error(str(error))
    else:
        runner = schedule_runner(schedule, setup.cost.burst_gap_s)
    result = tune(args.preset, setup, args.window, runner, report)
    comparison = compare(args, setup, schedule, result) if args.compare and result.records else None
    if args.csv and result.records:
        write_csv(args.csv, result)
    if args.plot and result.records:
        write_plot(args.plot, result, comparison)
    outcome = {"preset": args.preset, "strategy": args.strategy, "final_set": result.final_set,
               "stopped": result.stopped, "rounds": [
                   {"round": r.iteration, "cost_s": r.cost, "settled_fraction": r.settled_fraction,
                    "commanded": r.commanded, "estimate": r.estimate} for r in result.records],
               "comparison": comparison}
    if args.json:
        print(json.dumps(json_safe(outcome), allow_nan=False))
    else:
        if result.stopped:
            print(f"stopped: {result.stopped}")
        print(f"set left on the stage: {_format_set(result.final_set)}")
        if comparison:
            print(f"last {len(comparison['moves'])} moves, {setup.cost.quantile:g}-quantile of the settling time: "
                  f"tuned {comparison['tuned_quantile_s']:.3f} s; best fixed alpha="
                  f"{comparison['best_fixed_alpha']:g} (hindsight) {comparison['best_fixed_quantile_s']:.3f} s; "
                  f"alpha={SAFE_ADVICE_ALPHA:g} {comparison['safe_advice_quantile_s']:.3f} s")
        for label, path in (("csv", args.csv), ("plot", args.plot)):
            if path:
                print(f"{label}: {path}")
    return 3 if result.stopped else 0


if __name__ == "__main__":
    sys.exit(main())

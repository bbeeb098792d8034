"""``stage-repeat``: repeated 1 um moves with slightly varied starts, per controller (Sec. 3.5.4, Fig. 3.9).

Each of ``--runs`` starts is drawn from a seeded generator as the thesis varies
them: the carriage (and the motor with it) starts anywhere within 1 um, and the
spindle orientation anywhere within 2 pi / 100 rad, which shifts the phase of a
position-dependent friction level by ``orientation x lead / period`` (lead
0.5 mm per turn, App. D.1; no effect, and ``null`` in the report, when the
preset's friction has neither ripple nor roughness).
Every controller makes the same move (``--step``, default 1 um) from every
start, in process on the compiled kernel (one lane per controller, one kernel
call per start), over ``--duration`` (120 s).

``--nodes`` makes the same moves through the ROS nodes instead: for every start
and controller it brings up a fresh stage (``stage-bringup`` of the preset's
shipped setup, lockstep, the plant starting at the carriage offset, the clock
running ``--duration`` s past the move's result), makes the move through the
setpoint service, records it to its own bag under ``--bags`` and shuts the
stage down.  The start's spindle orientation reaches the plant as the phase of
its position-dependent friction (parameter ``friction_<contact>.ripple_phase``,
which the roughness profile shares with the ripple).  The report is then
computed from the bags alone (the start from the plant's recorded initial
position and friction phase) and compared with the in-process run of the same
starts (exit status 1 if any number differs).  The default preset is
``nano_stage_fig38``, the friction model that ranks the controllers as Fig. 3.8.

``--friction-scale``, ``--roughness-seed`` and ``--creep-viscosity`` /
``--creep-onset`` make the plant's friction differ from the preset's while every
controller keeps the preset's settings (its friction level, the presliding
model of ``ff``): the levels of every contact scaled, the roughness profile
drawn from another seed, a creep junction in series with a Maxwell-slip
contact (:class:`PlantVariant`).  ``ff`` is reset PID with the
presliding feedforward (``presliding_reset``, Sec. 5.2) at the preset's alpha.

Per controller it reports the settled-for-good time (last entry into the 10 nm
band, held for the dwell to the end) as min / median / max over the settled
runs, the fraction of runs settled, the consecutive-reset episodes: two or
more resets less than ``--burst-gap`` apart (the elastic overshoot after a large
reset that Sec. 3.5.3 describes), and the resets that slid the stage: after
which the carriage moved more than ``SLIDE_DISTANCE_M`` within the burst gap, a
reset that broke the contact loose rather than an elastic jump (a large alpha
overcompensates after a stick held by the stronger level, and the step of the
force rings the contact past its level).  Same seed, same numbers.  ``--plot FILE``
draws the error of every run per controller, the fastest one highlighted, like
Fig. 3.9.  Bad arguments exit with status 2.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
from pathlib import Path

import numpy as np

from stage_control.cli.common import finite_float, plotting_refused
from stage_control.cli.session import BringupFailed, local_environment, stage_session
from stage_control.interface import json_safe
from stage_control.metrics import consecutive_reset_episodes, resets_that_slid

#: carriage travel per spindle turn (Table A.1, App. D.1): presets.NANO_SPINDLE_PITCH_M, written
#: out so that the command line starts without the compiled kernels (a test keeps them equal)
SPINDLE_LEAD_M = 5.0e-4
CARRIAGE_SPREAD_M = 1.0e-6               # Sec. 3.5.4
ORIENTATION_SPREAD_RAD = 2.0 * math.pi / 100.0
DEFAULT_CONTROLLERS = "pid,0,0.25,0.5,0.75"   # Fig. 3.9
#: a reset slid the stage if the carriage then moved farther than this (m): ten 10 nm bands, beyond
#: the elastic jumps of the shipped contacts and the ringing after them up to alpha = 0.75
#: (docs/nano_experiments.md section 4)
SLIDE_DISTANCE_M = 1.0e-7


#: the controller names of ``--controllers`` besides reset PID's alphas
NAMED_CONTROLLERS = {"pid": "pid", "ff": "presliding_reset"}


def parse_controllers(text: str) -> list[tuple[str, float | None]]:
    """``pid``, ``ff`` (presliding feedforward) or an alpha in [0, 1] (reset PID), comma-separated."""
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part in NAMED_CONTROLLERS:
            out.append((NAMED_CONTROLLERS[part], None))
            continue
        try:
            alpha = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: expected 'pid', 'ff' or an alpha in [0, 1]") from None
        if not 0.0 <= alpha <= 1.0:
            raise argparse.ArgumentTypeError(f"alpha={part}: must lie in [0, 1]")
        out.append(("reset_pid", alpha))
    if not out:
        raise argparse.ArgumentTypeError("no controller given")
    return out


def draw_starts(seed: int, runs: int) -> list[tuple[float, float]]:
    """``(carriage offset m, spindle orientation rad)`` of each run."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0.0, CARRIAGE_SPREAD_M)), float(rng.uniform(0.0, ORIENTATION_SPREAD_RAD)))
            for _ in range(runs)]


def turns_with_spindle(preset) -> bool:
    """Whether ``preset``'s friction depends on the spindle orientation (a ripple or a roughness)."""
    return any(law is not None and law.is_position_dependent for law in preset.plant.friction)


def oriented_phase(law, orientation: float) -> float:
    """The phase (rad) of ``law``'s position-dependent levels with the spindle turned by
    ``orientation`` (rad): one turn moves the carriage by SPINDLE_LEAD_M, so the phase of a
    profile of period P moves by ``orientation * lead / P``."""
    return (law.ripple_phase + orientation * SPINDLE_LEAD_M / law.ripple_period) % (2.0 * math.pi)


def orientation_from_phase(law, phase: float) -> float:
    """The orientation (rad) that turns ``law`` to ``phase``: the inverse of :func:`oriented_phase`,
    within one period of the profile (2 pi P / lead rad, a full turn for a one-turn profile)."""
    return ((phase - law.ripple_phase) % (2.0 * math.pi)) * law.ripple_period / SPINDLE_LEAD_M


def oriented(preset, orientation: float):
    """``preset`` with its position-dependent friction (ripple and roughness, App. D) turned by
    the spindle ``orientation`` (rad), see :func:`oriented_phase`."""
    laws = tuple(law if law is None or not law.is_position_dependent else dataclasses.replace(
        law, ripple_phase=oriented_phase(law, orientation)) for law in preset.plant.friction)
    return dataclasses.replace(preset, plant=dataclasses.replace(preset.plant, friction=laws))


@dataclasses.dataclass(frozen=True)
class PlantVariant:
    """How the plant differs from its preset's, while the controllers keep the preset's settings.

    Every contact's levels times ``friction_scale``; the roughness profile drawn
    from ``roughness_seed``; a creep junction that flows at ``creep_viscosity``
    (N s/m) beyond ``creep_onset`` of the levels (:class:`stage_sim.friction.FrictionLaw`).
    ``None``: the preset's.  A bad value raises ``ValueError`` naming the field: ``friction_scale``
    at once, the others in :meth:`apply`, where the friction law checks them.
    """

    friction_scale: float = 1.0
    roughness_seed: int | None = None
    creep_viscosity: float | None = None
    creep_onset: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.friction_scale) and self.friction_scale > 0.0):
            raise ValueError(f"friction_scale={self.friction_scale!r}: must be > 0")

    def changes(self, law) -> dict:
        """The fields of ``law`` this variant sets, with their new values."""
        out = {name: getattr(law, name) * self.friction_scale for name in VARIANT_LEVELS}
        for name in ("roughness_seed", "creep_viscosity", "creep_onset"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    def apply(self, preset):
        """``preset`` with this plant (``ValueError`` naming the field if the law refuses it)."""
        laws = tuple(law if law is None else dataclasses.replace(law, **self.changes(law))
                     for law in preset.plant.friction)
        return dataclasses.replace(preset, plant=dataclasses.replace(preset.plant, friction=laws))

    def report(self) -> dict:
        """The variant as the report's fields."""
        return dataclasses.asdict(self)


#: the friction levels ``--friction-scale`` scales
VARIANT_LEVELS = ("static_pos", "static_neg", "coulomb_pos", "coulomb_neg")
#: the fields of a variant that reach the plant node as parameters ``friction_<joint>.<field>``
VARIANT_FIELDS = VARIANT_LEVELS + ("roughness_seed", "creep_viscosity", "creep_onset")


def run_outcome(lane: int, offset: float, orientation: float | None, time, measured_load, target: float,
                band: float, dwell: float, reset_times, burst_gap: float) -> dict:
    """One run's outcome from its samples: stage time (s, 0 at the move's start) and carriage readings (m).

    ``orientation`` is ``None`` for a preset whose friction does not turn with the spindle."""
    from stage_control.metrics import settling_time
    return {"controller": lane, "carriage_offset_m": offset, "orientation_rad": orientation,
            "settling_time_s": settling_time(time, np.asarray(measured_load) - target, 0.0, band, dwell),
            "resets": len(reset_times),
            "consecutive_reset_episodes": consecutive_reset_episodes(reset_times, burst_gap),
            "resets_that_slid": resets_that_slid(time, measured_load, reset_times, SLIDE_DISTANCE_M, burst_gap)}


def summarise(controllers, runs: list[dict]) -> list[dict]:
    """Per controller: min / median / max settling over the settled runs, fraction settled, reset bursts,
    and the median over all runs (an unsettled run counting as longer than any; ``None`` if the median
    run did not settle): the statistic of the Fig. 3.8 ranking over a start set."""
    summaries = []
    for lane, (strategy, alpha) in enumerate(controllers):
        mine = [r for r in runs if r["controller"] == lane]
        times = [r["settling_time_s"] for r in mine if r["settling_time_s"] is not None]
        every = statistics.median([math.inf if r["settling_time_s"] is None else r["settling_time_s"]
                                   for r in mine]) if mine else math.inf
        summaries.append({
            "strategy": strategy, "alpha": alpha, "runs": len(mine), "settled": len(times),
            "fraction_settled": len(times) / len(mine) if mine else 0.0,
            "settling_min_s": min(times) if times else None,
            "settling_median_s": statistics.median(times) if times else None,
            "settling_max_s": max(times) if times else None,
            "settling_median_all_s": every if math.isfinite(every) else None,
            "consecutive_reset_episodes": sum(r["consecutive_reset_episodes"] for r in mine),
            "resets_that_slid": sum(r["resets_that_slid"] for r in mine)})
    return summaries


def _outcome(preset_name: str, step: float, duration: float, controllers, runs: list[dict],
             variant: PlantVariant) -> dict:
    from stage_control.simulation import build_scenario
    base = build_scenario(preset_name, "pid")
    return {"preset": preset_name, **variant.report(), "step_m": step, "duration_s": duration,
            "band_m": base.band, "dwell_s": base.dwell, "sample_time_s": base.preset.sample_time,
            "controllers": summarise(controllers, runs), "runs": runs}


def repeat(preset_name, controllers, starts, step: float, duration: float, burst_gap: float,
           keep_errors: bool = False, variant: PlantVariant = PlantVariant()) -> dict:
    """Every controller from every start, in process; per-run outcomes and per-controller summaries.

    ``preset_name`` is a preset's name or a :class:`stage_sim.presets.Preset` (a variant built in
    code, as ``scripts/presliding_studies.py`` builds them).  The plant is ``variant`` of the
    preset's; the controllers are the preset's."""
    from stage_control.closed_loop import EVENT_KINDS, LoopSetup, controller_rows, run_lanes
    from stage_control.simulation import build_scenario
    base = build_scenario(preset_name, "pid")
    preset = base.preset
    configs = [build_scenario(preset_name, strategy, alpha=alpha).controller for strategy, alpha in controllers]
    rows = [controller_rows(config, preset.sample_time) for config in configs]
    gains, flags = np.array([g for g, _ in rows]), np.array([f for _, f in rows])
    samples = int(round(duration / preset.sample_time)) + 1
    time = np.arange(samples) * preset.sample_time
    lanes, dof = len(controllers), preset.plant.dof
    reset_code = EVENT_KINDS.index("reset")
    turns = turns_with_spindle(preset)
    plant_preset = variant.apply(preset)
    runs = []
    for offset, orientation in starts:
        setup = LoopSetup.from_preset(oriented(plant_preset, orientation),
                                      np.full(samples, offset + step),
                                      np.zeros(samples))
        result = run_lanes(setup, gains, flags, np.full((lanes, dof), offset), np.zeros((lanes, dof)),
                           np.zeros(lanes), record_every=1, workers=2)
        for lane in range(lanes):
            measured = result.signals[lane, :, 1]
            run = run_outcome(lane, offset, orientation if turns else None, time, measured, offset + step,
                              base.band, base.dwell, time[result.events[lane] == reset_code], burst_gap)
            if keep_errors:
                run["error"] = measured - (offset + step)
            runs.append(run)
    return _outcome(preset_name, step, duration, controllers, runs, variant)


# -- through the nodes, one recorded bag per move ------------------------------------------------
#: wall seconds a move through the nodes may take per stage second (lockstep on a loaded machine)
WALL_S_PER_STAGE_S = 20.0
#: the recorded orientation may differ from the drawn one by the rounding of its phase (rad)
ORIENTATION_TOLERANCE_RAD = 1.0e-12


def node_setup(preset_name: str, offset: float, orientation: float, duration: float, path: Path,
               variant: PlantVariant = PlantVariant()) -> Path:
    """The shipped setup of ``preset_name`` for one move from ``offset`` (m) with the spindle
    turned by ``orientation`` (rad), written to ``path``.

    The plant starts at ``offset`` at rest, each position-dependent contact
    with its phase turned by the orientation (:func:`oriented_phase`, the
    plant's ``friction_<contact>.ripple_phase``); the goal times out after
    ``duration`` s and a result in position keeps the lockstep clock running
    ``duration`` s more (``band_watch_time``), so every move covers at least
    ``duration`` s of stage time; the recorder writes one continuous bag.  The
    plant's friction is that of ``variant`` (its parameters
    ``friction_<joint>.<field>``).
    """
    import yaml
    from stage_control import interface
    from stage_control.nodes.bringup import node_parameters, resolve_config
    from stage_sim.presets import get_preset
    document = yaml.safe_load(resolve_config(preset_name).read_text()) or {}
    parameters = {}
    for node in (interface.PLANT_NODE, interface.CONTROLLER_NODE, interface.RECORDER_NODE):
        found = node_parameters(document, node)
        parameters[node] = found if found is not None else \
            document.setdefault(f"/**/{node}", {}).setdefault("ros__parameters", {})
    parameters[interface.PLANT_NODE]["initial_position"] = float(offset)
    plant = get_preset(preset_name).plant
    varied = variant.apply(get_preset(preset_name)).plant
    for contact, (law, changed) in enumerate(zip(plant.friction, varied.friction)):
        if law is None:
            continue
        joint = interface.JOINTS[-plant.dof:][contact]
        fields_ = {name: getattr(changed, name) for name in VARIANT_FIELDS
                   if getattr(changed, name) != getattr(law, name)}
        if law.is_position_dependent:
            fields_["ripple_phase"] = oriented_phase(law, orientation)
        for name, value in fields_.items():
            parameters[interface.PLANT_NODE][interface.friction_parameter(joint, name)] = \
                float(value) if name != "roughness_seed" else int(value)
    parameters[interface.CONTROLLER_NODE].update(goal_timeout=float(duration), band_watch_time=float(duration))
    parameters[interface.RECORDER_NODE]["mode"] = "continuous"
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    return path


def move_through_nodes(params_file: Path, record_dir: Path, strategy: str, alpha: float | None,
                       target: float, duration: float, env: dict) -> str:
    """Bring a stage up, make one move, hold it to ``duration`` s of stage time, shut down.

    Returns ``""`` or what went wrong.  The bag in ``record_dir`` holds the move.
    """
    try:
        with stage_session(params_file, record_dir, env, "stage_repeat") as session:
            settings = {"strategy": strategy}
            if alpha is not None:
                settings["alpha"] = alpha
            answer = session.client.request_move(target, **settings)
            if not answer.accepted or answer.goal_id is None:
                return f"move refused: {answer.reason}"
            result = session.client.wait_result(answer.goal_id, duration * WALL_S_PER_STAGE_S + 60.0)
            if result is None:
                return "no result"
            end = result["start_time_s"] + duration
            if not session.run_to(end, duration * WALL_S_PER_STAGE_S + 60.0):
                return f"the stage did not run to {end:g} s"
            return ""
    except BringupFailed as error:
        return str(error)


def repeat_through_nodes(preset_name: str, controllers, starts, step: float, duration: float,
                         burst_gap: float, bags: Path, keep_errors: bool = False,
                         variant: PlantVariant = PlantVariant()) -> dict:
    """Every controller from every start through a freshly brought-up stage, one bag per move;
    the report is then computed from the bags alone (:func:`outcome_from_bags`)."""
    import tempfile
    env = local_environment()   # the user's domain or a random private one, localhost-only
    bags.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="stage_repeat_") as scratch:
        for index, (offset, orientation) in enumerate(starts):
            params = node_setup(preset_name, offset, orientation, duration,
                                Path(scratch) / f"start{index:03d}.yaml", variant)
            for lane, (strategy, alpha) in enumerate(controllers):
                folder = bags / f"start{index:03d}_controller{lane:02d}"
                folder.mkdir()
                problem = move_through_nodes(params, folder, strategy, alpha, offset + step, duration, env)
                if problem:
                    raise RuntimeError(f"start {index}, {strategy} alpha={alpha}: {problem}")
    return outcome_from_bags(bags, preset_name, controllers, step, duration, burst_gap, keep_errors, variant)


def outcome_from_bags(bags: Path, preset_name: str, controllers, step: float, duration: float,
                      burst_gap: float, keep_errors: bool = False,
                      variant: PlantVariant = PlantVariant()) -> dict:
    """The report of :func:`repeat` from the bags of :func:`repeat_through_nodes` alone.

    Per bag (one move): the controller from the goal, the start from the
    plant's recorded ``initial_position`` and, for a preset whose friction turns
    with the spindle, the orientation from the phase of the plant's recorded
    friction (:func:`orientation_from_phase`); the move's samples and the held
    ones after its result, the first ``duration`` s of them; the resets where
    the recorded reset count grows.
    """
    from stage_control.bags import analysis
    from stage_control.interface import PLANT_NODE
    from stage_sim.presets import get_preset
    laws = get_preset(preset_name).plant.friction
    turning = next((j for j, law in enumerate(laws) if law is not None and law.is_position_dependent), None)
    folders = analysis.bag_folders(sorted(p for p in Path(bags).iterdir() if p.is_dir()))
    runs = []
    for run in analysis.load_runs(folders, true_state=False):
        strategy = run.goal["strategy"]
        alpha = run.goal["controller"].get("alpha") if strategy == "reset_pid" else None
        key = (strategy, None if alpha is None else float(alpha))
        if key not in controllers:
            raise ValueError(f"{run.bag}: controller {key} is not one of {controllers}")
        orientation = None
        if turning is not None:
            recorded = run.plant.get("friction") or []
            if len(recorded) != len(laws) or not recorded[turning]:
                raise ValueError(f"{run.bag}: the plant's friction is not recorded, or not that of "
                                 f"preset {preset_name!r}")
            orientation = orientation_from_phase(laws[turning], float(recorded[turning]["ripple_phase"]))
        offset = float(run.node_config(PLANT_NODE)["parameters"]["initial_position"])
        held = run.held if run.held else {name: np.empty(0) for name in run.state}
        series = {name: np.concatenate((run.state[name], held[name]))
                  for name in ("time", "measured_carriage", "resets")}
        sample_time = float(run.goal["sample_time_s"])
        samples = int(round(duration / sample_time)) + 1
        index = np.rint((series["time"][:samples] - run.goal["start_time_s"]) / sample_time)
        if len(index) < samples or np.any(index != np.arange(samples)):
            raise ValueError(f"{run.bag}: the first {samples} samples of the move ({duration:g} s) are not all "
                             f"in the bag ({len(index)} recorded)")
        time = index * sample_time
        counts = np.concatenate(([0.0], series["resets"][:samples]))
        reset_times = np.repeat(time, np.maximum(np.diff(counts), 0).astype(int))
        measured, target = series["measured_carriage"][:samples], float(run.goal["setpoint_m"])
        outcome = run_outcome(controllers.index(key), offset, orientation, time, measured, target,
                              float(run.goal["band_m"]), float(run.goal["dwell_s"]), reset_times, burst_gap)
        if keep_errors:
            outcome["error"] = measured - target
        runs.append(outcome)
    outcome = _outcome(preset_name, step, duration, controllers, runs, variant)
    outcome["bags"] = [str(folder) for folder in folders]
    return outcome


def _nodes_problem(args) -> str:
    """Why ``--nodes`` cannot run these arguments, or ``""``."""
    from stage_control.nodes.bringup import resolve_config
    try:
        resolve_config(args.preset)
    except FileNotFoundError as error:
        return f"--nodes: --preset={args.preset!r} has no shipped setup to bring up ({error})"
    if Path(args.bags).exists():
        return f"--bags={args.bags!r}: exists already; give a new folder"
    return ""


def differences(outcome: dict, other: dict) -> list[str]:
    """Runs and summaries of two reports that differ, as sentences (empty: the same numbers)."""
    out = []
    if len(outcome["runs"]) != len(other["runs"]):
        return [f"{len(outcome['runs'])} runs against {len(other['runs'])}"]
    fields = ("controller", "carriage_offset_m", "orientation_rad", "settling_time_s", "resets",
              "consecutive_reset_episodes", "resets_that_slid")
    for number, (mine, theirs) in enumerate(zip(outcome["runs"], other["runs"])):
        for name in fields:
            a, b = mine[name], theirs[name]
            same = a == b or (name == "orientation_rad" and a is not None and b is not None
                              and abs(a - b) <= ORIENTATION_TOLERANCE_RAD)
            if not same:
                out.append(f"run {number}: {name} {a!r} against {b!r}")
    for mine, theirs in zip(outcome["controllers"], other["controllers"]):
        if mine != theirs:
            out.append(f"{_label(mine)}: summary {mine} against {theirs}")
    return out


def _label(summary: dict) -> str:
    if summary["strategy"] == "presliding_reset":
        return "presliding ff"
    return "pid" if summary["alpha"] is None else f"reset alpha={summary['alpha']:g}"


def table_rows(outcome: dict) -> list[str]:
    """The summary table, one row per controller."""
    def seconds(value):
        return f"{value:9.2f}" if value is not None else f"{'-':>9}"
    rows = [f"{'controller':<20} {'settled':>8} {'min [s]':>9} {'median [s]':>10} {'max [s]':>9} "
            f"{'median all [s]':>14} {'reset bursts':>12} {'resets slid':>11}"]
    for s in outcome["controllers"]:
        rows.append(f"{_label(s):<20} {str(s['settled']) + '/' + str(s['runs']):>8} "
                    f"{seconds(s['settling_min_s'])} {seconds(s['settling_median_s']):>10} "
                    f"{seconds(s['settling_max_s'])} {seconds(s['settling_median_all_s']):>14} "
                    f"{s['consecutive_reset_episodes']:12d} {s['resets_that_slid']:11d}")
    rows.append("min / median / max over the settled runs; median all: over every run, an unsettled one "
                "counting as longer than any ('-': the median run did not settle); resets slid: resets that "
                "broke the contact loose")
    return rows


def write_plot(outcome: dict, path: str) -> None:
    """Fig. 3.9: the error of every run per controller (grey), the fastest settled one in red."""
    from stage_control.bags.plotting import _pyplot
    plt = _pyplot()
    summaries = outcome["controllers"]
    figure, axes = plt.subplots(len(summaries), 1, sharex=True, figsize=(8, 2.2 * len(summaries)))
    axes = np.atleast_1d(axes)
    time = np.arange(len(outcome["runs"][0]["error"])) * outcome["sample_time_s"]
    band_nm = outcome["band_m"] * 1e9
    for lane, (axis, summary) in enumerate(zip(axes, summaries)):
        mine = [r for r in outcome["runs"] if r["controller"] == lane]
        settled = [r for r in mine if r["settling_time_s"] is not None]
        fastest = min(settled, key=lambda r: r["settling_time_s"]) if settled else None
        for run in mine:
            if run is not fastest:
                axis.plot(time, run["error"] * 1e9, color="0.6", linewidth=0.6)
        if fastest is not None:
            axis.plot(time, fastest["error"] * 1e9, color="tab:red", linewidth=0.9)
        for level in (-band_nm, band_nm):
            axis.axhline(level, color="black", linestyle="--", linewidth=0.6)
        axis.set_ylim(-6 * band_nm, 6 * band_nm)
        axis.set_ylabel("error [nm]")
        axis.set_title(_label(summary), fontsize=9)
    axes[-1].set_xlabel("time [s]")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stage-repeat", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="nano_stage_fig38",
                        help="preset (default nano_stage_fig38, the Fig. 3.8 friction model)")
    parser.add_argument("--controllers", type=parse_controllers, default=parse_controllers(DEFAULT_CONTROLLERS),
                        help=f"'pid', 'ff' (reset PID with the presliding feedforward) and reset alphas, "
                             f"comma-separated (default {DEFAULT_CONTROLLERS})")
    parser.add_argument("--runs", type=int, default=8, help="starts per controller (default 8, Fig. 3.9)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts (default 0)")
    parser.add_argument("--step", type=finite_float(0.0, 1.0e-3, strict_low=True, unit="m"), default=1.0e-6,
                        help="move length in m (default 1e-6)")
    parser.add_argument("--duration", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                        default=120.0, help="stage seconds per run (default 120)")
    parser.add_argument("--burst-gap", type=finite_float(0.0, 10.0, strict_low=True, unit="s"),
                        default=0.05, help="resets closer than this (s) form a burst (default 0.05)")
    parser.add_argument("--friction-scale", type=finite_float(0.0, 10.0, strict_low=True, unit=""), default=1.0,
                        help="the plant's friction levels times this; the controllers keep the preset's "
                             "(default 1)")
    parser.add_argument("--roughness-seed", type=int, help="the plant's roughness profile from this seed "
                        "(default: the preset's); the controllers keep the preset's settings")
    parser.add_argument("--creep-viscosity", type=finite_float(0.0, unit="N s/m"),
                        help="the plant's Maxwell-slip contact creeps through a junction of this viscosity beyond "
                             "--creep-onset of its levels (default: the preset's; 0: no creep)")
    parser.add_argument("--creep-onset", type=finite_float(0.0, 1.0, strict_low=True, unit=""),
                        help="the fraction of the levels beyond which that junction flows (default: the preset's)")
    parser.add_argument("--nodes", action="store_true",
                        help="run every move through a freshly brought-up stage (stage-bringup of the preset's "
                             "shipped setup, lockstep), one bag per move; report from the bags, checked against "
                             "the in-process run of the same starts")
    parser.add_argument("--bags", metavar="DIR", default="repeat_bags",
                        help="with --nodes: folder for the bags, must not exist yet (default repeat_bags)")
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of the table")
    parser.add_argument("--plot", metavar="FILE", help="write a PNG like Fig. 3.9")
    args = parser.parse_args(argv)
    if not 1 <= args.runs <= 1000:
        parser.error(f"--runs={args.runs}: must be in [1, 1000]")
    if args.roughness_seed is not None and not 0 <= args.roughness_seed < 2 ** 53:
        parser.error(f"--roughness-seed={args.roughness_seed}: must be in [0, 2**53)")
    if args.plot and plotting_refused("stage-repeat"):
        return 2
    from stage_sim.presets import PRESETS
    if args.preset not in PRESETS:
        parser.error(f"--preset={args.preset!r}: allowed values are {', '.join(PRESETS)}")
    for strategy in sorted({strategy for strategy, _ in args.controllers}):
        problem = PRESETS[args.preset].strategy_problem(strategy)
        if problem:
            parser.error(f"--controllers: {problem}")
    variant = PlantVariant(args.friction_scale, args.roughness_seed, args.creep_viscosity, args.creep_onset)
    try:
        variant.apply(PRESETS[args.preset])
    except ValueError as error:
        parser.error(f"--preset={args.preset!r} with this plant: {error}")
    starts = draw_starts(args.seed, args.runs)
    if args.nodes:
        problem = _nodes_problem(args)
        if problem:
            parser.error(problem)
        try:
            outcome = repeat_through_nodes(args.preset, args.controllers, starts, args.step, args.duration,
                                           args.burst_gap, Path(args.bags), keep_errors=bool(args.plot),
                                           variant=variant)
        except (RuntimeError, ValueError) as error:
            print(f"stage-repeat: --nodes: {error}", file=sys.stderr)
            return 1
        in_process = repeat(args.preset, args.controllers, starts, args.step, args.duration, args.burst_gap,
                            variant=variant)
        outcome["differences_from_in_process"] = differences(outcome, in_process)
    else:
        outcome = repeat(args.preset, args.controllers, starts, args.step, args.duration, args.burst_gap,
                         keep_errors=bool(args.plot), variant=variant)
    if args.plot:
        write_plot(outcome, args.plot)
    for run in outcome["runs"]:
        run.pop("error", None)
    if args.json:
        print(json.dumps(json_safe(outcome), allow_nan=False))
        return 1 if outcome.get("differences_from_in_process") else 0
    print(f"stage-repeat: {args.preset}, {args.step * 1e6:g} um, {args.runs} starts (seed {args.seed}), "
          f"{args.duration:g} s each")
    print("\n".join(table_rows(outcome)))
    if args.nodes:
        found = outcome["differences_from_in_process"]
        print(f"from {len(outcome['bags'])} bags in {args.bags}/; the in-process run of the same starts "
              + ("gives the same numbers for every run" if not found else "differs:\n  " + "\n  ".join(found)))
    if args.plot:
        print(f"plot: {args.plot}")
    return 1 if outcome.get("differences_from_in_process") else 0


if __name__ == "__main__":
    sys.exit(main())

"""``stage-identify``: identification of a stage from recorded experiments (thesis Ch. 2).

Subcommands, each on bags recorded during the controller's experiment modes
(or any bag with the contract's topics):

* ``frf``: closed-loop FRF of every goal with an excitation (three-point
  method; on a multisine also the local polynomial method) and the fitted
  2-mass model;
* ``fit``: as ``frf``, and writes the fitted model as a preset file that
  ``stage-simulate --preset-file`` reads;
* ``breakaway``: every goal is one open-loop force ramp;
* ``presliding``: the same ramps fitted with the Maxwell-slip presliding
  contact (stiffness, elements, levels), its damping fitted to the jumps of
  ``force_reset`` experiments and its scatter to their spread over many
  places, written as a preset file;
* ``creep``: every goal is one force held after a slide (``force_reset`` with
  ``reset_alpha`` -1); the creep junction fitted to the rates under the held
  forces, written as a preset file;
* ``friction-curve``: every goal is one constant-velocity run.

``--run`` first brings the stage up (``stage-bringup CONFIG --record-dir DIR``
as a subprocess; CONFIG a shipped setup or a parameter file), runs the
subcommand's experiments through the client and analyses the bags it recorded.  ``--json`` prints one object; ``--plot DIR``
writes PNG figures.  A bag that
lacks what the analysis needs exits with status 2 and a message naming it;
nothing is written then.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from stage_control import interface
from stage_control.cli.common import finite_float, plotting_refused
from stage_control.identification import creep, excitation, fit, frf, friction as friction_id, presliding
from stage_control.identification.bags import load_records
from stage_control.interface import json_safe
from stage_sim.presets import PRESET_FILE_FRICTION_KEYS, PRESETS, get_preset, load_preset_file

#: a record needs at least this many samples for one Welch frame of 16 and two multisine periods
MIN_SAMPLES = 64


class AnalysisError(ValueError):
    """A bag cannot give what the subcommand needs (the message names it)."""


def _excited(records):
    chosen = [r for r in records if len(r.time) >= MIN_SAMPLES and np.std(r.excitation) > 0.0]
    if chosen:
        return chosen
    if not any(r.has_excitation_topic for r in records):
        raise AnalysisError(f"no '{interface.EXCITATION}' topic in the bag(s): record an experiment "
                            "(experiment=noise or multisine) so that d_s is published")
    if all(len(r.time) < MIN_SAMPLES for r in records):
        raise AnalysisError(f"every goal is too short: fewer than {MIN_SAMPLES} samples")
    raise AnalysisError("the excitation topic holds only zeros: nothing was injected")


def _initial_plant(args, record):
    name = args.initial_preset or record.preset or "nano_stage"
    plant = get_preset(name).plant
    if plant.dof != 2:
        raise AnalysisError(f"--initial-preset={name!r} is a 1-mass plant; the fit needs a 2-mass start")
    values = fit.parameter_values(plant)
    for item in filter(None, (args.start or "").split(",")):
        key, _, text = item.partition("=")
        if key not in values:
            raise AnalysisError(f"--start {key!r}: choose from {', '.join(fit.PARAMETERS)}")
        try:
            values[key] = float(text)
        except ValueError:
            raise AnalysisError(f"--start {key}={text!r}: not a number") from None
    try:
        return name, fit.linear_plant(values, name=name)
    except ValueError as error:
        raise AnalysisError(f"--start: {error}") from None


def _frf_result(args, record) -> tuple[dict, list, fit.FitResult, str]:
    ts = record.sample_time
    estimates = []
    design = excitation.detect_multisine(record.excitation, ts)
    if design is not None and len(record.time) >= 2 * design.period_samples:
        estimates.append(frf.local_polynomial(record.excitation, record.force, record.carriage, ts,
                                              design))
    if args.frame_length is not None and args.frame_length > len(record.time):
        raise AnalysisError(f"--frame-length={args.frame_length}: the record has only "
                            f"{len(record.time)} samples")
    estimates.append(frf.three_point(record.excitation, record.force, record.carriage, ts,
                                     frame_length=args.frame_length, overlap=args.overlap))
    best = estimates[0]
    base, start = _initial_plant(args, record)
    nyquist = 0.5 / ts
    band = tuple(args.band) if args.band else (best.frequency.min(), min(best.frequency.max(), 0.9 * nyquist))
    free = tuple(args.free.split(","))
    result = fit.fit_two_mass(best, start, free=free, band=band, sample_time=ts,
                              weighting=args.weighting)
    near = best.band(0.8 * result.resonance_hz, 1.2 * result.resonance_hz)
    welch = estimates[-1]
    welch_near = welch.band(0.8 * result.resonance_hz, 1.2 * result.resonance_hz)
    coherence = (float(min(welch.coherence_s[welch_near].min(), welch.coherence_ps[welch_near].min()))
                 if welch_near.any() else math.nan)
    summary = {"bag_goal": record.label, "method": best.method,
               "methods": [e.method for e in estimates], "samples": int(len(record.time)),
               "samples_left_out": record.left_out, "sample_time_s": ts, "band_hz": list(band),
               "coherence_min_near_resonance": coherence, "initial_preset": base,
               "welch": welch.settings, **result.as_dict()}
    if len(estimates) == 2:
        lpm = estimates[0]
        common = lpm.band(*band) & near
        if common.any():
            relative_lpm = np.mean(lpm.variance[common] / np.abs(lpm.plant[common]) ** 2)
            at = np.interp(lpm.frequency[common], welch.frequency,
                           welch.variance / np.abs(welch.plant) ** 2)
            summary["lpm_over_welch_variance"] = float(relative_lpm / np.mean(at))
        summary["crest_factor"] = design.crest_factor()
    return summary, estimates, result, base


def _base_preset(base_arg, records, default: str):
    """The preset a fit builds on, and its file (or ``None``): ``--base`` as a preset file or name,
    else the bag's preset, else ``default``."""
    if base_arg and Path(base_arg).is_file():
        try:
            return load_preset_file(base_arg), base_arg
        except ValueError as error:
            raise AnalysisError(f"--base={base_arg!r}: {error}") from None
    try:
        return get_preset(base_arg or records[0].preset or default), None
    except ValueError as error:
        raise AnalysisError(f"--base: {error}; or a preset file") from None


def _preset_on_base(base, base_file, name, contact, friction, description, source) -> dict:
    """The preset file's content: ``base`` with its contact ``contact`` replaced by ``friction``.

    On a base file (``base_file``), the file's own plant, base and sources carry over, and ``source``
    joins its friction source; on a preset name, the file names the base, and every field not
    fitted is the base's."""
    if base_file:
        preset = json.loads(Path(base_file).read_text())
        sources = dict(preset.get("sources", {}))
        sources["friction"] = "; ".join(filter(None, (sources.get("friction"), source)))
    else:
        preset, sources = {"base": base.name}, {"friction": f"{source}; every other field the base's"}
    preset.update(name=name, description=description, contact=contact, friction=friction, sources=sources)
    return preset


def _write_preset_file(path: str, preset: dict) -> str:
    """Write ``preset`` as JSON to ``path`` (through a partial file, so a reader never sees half)."""
    text = json.dumps(json_safe(preset), indent=2, allow_nan=False)
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_suffix(target.suffix + ".partial")
    partial.write_text(text + "\n")
    partial.replace(target)
    return str(target)


def command_frf(args, write_preset: bool = False) -> dict:
    records = _excited(load_records(args.bags))
    record = records[-1] if args.goal is None else next(
        (r for r in records if r.label.endswith(f"#{args.goal}")), None)
    if record is None:
        raise AnalysisError(f"--goal={args.goal}: no goal with an excitation has that id "
                            f"(found: {', '.join(r.label for r in records)})")
    summary, estimates, result, base = _frf_result(args, record)
    preset = None
    if write_preset:
        values = result.values
        preset = {"base": base, "name": args.name or f"{base}_identified",
                  "description": f"{base} with the 2-mass model fitted to {record.label}",
                  "plant": {"masses": [values["motor_mass"], values["load_mass"]],
                            "stiffness": values["stiffness"], "damping": values["damping"],
                            "ground_damping": [values["motor_ground_damping"],
                                               values["load_ground_damping"]]},
                  "sources": {"plant": f"stage-identify fit of {record.label} ({summary['method']}, "
                                       f"free: {', '.join(result.free)})"}}
        summary["preset_file"] = str(args.output)
    if args.plot:
        from stage_control.identification.plots import plot_frf
        summary["plots"] = plot_frf(estimates, result, args.plot, record.sample_time)
    if preset is not None:     # written last: a failed plot leaves no file
        _write_preset_file(args.output, preset)
    return summary


def command_breakaway(args) -> dict:
    records = [r for r in load_records(args.bags)
               if len(r.time) >= MIN_SAMPLES and r.experiment.get("kind") != "force_reset"]
    if not records:
        raise AnalysisError(f"no goal with at least {MIN_SAMPLES} samples (one force ramp each)")
    ramps = []
    for record in records:
        resolution = args.resolution or get_preset(record.preset or "nano_stage").load_encoder.resolution
        ramps.append(friction_id.breakaway(record.force, record.carriage, record.sample_time, resolution,
                                           args.slip_velocity))
    summary = {"ramps": [r.as_dict() for r in ramps]}
    for direction, key in ((1, "static_friction_pos_n"), (-1, "static_friction_neg_n")):
        values = [r.global_slip_n for r in ramps if r.direction == direction and math.isfinite(r.global_slip_n)]
        summary[key] = float(np.mean(values)) if values else math.nan
    # a ramp that never slid says nothing about the static friction but that it is higher
    summary["not_broken_away"] = [
        {"direction": ramp.direction, "highest_force_n": float(np.max(np.abs(record.force)))}
        for record, ramp in zip(records, ramps) if not math.isfinite(ramp.global_slip_n)]
    if args.plot:
        from stage_control.identification.plots import plot_breakaway
        summary["plots"] = plot_breakaway(records, ramps, args.plot)
    return summary


#: the resets (1 + alpha) |phi| whose elastic jumps a presliding fit predicts, and the held force
JUMP_ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0)
JUMP_HELD_FRACTION = 0.87   # of the +x level: the held force of a stick near the level (50 N of 57.5 N)


def command_presliding(args) -> dict:
    """Fit the Maxwell-slip contact to the ramps of the bags, its damping and scatter to their resets;
    write it as a preset file."""
    records = [r for r in load_records(args.bags) if len(r.time) >= MIN_SAMPLES]
    if not records:
        raise AnalysisError(f"no goal with at least {MIN_SAMPLES} samples (one force ramp each)")
    base, base_file = _base_preset(args.base, records, "nano_stage_presliding_reference")
    resolution = args.resolution or base.load_encoder.resolution
    resets = [r for r in records if r.experiment.get("kind") == "force_reset"]
    ramps, not_broken = [], []
    for record in (r for r in records if r.experiment.get("kind") != "force_reset"):
        ramp = presliding.ramp_for_fit(record.force, record.carriage, record.sample_time, resolution,
                                       args.slip_velocity)
        if ramp is None:
            not_broken.append({"direction": 1 if np.mean(record.force) >= 0.0 else -1,
                               "highest_force_n": float(np.max(np.abs(record.force)))})
        else:
            ramps.append(ramp)
    if not_broken:
        raise AnalysisError(f"{len(not_broken)} ramp(s) never broke away (up to "
                            f"{max(r['highest_force_n'] for r in not_broken):.4g} N): the levels are "
                            "unknown; ramp further with --ramp-force-max")
    try:
        result = presliding.fit_presliding(ramps, resolution, args.max_elements)
    except ValueError as error:
        raise AnalysisError(str(error)) from None
    held = JUMP_HELD_FRACTION * result.static_pos_n
    summary = {**result.as_dict(), "base": base.name,
               "ramps": [{"direction": r.direction, "global_slip_n": r.global_slip_n, "samples": len(r.force),
                          "start_state": state} for r, state in zip(ramps, result.start_states)],
               "jump_held_n": held,
               "jump_per_reset_m": {str(alpha): result.jump(held, (1.0 + alpha) * held)
                                    for alpha in JUMP_ALPHAS}}
    contact, law = next((j, law) for j, law in enumerate(base.plant.friction) if law is not None)
    fields_ = {key: value for key, value in asdict(law).items() if key in PRESET_FILE_FRICTION_KEYS}
    drop_pos, drop_neg = law.coulomb_pos / law.static_pos, law.coulomb_neg / law.static_neg
    stiffness = result.stiffness_n_per_m
    fields_.update(static_pos=result.static_pos_n, static_neg=result.static_neg_n,
                   coulomb_pos=drop_pos * result.static_pos_n, coulomb_neg=drop_neg * result.static_neg_n,
                   asperity_stiffness=stiffness, presliding_elements=result.elements, presliding_scatter=0.0)

    def damping(ratio: float) -> float:
        return 2.0 * ratio * math.sqrt(stiffness * base.plant.masses[contact])

    fits = _ResetFits(resets, base, contact, law, fields_, damping, resolution, summary)
    damping_fit = fits.damping()
    ratio = args.damping_ratio if damping_fit is None else damping_fit.damping_ratio
    fields_["asperity_damping"] = damping(ratio)
    if damping_fit is None:
        damping_source = f"damping ratio {ratio:g} given (--damping-ratio; no force_reset experiment in the bags)"
    else:
        damping_source = (f"damping ratio {ratio:.3g} fitted to the jumps of {len(damping_fit.measured_m)} "
                          f"resets (rms residual {damping_fit.rms_residual_m:.3g} m)")
    scatter_fit = fits.scatter() if args.scatter is None else None
    scatter = scatter_fit.scatter if scatter_fit is not None else (args.scatter or 0.0)
    fields_["presliding_scatter"] = scatter
    if scatter_fit is not None:
        scatter_source = (f"scatter {scatter:.3g} from the spread of one reset's jumps over "
                          f"{scatter_fit.places} places")
    else:
        scatter_source = (f"scatter {scatter:g} given (--scatter)" if args.scatter is not None else
                          f"scatter 0 (no reset repeated at {presliding.SCATTER_MIN_PLACES} places or more)")
    summary.update(damping_ratio=ratio, presliding_scatter=scatter)
    labels = ", ".join(r.label for r in records)
    source = (f"stage-identify presliding of {labels}: levels from the global slip, "
              f"{result.elements} elements of {stiffness:.4g} N/m in all (rms residual "
              f"{result.rms_residual_m:.3g} m at a {resolution:g} m count); {damping_source}; "
              f"{scatter_source}; Stribeck drop and roughness of the base")
    preset = _preset_on_base(base, base_file, args.name or f"{base.name}_presliding_identified", contact, fields_,
                             f"{base.name} with the Maxwell-slip contact that stage-identify presliding fitted to "
                             f"{len(ramps)} breakaway ramps and {len(resets)} resets", source)
    summary["preset_file"] = _write_preset_file(args.output, preset)
    return summary


class _ResetFits:
    """The damping and the scatter from the ``force_reset`` records; notes in ``summary``.

    A reset that broke the contact loose (:func:`presliding.broke_loose`), or a record without a
    held and a reset phase, says nothing about the presliding and is left out, named.  The
    damping is fitted with fixed shares (the model's scatter 0) to every other reset; the scatter
    to the spread of the reset repeated at the most places, with the damping found.
    """

    def __init__(self, resets, base, contact, law, fields_, damping, resolution, summary) -> None:
        self.base, self.contact, self.law, self.fields, self.damping_of = base, contact, law, fields_, damping
        self.resolution, self.summary = resolution, summary
        self.jumps, self.settings, loose, incomplete = [], [], [], []
        for record in resets:
            jump = presliding.reset_jump(record.label, record.force, record.carriage, record.sample_time)
            if jump is None:
                incomplete.append(record.label)
            elif presliding.broke_loose(jump, float(record.experiment.get("reset_dwell_s", 0.0)),
                                        record.sample_time):
                loose.append(record.label)
            else:
                self.jumps.append(jump)
                self.settings.append(record.experiment)
        summary.update(resets_broke_loose=loose, resets_without_reset=incomplete)
        if resets and not self.jumps:
            raise AnalysisError(
                f"no force_reset goal held its contact through the reset: {len(loose)} broke it loose "
                f"(reset less, --reset-alphas, or from a lower force, --reset-held-fraction), {len(incomplete)} "
                "had no held and reset phase of 2 samples each (they never slid, --ramp-force-max, or slid "
                "on while held, --reset-held-fraction)")
        if resets:
            self.sample_time = resets[0].sample_time
            self.substeps = max(1, round(self.sample_time / (base.sample_time / base.substeps)))

    def _plant(self, **changes):
        fitted = replace(self.law, **{**self.fields, **changes})
        friction = tuple(fitted if j == self.contact else other for j, other in enumerate(self.base.plant.friction))
        return replace(self.base.plant, friction=friction)

    def damping(self):
        """The damping fit, or ``None`` without a reset."""
        if not self.jumps:
            return None
        try:
            result = presliding.fit_damping_ratio(
                self.jumps, lambda ratio: self._plant(asperity_damping=self.damping_of(ratio)), self.sample_time,
                self.substeps, (self.fields["static_pos"], self.fields["static_neg"]), self.resolution)
        except ValueError as error:
            raise AnalysisError(str(error)) from None
        self.summary.update(result.as_dict())
        for entry, jump in zip(self.summary["reset_jumps"], self.jumps):
            entry.update(label=jump.label, held_n=jump.held_n, reset_n=jump.reset_n)
        return result

    def scatter(self):
        """The scatter fit of the reset repeated at the most places, or ``None`` if none has enough."""
        groups = {}
        for jump, settings in zip(self.jumps, self.settings):
            key = (jump.direction, settings.get("reset_alpha"), settings.get("reset_held_fraction"))
            groups.setdefault(key, []).append(jump)
        repeated = max(groups.values(), key=len, default=[])
        if len(repeated) < presliding.SCATTER_MIN_PLACES:
            return None
        level = self.fields["static_pos"] if repeated[0].direction > 0 else self.fields["static_neg"]
        try:
            result = presliding.fit_scatter(
                repeated, lambda scatter, seed: self._plant(presliding_scatter=scatter, roughness_seed=seed),
                self.sample_time, self.substeps, level, self.resolution)
        except ValueError as error:
            raise AnalysisError(str(error)) from None
        self.summary.update(result.as_dict())
        return result


def command_creep(args) -> dict:
    """Fit the creep junction to the holds of the bags; write the base's contact with it as a preset file."""
    records = load_records(args.bags)
    holds, skipped = [], []
    for record in records:
        settings = record.experiment
        if settings.get("kind") != "force_reset" or settings.get("reset_alpha") != -1.0:
            skipped.append(record.label)
            continue
        hold = creep.creep_hold(record.label, record.force, record.carriage, record.sample_time, args.settle)
        if hold is None:
            skipped.append(record.label)
        else:
            holds.append(hold)
    if not holds:
        raise AnalysisError(f"no held force to fit: {len(records)} goal(s), none a force_reset with reset_alpha "
                            f"-1 holding {creep.MIN_HOLD_SAMPLES} samples or more after --settle {args.settle:g} s")
    base, base_file = _base_preset(args.base, records, "nano_stage_presliding")
    contact, law = next((j, law) for j, law in enumerate(base.plant.friction) if law is not None)
    if not law.is_presliding:
        raise AnalysisError(f"--base={args.base or base.name!r}: its contact has no Maxwell-slip elements, which a "
                            "creep junction needs; fit them first (stage-identify presliding)")
    resolution = args.resolution or base.load_encoder.resolution
    levels = {1: law.static_pos, -1: law.static_neg}
    # where the level, with its ripple and roughness, may lie below the held force, the contact may slide
    lowest = 1.0 - law.ripple_amplitude - law.roughness_amplitude
    sliding = [h.label for h in holds if abs(h.force_n) >= lowest * levels[h.direction]]
    holds = [h for h in holds if abs(h.force_n) < lowest * levels[h.direction]]
    if not holds:
        raise AnalysisError(f"every held force lay within the levels' ripple and roughness of the base's levels "
                            f"({lowest * levels[1]:.4g} / {lowest * levels[-1]:.4g} N or more), where the contact "
                            "may slide: hold at smaller fractions (--hold-fractions), or slide less before the "
                            "hold (--ramp-distance, --ramp-rate)")
    result = creep.fit_creep(holds, levels, resolution)
    summary = {**result.as_dict(), "base": base.name, "goals_left_out": skipped, "holds_near_the_level": sliding,
               "holds": [{"label": h.label, "direction": h.direction, "force_n": h.force_n,
                          "rate_m_per_s": h.rate_m_per_s, "creeps": h.creeps(resolution)} for h in holds]}
    fields_ = {key: value for key, value in asdict(law).items() if key in PRESET_FILE_FRICTION_KEYS}
    fields_.update(creep_viscosity=result.viscosity, creep_onset=result.onset)
    seen = (f"creep junction of {result.viscosity:.4g} N s/m beyond {result.onset:.4g} of the levels, fitted to "
            f"{result.creeping} creeping holds (rms residual {result.rms_residual_m_per_s:.3g} m/s)"
            if result.viscosity > 0.0 else "no creep seen")
    source = (f"stage-identify creep of {', '.join(h.label for h in holds)}: {seen}, {result.held_still} holds "
              "still")
    preset = _preset_on_base(base, base_file, args.name or f"{base.name}_creep_identified", contact, fields_,
                             f"{base.name} with the creep junction stage-identify creep fitted to "
                             f"{len(holds)} held forces", source)
    summary["preset_file"] = _write_preset_file(args.output, preset)
    return summary


def command_friction_curve(args) -> dict:
    records = [r for r in load_records(args.bags) if len(r.time) >= MIN_SAMPLES]
    points = [friction_id.steady_point(r.force, r.carriage, r.sample_time, args.settle_fraction)
              for r in records]
    if len(points) < 3:
        raise AnalysisError(f"friction-curve needs at least 3 constant-velocity goals; found {len(points)}")
    velocity, force = (np.array(v) for v in zip(*points))
    static = tuple(args.static) if args.static else None
    curves = friction_id.fit_friction_curve(velocity, force, static=static)
    summary = {"points": [{"velocity_m_per_s": v, "force_n": f} for v, f in points],
               "directions": [c.as_dict() for c in curves]}
    for key, field in (("coulomb_friction_n", "coulomb_n"), ("static_friction_n", "static_n"),
                       ("viscous_ns_per_m", "viscous_ns_per_m"),
                       ("stribeck_velocity_m_per_s", "stribeck_velocity_m_per_s")):
        summary[key] = float(np.mean([getattr(c, field) for c in curves]))
    if args.plot:
        from stage_control.identification.plots import plot_friction_curve
        summary["plots"] = plot_friction_curve(velocity, force, curves, args.plot)
    return summary


def _experiment_requests(args, start: float, preset) -> list[dict]:
    """The requests ``--run`` sends for the subcommand, from the position held at bring-up on ``preset``."""
    pd = {"strategy": "pd", "kp": args.kp, "kd": args.kd, "ki": 0.0}
    if args.command in ("frf", "fit"):
        kind = "multisine" if args.multisine else "noise"
        return [{"target": start + args.velocity * args.seconds, **pd, "experiment": kind,
                 "excitation_rms": args.rms, "experiment_velocity": args.velocity,
                 "excitation_band_low": args.excitation_band[0],
                 "excitation_band_high": args.excitation_band[1]}]
    if args.command == "creep":   # each hold after a slide of its own, alternately towards +x and -x
        if args.hold_time < 4.0 * preset.sample_time * (1.0 - 1e-9):
            raise AnalysisError(f"--hold-time={args.hold_time!r} is outside the allowed range: at least 4 sample "
                                f"periods ({4.0 * preset.sample_time:g} s)")
        force_max = args.ramp_force_max or preset.gains(preset.default_strategy)["output_limit"]
        hold = {**pd, "experiment": "force_reset", "ramp_rate": args.ramp_rate, "ramp_force_max": force_max,
                "reset_alpha": -1.0, "reset_dwell": 0.5 * args.hold_time}
        requests, position = [], start
        for fraction in args.hold_fractions:
            for direction in (1.0, -1.0):
                position += direction * args.ramp_distance
                requests.append({"target": position, **hold, "reset_held_fraction": fraction})
        return requests
    if args.command in ("breakaway", "presliding"):
        force_max = args.ramp_force_max or preset.gains(preset.default_strategy)["output_limit"]
        ramp = {**pd, "ramp_rate": args.ramp_rate, "ramp_force_max": force_max}
        requests = [{"target": start + direction * args.ramp_distance, **ramp, "experiment": "force_ramp"}
                    for direction in (1.0, -1.0)]
        if args.command == "presliding":   # then the resets, each after a slide of its own
            reset = {**ramp, "experiment": "force_reset", "reset_held_fraction": args.reset_held_fraction,
                     "reset_dwell": args.reset_dwell}
            # the largest towards +x at each of --scatter-resets places one distance apart, then each
            # alpha both ways: the largest towards -x last, since a reset that breaks the contact
            # loose leaves the stage sliding into the next experiment.  An experiment runs from where
            # the stage holds, so each target lies one distance from the one before
            position = start - args.ramp_distance   # where the ramps left the stage
            moves = [(1.0, max(args.reset_alphas))] * args.scatter_resets + [
                (direction, alpha) for alpha in sorted(args.reset_alphas) for direction in (1.0, -1.0)]
            for direction, alpha in moves:
                position += direction * args.ramp_distance
                requests.append({"target": position, **reset, "reset_alpha": alpha})
        return requests
    requests, position = [], start
    for sign in (1.0, -1.0):
        for speed in args.velocities:
            position += sign * speed * args.seconds
            requests.append({"target": position, **pd, "experiment": "constant_velocity",
                             "experiment_velocity": speed})
    return requests


def _setup_start(config: str):
    """The plant's preset and start position (m) of a setup: a shipped name or a parameter file."""
    import yaml
    from stage_control.nodes.bringup import node_parameters, resolve_config
    document = yaml.safe_load(resolve_config(config).read_text()) or {}
    plant = node_parameters(document, interface.PLANT_NODE)
    if plant is None:
        raise AnalysisError(f"--config={config!r}: --run needs a setup with a simulated plant, whose preset and "
                            "initial_position say where the stage starts (a bridged stage: record the "
                            "experiments through the setpoint service, then fit the bags)")
    preset = get_preset(plant.get("preset", "nano_stage"))
    return preset, float(plant.get("initial_position", preset.start))


def run_experiments(args, folder: Path) -> None:
    """Bring the stage up recording into ``folder``, run the experiments, shut it down."""
    import os
    import signal
    import subprocess

    preset, start = _setup_start(args.config)
    bringup = subprocess.Popen([str(Path(sys.executable).parent / "stage-bringup"), args.config,
                                "--record-dir", str(folder)], env=dict(os.environ),
                               stdout=sys.stderr.fileno())   # stdout stays one JSON object
    import rclpy
    from stage_control.nodes.client import StageClient
    rclpy.init()
    node = rclpy.create_node("stage_identify")
    try:
        client = StageClient(node)
        if not client.wait_for_server(60.0):
            raise AnalysisError("--run: the controller did not come up within 60 s")
        recorder_ready = client.spin_until(
            lambda: node.count_subscribers(f"/stage/{interface.CONTROLLER_STATE}") >= 1, 60.0)
        if not recorder_ready:
            raise AnalysisError("--run: the recorder did not come up within 60 s")
        for request in _experiment_requests(args, start, preset):
            answer = client.request_move(request.pop("target"), **request)
            if not answer.accepted:
                raise AnalysisError(f"--run: experiment refused: {answer.reason}")
            result = client.wait_result(answer.goal_id, args.run_timeout, tag=answer.tag)
            if result is None or result.get("code") != interface.SUCCEEDED:
                raise AnalysisError(f"--run: experiment goal {answer.goal_id} ended with {result}")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        bringup.send_signal(signal.SIGINT)
        try:
            bringup.wait(60.0)
        except subprocess.TimeoutExpired:
            bringup.kill()
            bringup.wait()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stage-identify", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    def preset_output(command):
        """``--output`` and ``--name`` of a command that writes a preset file."""
        command.add_argument("--output", required=True, metavar="FILE", help="preset file (JSON) to write")
        command.add_argument("--name", help="name of the written preset")

    def ramp_arguments(command, rate: float, rate_help: str, distance: float, distance_help: str):
        """The open-loop force ramp of ``--run``: its rate (N/s), highest force (N) and travel (m)."""
        command.add_argument("--ramp-rate", type=finite_float(0.0, strict_low=True, unit="N/s"), default=rate,
                             help=f"--run: {rate_help} (N/s)")
        command.add_argument("--ramp-force-max", type=finite_float(0.0, strict_low=True, unit="N"),
                             help="--run: highest ramp force (N); default: the stage's force limit "
                                  "(the controller's output_limit of --config)")
        command.add_argument("--ramp-distance", type=finite_float(0.0, strict_low=True, unit="m"),
                             default=distance, help=f"--run: {distance_help} (m)")

    def common(name, help_text):
        command = sub.add_parser(name, help=help_text)
        command.add_argument("bags", nargs="+", help="bag folders or folders of bags (with --run: "
                             "the folder to record into)")
        command.add_argument("--json", action="store_true", help="print one JSON object")
        command.add_argument("--plot", metavar="DIR", help="write PNG figures into DIR")
        run = command.add_argument_group("--run: bring up the stage and record the experiments first")
        run.add_argument("--run", action="store_true")
        run.add_argument("--config", default="nano_stage",
                         help="shipped setup or parameter file of stage-bringup")
        run.add_argument("--kp", type=finite_float(0.0, strict_low=True, unit="N/m"), default=1.0e7,
                         help="stabilising PD, N/m")
        run.add_argument("--kd", type=finite_float(0.0, unit="N s/m"), default=2.0e3, help="N s/m")
        run.add_argument("--run-timeout", type=finite_float(0.0, strict_low=True, unit="s"),
                         default=600.0, help="wall seconds per experiment")
        return command

    for name, text in (("frf", "closed-loop FRF and the fitted 2-mass model"),
                       ("fit", "as frf, and write the fitted model as a preset file")):
        command = common(name, text)
        command.add_argument("--goal", type=int, help="goal id (default: the last goal with an excitation)")
        command.add_argument("--frame-length", type=int, help="Welch frame (samples; default a tenth of the record)")
        command.add_argument("--overlap", type=int, help="Welch overlap (samples; default half a frame)")
        command.add_argument("--band", type=finite_float(0.0, strict_low=True, unit="Hz"), nargs=2,
                             metavar=("LOW", "HIGH"), help="fit band (Hz)")
        command.add_argument("--free", default="stiffness,damping",
                             help="fitted parameters, comma separated: " + ", ".join(fit.PARAMETERS))
        command.add_argument("--weighting", choices=fit.WEIGHTINGS, default="variance")
        command.add_argument("--initial-preset", choices=sorted(PRESETS),
                             help="start values and fixed parameters (default: the bag's preset)")
        command.add_argument("--start", metavar="NAME=VALUE,...",
                             help="start values that override the preset's (SI units), e.g. "
                                  "stiffness=2e6,damping=300")
        command.add_argument("--seconds", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                             default=40.0, help="--run: record length (s; Table 2.2: 40)")
        command.add_argument("--velocity", type=finite_float(0.0, strict_low=True, unit="m/s"),
                             default=1.0e-4, help="--run: carrier velocity (m/s)")
        command.add_argument("--rms", type=finite_float(0.0, strict_low=True, unit="N"), default=2.0,
                             help="--run: excitation rms (N)")
        command.add_argument("--excitation-band", type=finite_float(0.0, strict_low=True, unit="Hz"),
                             nargs=2, default=(1.0, 450.0), metavar=("LOW", "HIGH"))
        command.add_argument("--multisine", action="store_true", help="--run: a multisine, not noise")
        if name == "fit":
            preset_output(command)
    command = common("breakaway", "static friction from open-loop force ramps")
    command.add_argument("--resolution", type=finite_float(0.0, strict_low=True, unit="m"),
                         help="encoder count (m; default: the bag's preset's carriage encoder)")
    command.add_argument("--slip-velocity", type=finite_float(0.0, strict_low=True, unit="m/s"),
                         default=1e-6, help="speed that counts as sliding (m/s)")
    ramp_arguments(command, 20.0, "force ramp rate", 2e-6, "the ramp ends after this travel")
    command = common("presliding", "Maxwell-slip presliding contact from open-loop force ramps, "
                     "written as a preset file")
    command.set_defaults(config="nano_stage_presliding_reference")
    preset_output(command)
    command.add_argument("--base", metavar="PRESET_OR_FILE",
                         help="preset name or preset file (as stage-identify fit writes it) whose contact the "
                              "fit replaces and whose masses the damping ratio is of (default: the bag's "
                              "preset); a file's plant and sources carry over")
    command.add_argument("--resolution", type=finite_float(0.0, strict_low=True, unit="m"),
                         help="encoder count (m; default: the base's carriage encoder)")
    command.add_argument("--slip-velocity", type=finite_float(0.0, strict_low=True, unit="m/s"),
                         default=1e-6, help="speed that counts as sliding (m/s)")
    command.add_argument("--max-elements", type=int, choices=range(1, presliding.PRESLIDING_MAX_ELEMENTS + 1),
                         default=presliding.PRESLIDING_MAX_ELEMENTS, metavar="N",
                         help="most elements tried (1-8)")
    command.add_argument("--damping-ratio", type=finite_float(0.0, 10.0, unit=""), default=0.5,
                         help="damping ratio of the contact's mass on the fitted stiffness, used only when "
                              "the bags hold no force_reset experiment to fit it to")
    command.add_argument("--scatter", type=finite_float(0.0, 0.99, unit=""),
                         help="presliding_scatter of the written contact instead of the one fitted to a "
                              "reset repeated at several places (without such resets: 0, fixed shares)")
    ramp_arguments(command, 20.0, "force ramp rate", 2e-6, "the ramp ends after this travel")
    command.add_argument("--reset-alphas", type=finite_float(-1.0, 2.0, strict_low=True, unit=""), nargs="+",
                         default=[0.5, 0.75, 1.0], metavar="ALPHA",
                         help="--run: after the ramps, one force_reset per alpha and direction (the "
                              "largest towards -x last): the force held after a slide is reset to -alpha "
                              "times itself")
    command.add_argument("--reset-held-fraction", type=finite_float(0.0, 0.999, strict_low=True, unit=""),
                         default=0.9, help="--run: the held force, as a fraction of the force the stage slid at")
    command.add_argument("--reset-dwell", type=finite_float(0.0, 60.0, strict_low=True, unit="s"), default=0.2,
                         help="--run: how long the held and the reset force last (s)")
    command.add_argument("--scatter-resets", type=int, choices=range(0, 101), default=12, metavar="N",
                         help="--run: before those, the largest reset towards +x at N places one "
                              "--ramp-distance apart, for the scatter (0-100; 0: none)")
    command = common("creep", "creep junction of a Maxwell-slip contact from forces held after a slide, "
                     "written as a preset file")
    command.set_defaults(config="nano_stage_presliding")
    preset_output(command)
    command.add_argument("--base", metavar="PRESET_OR_FILE",
                         help="preset name or preset file (as stage-identify presliding writes it) whose "
                              "Maxwell-slip contact the junction joins, and whose levels the onset is a fraction "
                              "of (default: the bag's preset); a file's plant and sources carry over")
    command.add_argument("--resolution", type=finite_float(0.0, strict_low=True, unit="m"),
                         help="encoder count (m; default: the base's carriage encoder)")
    command.add_argument("--settle", type=finite_float(0.0, 10.0, unit="s"), default=0.02,
                         help="leading part of each hold left out (s): the ringing of the release")
    ramp_arguments(command, 50.0, "force ramp rate up to the slide", 2e-7,
                   "the slide before each hold, and the travel that ends a hold that creeps on")
    command.add_argument("--hold-fractions", type=finite_float(0.0, 0.999, strict_low=True, unit=""), nargs="+",
                         default=[0.95, 0.96, 0.97, 0.975, 0.98, 0.985], metavar="FRACTION",
                         help="--run: the held forces, as fractions of the force each slide slid at; "
                              "each towards +x and then -x (the default scans for an onset not known yet: "
                              "holds that slide on, near the level, are left out of the fit)")
    command.add_argument("--hold-time", type=finite_float(0.0, 120.0, strict_low=True, unit="s"), default=0.4,
                         help="--run: how long each force is held (s)")
    command = common("friction-curve", "friction characteristic from constant-velocity runs")
    command.add_argument("--settle-fraction", type=finite_float(0.0, 0.99), default=0.3,
                         help="leading part of each run left out (fraction)")
    command.add_argument("--static", type=finite_float(0.0, strict_low=True, unit="N"), nargs=2,
                         metavar=("POS", "NEG"), help="static friction per direction (N), e.g. from breakaway")
    command.add_argument("--velocities", type=finite_float(0.0, strict_low=True, unit="m/s"), nargs="+",
                         default=[5e-5, 2e-4, 1e-3], help="--run: run velocities (m/s), each both ways")
    command.add_argument("--seconds", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                         default=0.6, help="--run: length of each run (s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.plot and plotting_refused("stage-identify"):
        return 2
    try:
        if args.run:
            if len(args.bags) != 1:
                raise AnalysisError("--run records into one folder: give exactly one")
            folder = Path(args.bags[0])
            if folder.exists() and any(folder.iterdir()):
                raise AnalysisError(f"--run: {folder} is not empty; record into a new folder")
            run_experiments(args, folder)
        if args.command in ("frf", "fit"):
            summary = command_frf(args, write_preset=args.command == "fit")
        elif args.command == "breakaway":
            summary = command_breakaway(args)
        elif args.command == "presliding":
            summary = command_presliding(args)
        elif args.command == "creep":
            summary = command_creep(args)
        else:
            summary = command_friction_curve(args)
    except (AnalysisError, ValueError, FileNotFoundError) as error:
        print(f"stage-identify {args.command}: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(json_safe(summary), allow_nan=False))
    else:
        for key, value in summary.items():
            if not isinstance(value, (list, dict)):
                print(f"{key}: {value}")
    for ramp in summary.get("not_broken_away", []):
        print(f"stage-identify breakaway: the ramp in {'+' if ramp['direction'] > 0 else '-'}x never "
              f"broke away (up to {ramp['highest_force_n']:.4g} N): the static friction is higher; "
              "ramp further with --ramp-force-max (at most the stage's force limit)", file=sys.stderr)
    return 1 if summary.get("not_broken_away") else 0


if __name__ == "__main__":
    sys.exit(main())

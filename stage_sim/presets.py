"""Presets: whole simulated setups as data, each number with its unit and its source.

A preset holds the plant, the two encoders, the sample time and the defaults of
a run (reference, target, duration, band and the gains of every strategy).  The
gains are plain dictionaries of controller fields, so this module does not
depend on the control package.  ``Kc``-style gains (4.3) are given as ``kc``,
``td``, ``ti`` and converted by the consumer (``kp = Kc``, ``kd = Kc Td``,
``ki = Kc / Ti``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from stage_sim.encoder import EncoderSpec
from stage_sim.friction import FrictionLaw
from stage_sim.plant import PlantModel


@dataclass(frozen=True)
class Preset:
    """A simulated setup; SI units throughout (see ``sources`` for each number's origin)."""

    name: str
    description: str
    plant: PlantModel
    motor_encoder: EncoderSpec
    load_encoder: EncoderSpec
    sample_time: float
    substeps: int
    reference: str
    target: float
    duration: float
    band: float
    dwell: float
    strategy_gains: dict
    default_strategy: str = "pid"
    start: float = 0.0
    motion_limits: dict = field(default_factory=dict)
    travel: tuple[float, float] = (-1.0, 1.0)
    sources: dict = field(default_factory=dict)
    #: why a strategy is not offered on this stage, by strategy name
    unsupported: dict = field(default_factory=dict)
    #: the actuator's force ceiling (N; its source in ``sources["force_limit"]``): the most a
    #: controller may command on this stage, and the default of its ``output_limit``
    force_limit: float = math.inf

    def strategy_problem(self, strategy: str) -> str:
        """Why ``strategy`` cannot run on this preset, or an empty string if it is offered."""
        if strategy in self.strategy_gains and strategy != "common":
            return ""
        offered = ", ".join(sorted(k for k in self.strategy_gains if k != "common"))
        reason = self.unsupported.get(strategy, "")
        return (f"strategy={strategy!r} is not offered on preset {self.name!r}"
                + (f" ({reason})" if reason else "") + f"; it offers {offered}")

    def gains(self, strategy: str) -> dict:
        """Default controller fields for ``strategy`` (shared ones merged in)."""
        problem = self.strategy_problem(strategy)
        if problem:
            raise ValueError(problem)
        merged = dict(self.strategy_gains.get("common", {}))
        merged.update(self.strategy_gains[strategy])
        return merged


_IDEAL_ENCODER = EncoderSpec(resolution=1.0e-9)

#: force limits (N) with the anti-windup strategy that goes with them; see each preset's sources.
#: Conditional integration holds the integral term while the command is saturated, so a long
#: saturated move neither winds it up nor (as clamping would against a large P term) down.
_ANTIWINDUP = "conditional_integration"
_SINGLE_MASS_FORCE_LIMIT, _FLEXIBLE_FORCE_LIMIT = 10.0, 100.0
_SINGLE_MASS_FORCE = {"output_limit": _SINGLE_MASS_FORCE_LIMIT, "antiwindup": _ANTIWINDUP}
_FLEXIBLE_FORCE = {"output_limit": _FLEXIBLE_FORCE_LIMIT, "antiwindup": _ANTIWINDUP}

# nano_stage actuator estimate (Sec. 2.2.1 gives the relations, not the limit): the motor's torque
# T = I K_T reaches the motor side as the force u = T / i, with i = pitch / (2 pi) (Table A.1).
_NANO_MOTOR_TORQUE_LIMIT = 0.015  # N m: I_max K_T of the Maxon RE25 and its amplifier (assumed)
NANO_SPINDLE_PITCH_M = 5.0e-4     # carriage travel per spindle turn (Table A.1, App. D.1)
_NANO_FORCE_LIMIT = _NANO_MOTOR_TORQUE_LIMIT * 2.0 * math.pi / NANO_SPINDLE_PITCH_M

#: why the IC-aware PID (Sec. 5.2) is offered on the flexible benchmark alone
_IC_PID_ONLY_BENCHMARK = ("its switching surface comes from a basin sweep of the high gain, which has been "
                          "run for flexible_benchmark only (stage-sweep --basin)")

#: why the presliding feedforward (Sec. 5.2) is offered only where the contact has a presliding model
_PRESLIDING_RESET_ONLY_MAXWELL_SLIP = ("its feedforward is the force of an identified Maxwell-slip presliding "
                                       "model (stage-identify presliding); this stage's contact has none")

#: the strategies a single mass cannot run, and why
_SINGLE_MASS_UNSUPPORTED = {
    "switched": "the switch of (4.20) reads the internal force between two masses (4.19); "
                "this stage has one",
    "damped_reset": "(4.21) damps the motor side of a two-mass stage; this stage has one mass",
    "ic_pid": _IC_PID_ONLY_BENCHMARK,
    "presliding_reset": _PRESLIDING_RESET_ONLY_MAXWELL_SLIP,
}

_SINGLE_MASS_GAINS = {
    # Sec. 3.4.1: kp = 18 N/m, ki = 40 N/(m s), kd = 2.5 N s/m, alpha = 1, eta1 = 1e-8.
    # eta2 = 1 N of the thesis equals F_s = 1 N, so |phi| >= eta2 never holds in
    # stick (|phi| <= F_s); 0.1 N is used instead.
    "common": {"kp": 18.0, "ki": 40.0, "kd": 2.5, "alpha": 1.0, "eta1": 1.0e-8, "eta2": 0.1,
               "friction_level": 1.0, "plant_mass": 1.0, **_SINGLE_MASS_FORCE},
    "pd": {"kd": 0.1},          # Fig. 3.3: kp = 18, kd = 0.1
    "pid": {},
    "reset_pid": {},
}

_FLEXIBLE = {
    # Table 4.2: Td = 0.02 s, Ti = 1/15 s; Kc per figure.
    "common": {"td": 0.02, "ti": 1.0 / 15.0, "eta1": 1.0e-4, "eta2": 0.02,
               "friction_level": 0.5, "internal_force_source": "model", "motor_mass": 1.0, "coupling_stiffness": 1000.0,
               "coupling_damping": 10.0, "plant_mass": 1.1, **_FLEXIBLE_FORCE},
    "pd": {"kc": 4000.0},                     # Fig. 4.4, third plot: sticks with an error
    "pid": {"kc": 2500.0},                    # below the PID fold at Kc = 2730 (Sec. 4.4)
    "reset_pid": {"kc": 2500.0, "alpha": 0.0},   # Fig. 4.13
    "damped_reset": {"kc": 2500.0, "alpha": 0.8, "td_motor": 0.015},  # Fig. 4.15; Td1 from the sweep
    "switched": {"kc": 2500.0, "kc_pd": 5000.0},  # Sec. 4.6.1, Fig. 4.12
    # Sec. 5.2: Kc = 2500 outside the basin, 3.2 x 2500 = 8000 inside; basin_error from
    # stage-sweep --basin 8000 --target 0.01 (docs/design_tools.md)
    "ic_pid": {"kc": 2500.0, "basin_gain": 3.2, "basin_error": 3.1622776601683795e-05},
}

# nano_stage friction estimates (see its ``sources``): N, N, s/m, N/m
_NANO_FS, _NANO_FC, _NANO_DELTA, _NANO_KA = 10.0, 9.7, 1.0e6, 1.0e9
#: the switched strategy on both nano presets (see the ``switched`` entry of nano_stage's sources):
#: PD gains (N/m, N s/m), plateau tolerance (N) and plateau time (s) of (4.20b)
_NANO_SWITCHED = {"pd_kp": 2.5e7, "pd_kd": 2.0e3, "switch_force_tolerance": 0.05, "switch_hold_time": 0.02}

PRESETS: dict[str, Preset] = {
    "single_mass": Preset(
        name="single_mass",
        description="1-DOF mass with Coulomb and viscous friction (Sec. 3.4.1)",
        plant=PlantModel(masses=(1.0,), friction=(FrictionLaw(static_pos=1.0, viscous=0.5),),
                         name="single_mass"),
        motor_encoder=_IDEAL_ENCODER, load_encoder=_IDEAL_ENCODER,
        sample_time=1.0e-3, substeps=10, reference="step", target=0.2, duration=60.0,
        band=1.0e-4, dwell=1.0, strategy_gains=_SINGLE_MASS_GAINS, default_strategy="pid",
        unsupported=_SINGLE_MASS_UNSUPPORTED, force_limit=_SINGLE_MASS_FORCE_LIMIT,
        sources={"masses": "m = 1 kg, Sec. 3.4.1", "friction": "F_s = 1 N, F_v = 0.5 N s/m, Sec. 3.4.1",
                 "target": "r = 0.2 m, Figs 3.3-3.5", "gains": "Sec. 3.4.1",
                 "band": "0.1 mm: not given in the thesis; chosen for this scale",
                 "force_limit": "10 N with conditional integration: not in the thesis (which has no "
                                 "saturation); chosen well above the 3.6 N the 0.2 m step needs",
                 "sample_time": "1 kHz with 10 integration steps: a choice, the thesis simulates in continuous time"},
    ),
    "single_mass_stribeck": Preset(
        name="single_mass_stribeck",
        description="1-DOF mass with a velocity-weakening Stribeck effect (Sec. 3.3, Fig. 3.4)",
        plant=PlantModel(
            masses=(1.0,),
            friction=(FrictionLaw(static_pos=1.0, coulomb_pos=0.5, viscous=0.5, stribeck_shape=20.0),),
            name="single_mass_stribeck"),
        motor_encoder=_IDEAL_ENCODER, load_encoder=_IDEAL_ENCODER,
        sample_time=1.0e-3, substeps=10, reference="step", target=0.2, duration=60.0,
        band=1.0e-4, dwell=1.0, strategy_gains=_SINGLE_MASS_GAINS, default_strategy="pid",
        unsupported=_SINGLE_MASS_UNSUPPORTED, force_limit=_SINGLE_MASS_FORCE_LIMIT,
        sources={"friction": "F_s = 1 N with F_c = 0.5 N and delta = 20 s/m: the thesis gives no "
                             "numbers; chosen so that PID (kp = 18, kd = 2.5, ki = 40) hunts as in Fig. 3.4",
                 "gains": "Figs 3.3-3.4",
                 "force_limit": "10 N with conditional integration, as single_mass"},
    ),
    "flexible_benchmark": Preset(
        name="flexible_benchmark",
        description="2-mass stage with Coulomb friction on the load only (Sec. 4.3, Tables 4.1/4.2)",
        plant=PlantModel(masses=(1.0, 0.1), stiffness=1000.0, damping=10.0,
                         friction=(None, FrictionLaw(static_pos=0.5)), name="flexible_benchmark"),
        motor_encoder=_IDEAL_ENCODER, load_encoder=_IDEAL_ENCODER,
        sample_time=1.0e-4, substeps=2, reference="step", target=5.0e-4, duration=20.0,
        band=1.0e-6, dwell=0.5, strategy_gains=_FLEXIBLE, default_strategy="pid",
        force_limit=_FLEXIBLE_FORCE_LIMIT, unsupported={"presliding_reset": _PRESLIDING_RESET_ONLY_MAXWELL_SLIP},
        sources={"plant": "Table 4.1: m1 = 1 kg, m2 = 0.1 kg, k = 1000 N/m, d = 10 N s/m, F_s = 0.5 N",
                 "gains": "Table 4.2: Td = 0.02 s, Ti = 1/15 s; Kc from Figs 4.4, 4.12-4.15",
                 "target": "5e-4 m, Fig. 4.4",
                 "force_limit": "100 N with conditional integration: Ch. 4 has no saturation; chosen "
                                 "far above the 2.8 N peak of every strategy's default move (and the "
                                 "5 N a 5e-4 m error gives at the largest swept Kc = 1e4 N/m), so the "
                                 "Ch. 4 results do not change",
                 "td_motor": "Td1 = 0.015 s: Fig. 4.15 gives no value; the choice of the Td1 sweep over "
                             "four step sizes (docs/nano_experiments.md section 6: safe up to alpha = 1, "
                             "settling falls with alpha; the earlier guess was 0.02 s)",
                 "eta1, eta2": "not given for Ch. 4; eta1 = ki * 1e-6/... chosen small, eta2 = 0.02 N < F_s",
                 "encoders": "ideal 1 nm on both masses: the thesis simulates exact states",
                 "sample_time": "10 kHz: the thesis simulates in continuous time; at 1 kHz the sampling "
                                "delay already destabilises the friction-free PD loop at Kc = 8000, "
                                "which the thesis finds stable up to Kc = 10084",
                 "ic_pid": "not in the thesis (a recommendation of Sec. 5.2): Kc = 2500 (below the PID "
                           "fold at 2730) outside the basin, 8000 inside (basin_gain 3.2); basin_error "
                           "3.16e-5 m is the basin sweep's radius at Kc = 8000 (stage-sweep --basin "
                           "8000 --target 0.01: every start from rest at +-1e-6 .. 3.16e-5 m settles, "
                           "5.6e-5 m does not); docs/design_tools.md has what it does",
                 "internal_force_source": "model (k, d known): the motor-acceleration estimate from a "
                                          "1 nm encoder at 10 kHz is too coarse (0.1 N per count) "
                                          "to find the peak of F_int"},
    ),
    "nano_stage": Preset(
        name="nano_stage",
        description="Nano-positioning stage of Ch. 2 (Table 2.3), 1 um move into a 10 nm band",
        plant=PlantModel(
            masses=(171.0, 1.6), stiffness=1.7e6, damping=550.0, ground_damping=(20000.0, 10.0),
            friction=(FrictionLaw(static_pos=_NANO_FS, coulomb_pos=_NANO_FC,
                                  stribeck_shape=_NANO_DELTA, asperity_stiffness=_NANO_KA),
                      None),
            name="nano_stage"),
        motor_encoder=EncoderSpec(resolution=1.0e-7, seed=1),
        load_encoder=EncoderSpec(resolution=1.0e-9, seed=2),
        sample_time=1.0e-3, substeps=10, reference="step", target=1.0e-6, duration=120.0,
        band=1.0e-8, dwell=0.5,
        strategy_gains={
            # Sec. 3.5.1: kp = 1e7 N/m, kd = 2e3 N s/m, ki = 1e8 N/(m s), eta1 = ki * 1e-8 = 1 N/s,
            # eta2 = 1 N (below the friction level F_s = 10 N, so resets can fire)
            "common": {"kp": 1.0e7, "ki": 1.0e8, "kd": 2.0e3, "eta1": 1.0, "eta2": 1.0,
                       "alpha": 1.0, "friction_level": _NANO_FS, "plant_mass": 172.6,
                       "motor_mass": 171.0, "coupling_stiffness": 1.7e6, "coupling_damping": 550.0,
                       "output_limit": _NANO_FORCE_LIMIT, "antiwindup": _ANTIWINDUP},
            "pd": {},
            "pid": {},
            "reset_pid": {},
            "damped_reset": {"kd_motor": 2.0e3},
            "switched": _NANO_SWITCHED,
        },
        default_strategy="reset_pid", force_limit=_NANO_FORCE_LIMIT,
        unsupported={"ic_pid": _IC_PID_ONLY_BENCHMARK, "presliding_reset": _PRESLIDING_RESET_ONLY_MAXWELL_SLIP},
        motion_limits={"velocity": 1.0e-3, "acceleration": 1.0e-2, "jerk": 1.0, "snap": 100.0},
        travel=(-0.02, 0.02),
        sources={"plant": "Table 2.3: m1 = 171 kg, m2 = 1.6 kg, k = 1.7e6 N/m, d = 550 N s/m, "
                          "d_f1 = 20000 N s/m (back-EMF and viscous friction), d_f2 = 10 N s/m",
                 "friction": "estimate; the thesis gives no friction numbers in the text, only the "
                             "combined characteristic Psi_1 + Psi_2 of Fig. 2.12 (static part, viscous "
                             "part, slight Stribeck effect) and the asperity stiffness of Sec. 3.5.3. "
                             "One contact on the motor/spindle side (duplex bearing and spindle-nut, "
                             "Sec. 2.1; the viscous part is already d_f1, d_f2 of Table 2.3): "
                             "F_s = 10 N static; F_c = 9.7 N, a slight Stribeck drop of 0.3 N "
                             "(= kp x 30 nm, so a breakaway near the target jumps tens of nm past it "
                             "and PID hunts, Secs 3.3 and 3.5.4) with delta = 1e6 s/m (Stribeck "
                             "velocity 1 um/s: the micro-slips of the final settling see the drop); "
                             "micro-slip with asperity stiffness k_a = 1e9 N/m (Sec. 3.5.3 measures "
                             "8e8-7e9 N/m), so a reset of the force by (1 + alpha) |phi| moves the "
                             "stuck stage elastically by (1 + alpha) |phi| / k_a (~10-20 nm) towards "
                             "the target (Fig. 3.10) while under PID the same elastic creep takes "
                             "(k_a + kp) / ki = 10 s per e-fold. With these values PID misses the "
                             "10 nm band within 120 s (limit cycle of ~30 nm) and reset PID settles "
                             "faster as alpha rises: measured over 120 s, alpha = 1 settles in 1.3 s "
                             "(2 resets), alpha = 0.8 in 11.2 s, while alpha = 0 and 0.3 hunt like PID "
                             "(the elastic jump on reset is too small to land in the band). Carriage-side Stribeck friction was tried and "
                             "rejected: the light carriage on the 1.7e6 N/m spindle jumps by "
                             "2 (F_s - F_c) / k, hundreds of nm for any drop the controller would feel. "
                             "Rigid Coulomb friction alone (the previous 8 N estimate) lets PID creep "
                             "in from below without overshoot (ki/kp = 10/s against a 240 rad/s loop) "
                             "and settle in 0.3 s with no reset.",
                 "encoders": "motor 100 nm, carriage 1 nm (Sec. 2.1)",
                 "force_limit": "estimate, 188.5 N with conditional integration. Sec. 2.2.1 relates "
                                 "the amplifier command to the force, V_com = (u + d_s) i / (g_m K_T), "
                                 "u = I K_T / i, and Table A.1 gives the spindle pitch, 0.5 mm, so "
                                 "i = 7.96e-5 m/rad; the thesis gives no current limit or torque "
                                 "constant. Assumed: the Maxon RE25 of Sec. 2.1 with its amplifier "
                                 "limited to a motor torque I_max K_T = 15 mN m (for example 0.6 A at "
                                 "a torque constant of about 25 mN m/A, below the motor's continuous "
                                 "rating), so u_max = 0.015 N m / 7.96e-5 m = 188.5 N. Check: the "
                                 "motor-side mass m1 = 171 kg of Table 2.3 is a rotor inertia of "
                                 "m1 i^2 = 1.08e-6 kg m^2, the motor inertia of Table A.1 "
                                 "(1.05e-6 kg m^2). The 1 um move peaks at about 10 N without "
                                 "friction; with d_f1 = 20000 N s/m the saturated stage moves at most "
                                 "188.5 / 20000 = 9.4 mm/s",
                 "gains": "Sec. 3.5.1",
                 "switched": "not in the thesis, which switches only on the benchmark of Sec. 4.6 "
                             "(friction on the carriage, a ringing motor, so |F_int| peaks in stick). "
                             "Here the friction is on the heavily damped motor side "
                             "(m1 / d_f1 = 8.6 ms): once the motor sticks under PD, the command and "
                             "F_int = u - m1 x1'' stand still with no peak, so (4.20b) is met by a "
                             "plateau: |F_int| and the command within 0.05 N (two carriage counts at "
                             "pd_kp, 1 nm x 2.5e7 N/m = 0.025 N, far below the 17 N one motor count "
                             "makes of m1 x1'' at 100 nm and 1 kHz) for 0.02 s (3.4 decay times "
                             "2 m2 / d = 5.8 ms of the carriage ringing on its spindle, after the "
                             "1 ms stick test). pd_kp = 2.5e7 N/m: a 1 um step gives 25 N, 2.5 F_s, so "
                             "PD breaks the motor loose (at the Sec. 3.5.1 kp = 1e7 it gives exactly "
                             "F_s and sticks at -915 nm); PD settles at 2e7 and 2.5e7, limit-cycles "
                             "at 5e7 (measured, stage-simulate --strategy pd); among 2e7-3e7 x "
                             "1e3-8e3 N s/m, 2.5e7 with the PID's kd = 2e3 settled the most of a "
                             "1 um step on both presets, 0.5-10 um steps and 1-10 mm fourth-order "
                             "moves (1-10 mm in 0.32-0.35 s after the reference ends, PID "
                             "0.57-0.61 s). On nano_stage_fig38 the 57.5 N level needs 5.75e7 N/m "
                             "for a 1 um step, above the PD limit: PD does not move the stage, the "
                             "plateau holds from the start and PID takes over after 0.02 s, with "
                             "the integral term holding the PD force (bumpless)",
                 "reference": "step: the thesis moves at 1 mm/s (Sec. 3.5), which covers the 1 um of "
                              "Fig. 3.9 in 1 ms, one sample at 1 kHz, so the move is a step at this "
                              "sample time; motion_limits stay for longer moves with "
                              "reference='fourth_order'",
                 "sample_time": "1 kHz (the ROS lockstep target) with 10 integration steps",
                 "travel": "4 cm workspace (App. D.2), centred on the start, so that the stage can move both ways"},
    ),
}


# nano_stage_fig38 friction (see its ``sources``): N, N, relative drop, relative roughness, m, m
_FIG38_FS_POS, _FIG38_FS_NEG, _FIG38_DROP = 57.5, 65.55, 0.005
_FIG38_ROUGHNESS, _FIG38_WAVELENGTHS = 0.005, (5.0e-9, 1.0e-7)
_FIG38_LAW = FrictionLaw(static_pos=_FIG38_FS_POS, static_neg=_FIG38_FS_NEG,
                         coulomb_pos=_FIG38_FS_POS * (1.0 - _FIG38_DROP), stribeck_shape=_NANO_DELTA,
                         roughness_amplitude=_FIG38_ROUGHNESS, roughness_wavelength_min=_FIG38_WAVELENGTHS[0],
                         roughness_wavelength_max=_FIG38_WAVELENGTHS[1])
_NANO = PRESETS["nano_stage"]
PRESETS["nano_stage_fig38"] = replace(
    _NANO, name="nano_stage_fig38",
    description="nano_stage with a rigid, rough, direction-dependent contact that ranks PID and reset PID "
                "as Fig. 3.8 over the start set of Sec. 3.5.4",
    plant=replace(_NANO.plant, friction=(_FIG38_LAW, None), name="nano_stage_fig38"),
    strategy_gains={**_NANO.strategy_gains,
                    "common": {**_NANO.strategy_gains["common"], "friction_level": _FIG38_FS_POS}},
    sources={**_NANO.sources,
             "friction": "fitted to Fig. 3.8 with scripts/calibrate_nano.py (docs/nano_experiments.md "
                         "section 3); the thesis gives no friction numbers in the text. One rigid contact "
                         "on the motor/spindle side (the spindle-nut dominates, Sec. 2.1): static level "
                         "57.5 N towards +x and 65.55 N towards -x (14 % direction asymmetry: Fig. 2.12 "
                         "measures both directions, Sec. 3.5.1 names asymmetry as the reason for alpha < 1, "
                         "and the backlash spring of Sec. 2.1 biases the carriage one way), a slight Stribeck "
                         "drop of 0.5 % (Fig. 2.12) with delta = 1e6 s/m as nano_stage, and a seeded "
                         "roughness of the level of 0.5 % over wavelengths of 5-100 nm, whole harmonics of "
                         "the 0.5 mm spindle turn (App. D: spindle orientation, machining marks and dirt "
                         "particles at the nut). Rigid: a single asperity spring of 8e8-7e9 N/m (Sec. 3.5.3) "
                         "would move the stuck carriage by (1 + alpha) |phi| / k_a = 8-140 nm at each reset "
                         "at this level, in exact proportion to the reset, where Fig. 3.10 shows jumps that "
                         "depend on position. Over the 15 default starts (1 um +- 4 %, spindle orientation "
                         "over 2 pi / 100) and over 45 starts: PID not settled in 120 s, alpha 0 > 0.3 > "
                         "0.8 > 1, alpha = 1 in 5-6 s, alpha = 0 more than 4 times slower, times close to "
                         "linear in alpha. The 57.5 N level is far below the 188.5 N force limit"})


# nano_stage_presliding_reference: the contact of nano_stage_fig38 split into Maxwell-slip elements (see its
# sources), typed in from the literature: the stand-in for a real stage that nano_stage_presliding is identified on
_PRESLIDING_ELEMENTS = 6
_PRESLIDING_STIFFNESS = 7.0e9      # N/m, the upper end of the 8e8-7e9 N/m of Sec. 3.5.3
_PRESLIDING_DAMPING_RATIO = 0.5    # of the motor-side mass on that stiffness (Canudas de Wit et al. 1995)
_PRESLIDING_SCATTER = 0.5
#: the presliding model of presliding_reset: stage-identify presliding of this preset's breakaway bags
#: (test/test_presliding_identification.py: --run --config nano_stage_presliding_reference --ramp-rate 50
#: --ramp-distance 3e-7); the damping ratio the same command fits to the resets of the shipped fit
#: (stage_sim/nano_stage_presliding.json, docs/nano_experiments.md section 7)
_PRESLIDING_IDENTIFIED = {"presliding_stiffness": 7.219e9, "presliding_elements": 7,
                          "presliding_level_pos": 57.15, "presliding_level_neg": 65.35,
                          "presliding_damping_ratio": 0.44}
_PRESLIDING_LAW = replace(
    _FIG38_LAW, asperity_stiffness=_PRESLIDING_STIFFNESS,
    asperity_damping=2.0 * _PRESLIDING_DAMPING_RATIO * math.sqrt(_PRESLIDING_STIFFNESS * _NANO.plant.masses[0]),
    presliding_elements=_PRESLIDING_ELEMENTS, presliding_scatter=_PRESLIDING_SCATTER)
_FIG38 = PRESETS["nano_stage_fig38"]
PRESETS["nano_stage_presliding_reference"] = replace(
    _FIG38, name="nano_stage_presliding_reference",
    description="the reference plant that nano_stage_presliding is identified on: nano_stage_fig38 with a "
                "Maxwell-slip presliding contact (Fig. 2.11) typed in from the literature",
    plant=replace(_FIG38.plant, friction=(_PRESLIDING_LAW, None), name="nano_stage_presliding_reference"),
    strategy_gains={**_FIG38.strategy_gains, "presliding_reset": _PRESLIDING_IDENTIFIED},
    unsupported={"ic_pid": _IC_PID_ONLY_BENCHMARK},
    sources={**_FIG38.sources,
             "presliding_reset": "the reset PID of Sec. 3.5.1 (alpha = 1 bounds the reset) with the presliding "
                                 "feedforward of Sec. 5.2; its "
                                 "model is not typed in from the plant: it is the fit of stage-identify presliding "
                                 "to two breakaway ramps of nano_stage_presliding_reference recorded through the "
                                 "nodes (7 elements of 7.219e9 N/m in all, levels 57.15 / 65.35 N; that plant has "
                                 "6, 7e9 N/m, 57.5 / 65.55 N and element shares that scatter with position, which "
                                 "the model does not)",
             "friction": "the levels, Stribeck drop and roughness of nano_stage_fig38 (fitted to Fig. 3.8), the "
                         "contact made of 6 Maxwell-slip elements (Fig. 2.11: springs in stick that snap in slip; "
                         "Al-Bender, Lampaert and Swevers, 'The generalized Maxwell-slip model', IEEE TAC 50(11), "
                         "2005) with break displacements spread uniformly (the "
                         "Iwan distribution: a parabolic virgin curve, Masing's rule on reversal). Total initial "
                         "stiffness 7e9 N/m, the largest of the 8e8-7e9 N/m Sec. 3.5.3 measures by dividing the "
                         "change of force by the jump: a small change of force sees every element; larger ones "
                         "break the weak elements, so the secant stiffness of a reversal by (1 + alpha) |phi| "
                         "falls to about 4e9 N/m at alpha = 1 (all elements at their break point: a jump of "
                         "2 x 14 nm at 57.5 N). Damping 1.09e6 N s/m, a damping ratio of 0.5 for the 171 kg "
                         "motor side on that stiffness, the ratio of the LuGre parameters of Canudas de Wit, "
                         "Olsson, Astrom and Lischinsky (IEEE TAC 40(3), 1995: sigma_1 = sqrt(sigma_0 m)). "
                         "Scatter 0.5: each element's share of the level varies by up to 50 % with the junction's "
                         "position (its own seeded profile over the 5-100 nm band of the roughness), so the jump "
                         "of a given reset depends on where the stage sticks (Fig. 3.10) while the macroscopic "
                         "level keeps the 0.5 % roughness that Fig. 2.12's small spread allows. "
                         "docs/nano_experiments.md section 7 has what it reproduces and what it does not"})


#: nano_stage_presliding, the nano preset with a presliding contact: the file stage-identify presliding
#: wrote from experiments on nano_stage_presliding_reference through the nodes (docs/nano_experiments.md
#: section 7 has the command; test/test_presliding_identification.py fits again and compares)
PRESLIDING_FIT_FILE = Path(__file__).with_name("nano_stage_presliding.json")


def get_preset(name: str) -> Preset:
    """The preset called ``name`` (``ValueError`` listing the names otherwise)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"preset={name!r}: allowed values are {', '.join(PRESETS)}") from None


def at_rate(preset: Preset, rate: float) -> Preset:
    """``preset`` sampled at ``rate`` (Hz) with the same integration step: every other number kept.

    The plant takes ``substeps = preset.substeps * preset.sample_time * rate`` Moreau steps per
    sample, which must come out a whole number >= 1 (10 kHz on a 1 kHz preset of 10 steps: 1).
    The controller's gains are in SI units and its sample-dependent terms (the derivative
    filter, the stick test) are computed from the sample time, so they carry over.
    """
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0.0):
        raise ValueError(f"rate={rate!r}: must be a finite number > 0 (Hz)")
    step = preset.sample_time / preset.substeps
    substeps = 1.0 / (rate * step)
    if substeps < 1.0 - 1e-9 or abs(substeps - round(substeps)) > 1e-9 * substeps:
        allowed = 1.0 / step
        raise ValueError(f"rate={rate:g}: preset {preset.name!r} integrates in steps of {step:g} s, "
                         f"so the rate must be {allowed:g} Hz divided by a whole number")
    if round(substeps) == preset.substeps:
        return preset
    sample_time = 1.0 / rate
    return replace(preset, name=f"{preset.name}@{rate:g}Hz", sample_time=sample_time,
                   substeps=int(round(substeps)),
                   sources={**preset.sources, "sample_time": f"{rate:g} Hz, derived from "
                            f"{preset.name} (stage_sim.presets.at_rate): the same integration step "
                            f"{step:g} s, {int(round(substeps))} per sample"})


#: plant fields a preset file may set (SI units), and the friction fields of one contact
PRESET_FILE_PLANT_KEYS = ("masses", "stiffness", "damping", "ground_damping")
PRESET_FILE_FRICTION_KEYS = ("static_pos", "static_neg", "coulomb_pos", "coulomb_neg", "viscous",
                             "stribeck_shape", "asperity_stiffness", "asperity_damping",
                             "ripple_amplitude", "ripple_period", "ripple_phase",
                             "roughness_amplitude", "roughness_wavelength_min", "roughness_wavelength_max",
                             "roughness_harmonics", "roughness_seed", "presliding_elements",
                             "presliding_scatter", "creep_onset", "creep_viscosity")
#: friction fields of a preset file that may be null (rigid contact) or must be whole numbers
_NULLABLE_FRICTION_KEYS = ("static_neg", "coulomb_pos", "coulomb_neg", "asperity_stiffness")
_INTEGER_FRICTION_KEYS = ("roughness_harmonics", "roughness_seed", "presliding_elements")
#: controller model fields that follow a preset file's 2-mass plant when the base preset has them
_MODEL_GAIN_KEYS = ("motor_mass", "coupling_stiffness", "coupling_damping", "plant_mass")


def _friction_from_file(fields: dict) -> FrictionLaw:
    """The friction law of a preset file's ``friction`` object (``ValueError`` naming the field and its range)."""
    for key, value in fields.items():
        if value is None and key in _NULLABLE_FRICTION_KEYS:
            continue
        if key in _INTEGER_FRICTION_KEYS:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
                raise ValueError(f"preset file friction: {key}={value!r}: must be a whole number")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"preset file friction: {key}={value!r}: must be a number (SI units)"
                             + (" or null" if key in _NULLABLE_FRICTION_KEYS else ""))
    if "static_pos" not in fields:
        raise ValueError("preset file friction: static_pos (N) is required")
    values = {k: (int(v) if k in _INTEGER_FRICTION_KEYS else v if v is None else float(v))
              for k, v in fields.items()}
    try:
        return FrictionLaw(**values)
    except ValueError as error:
        raise ValueError(f"preset file friction: {error}") from None


def load_preset_file(path) -> Preset:
    """A preset from a JSON file: a ``base`` preset with measured plant (and friction) values.

    The file (as written by ``stage-identify fit``) holds ``base`` (a preset
    name), optionally ``name``, ``plant`` (``masses`` in kg, ``stiffness`` N/m,
    ``damping`` and ``ground_damping`` N s/m), ``friction`` (one contact's
    :class:`~stage_sim.friction.FrictionLaw` fields, the ripple and roughness
    of App. D included, replacing the base's first contact, ``contact`` its
    mass index) and ``sources``.  The model
    fields of the base's controller defaults (motor mass, coupling stiffness
    and damping, total mass) follow the new plant, and so do the presliding
    model of ``presliding_reset`` and the ``friction_level`` of the switched
    strategy when the file's contact is Maxwell-slip (as ``stage-identify
    presliding`` writes it).  ``ValueError`` names the
    first bad field; nothing is registered globally.
    """
    import json

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"preset file {str(path)!r}: {error}") from None
    if not isinstance(data, dict) or "base" not in data:
        raise ValueError(f"preset file {str(path)!r}: needs a JSON object with 'base' "
                         f"(one of {', '.join(PRESETS)})")
    base = get_preset(str(data["base"]))
    unknown = set(data) - {"base", "name", "description", "plant", "friction", "contact", "sources"}
    if unknown:
        raise ValueError(f"preset file: unknown key(s) {', '.join(sorted(unknown))}")
    plant_fields = dict(data.get("plant", {}))
    bad = set(plant_fields) - set(PRESET_FILE_PLANT_KEYS)
    if bad:
        raise ValueError(f"preset file plant: unknown field(s) {', '.join(sorted(bad))}; "
                         f"allowed: {', '.join(PRESET_FILE_PLANT_KEYS)}")
    for key in ("masses", "ground_damping"):
        if key in plant_fields:
            plant_fields[key] = tuple(float(v) for v in plant_fields[key])
    friction = list(base.plant.friction)
    if "friction" in data:
        if not isinstance(data["friction"], dict):
            raise ValueError("preset file friction: needs an object of FrictionLaw fields")
        law_fields = dict(data["friction"])
        bad = set(law_fields) - set(PRESET_FILE_FRICTION_KEYS)
        if bad:
            raise ValueError(f"preset file friction: unknown field(s) {', '.join(sorted(bad))}; "
                             f"allowed: {', '.join(PRESET_FILE_FRICTION_KEYS)}")
        contact = int(data.get("contact", next((j for j, law in enumerate(friction) if law), 0)))
        dof = len(plant_fields.get("masses", base.plant.masses))
        if not 0 <= contact < dof:
            raise ValueError(f"preset file contact={contact!r}: allowed range is [0, {dof - 1}]")
        friction = (friction + [None] * dof)[:dof]
        friction[contact] = _friction_from_file(law_fields)
    try:
        plant = replace(base.plant, friction=tuple(friction), **plant_fields,
                        name=str(data.get("name", base.plant.name)))
    except (TypeError, ValueError) as error:
        raise ValueError(f"preset file plant: {error}") from None
    gains = {strategy: dict(values) for strategy, values in base.strategy_gains.items()}
    common = gains.setdefault("common", {})
    if plant.dof == 2:
        model = {"motor_mass": plant.masses[0], "coupling_stiffness": plant.stiffness,
                 "coupling_damping": plant.damping, "plant_mass": sum(plant.masses)}
        common.update({key: model[key] for key in _MODEL_GAIN_KEYS if key in common})
    sources = dict(base.sources)
    fitted_index, fitted = next(((j, law) for j, law in enumerate(plant.friction)
                            if law is not None and law.is_presliding), (None, None))
    if fitted is not None and "presliding_reset" in gains:
        # the presliding feedforward's model follows the file's (identified) contact
        gains["presliding_reset"].update(
            presliding_stiffness=fitted.asperity_stiffness, presliding_elements=fitted.presliding_elements,
            presliding_level_pos=fitted.static_pos, presliding_level_neg=fitted.static_neg,
            presliding_damping_ratio=fitted.asperity_damping / (2.0 * math.sqrt(fitted.asperity_stiffness
                                                                               * plant.masses[fitted_index])))
        sources["presliding_reset"] = (
            "the reset PID of Sec. 3.5.1 (alpha = 1 bounds the reset) with the presliding feedforward of "
            f"Sec. 5.2; its model is this preset's own contact ({fitted.presliding_elements} elements of "
            f"{fitted.asperity_stiffness:.4g} N/m in all, levels {fitted.static_pos:.4g} / {fitted.static_neg:.4g} N, "
            f"damping ratio {gains['presliding_reset']['presliding_damping_ratio']:.3g}) without the scatter of its "
            "shares")
    if fitted is not None and "friction_level" in common:
        common["friction_level"] = fitted.static_pos   # the switched strategy's level: the identified one
    sources.update({str(k): str(v) for k, v in dict(data.get("sources", {})).items()})
    return replace(base, name=str(data.get("name", base.name)),
                   description=str(data.get("description", base.description)),
                   plant=plant, strategy_gains=gains, sources=sources)


PRESETS["nano_stage_presliding"] = load_preset_file(PRESLIDING_FIT_FILE)

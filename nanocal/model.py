"""The stage model: one object shared by simulator, controller, identification, tuning, diagnosis.

A StageModel holds
- ``linear``: the second-order model of eq. 3.2/3.3 (m, c, k) and the actuator chain (kf, kd);
- ``flexure``: CBPM and XYZ-stage geometry and material (Appendix A), used by the force law;
- ``force_law``: the correction factors errorL/errorN of eq. 5.3 for each direction;
- ``spring``: which elastic force the *plant* has: ``"law"`` (eq. 5.3 per direction) or
  ``"linear"`` (k*x). The controller's feedforward always evaluates ``force_law``;
- ``rig``: the instruments that stand between the controller and the stage (DAC, amplifier,
  encoder, sampling);
- ``effects``: extra physics from the CONTRACT vocabulary (see nanocal.effects).

Stored as a human-editable TOML file; ``save`` then ``load`` gives back an equal object.
All values are SI.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from nanocal.effects import validate_effect
from nanocal.errors import InputError, clipped

__all__ = ["FORMAT_VERSION", "SPRINGS", "Linear", "Flexure", "LawSide", "ForceLaw", "THEORETICAL_LAW", "Rig",
           "Controller", "CONTROLLER_CHOICES", "Effect", "ProvenanceStep", "StageModel", "MAGNITUDE_RANGE",
           "MAX_RAD_PER_SAMPLE", "from_dict", "without_provenance_times", "validate", "loads", "load",
           "default_model", "load_or_default", "records_first"]

FORMAT_VERSION = 1
SPRINGS = ("law", "linear")


@dataclass(frozen=True)
class Linear:
    """The second-order model of eq. 3.2/3.3 and the actuator chain: mass m [kg], damping c
    [N s/m], stiffness k [N/m], the voice coil's force constant kf [N/A] and the amplifier's
    gain kd [A/V] (force per volt at the amplifier input kf kd [N/V])."""

    mass_kg: float
    damping_Ns_per_m: float
    stiffness_N_per_m: float
    force_constant_N_per_A: float
    amplifier_gain_A_per_V: float

    @property
    def gain_N_per_V(self) -> float:
        """kf * kd: force per volt at the amplifier input (eq. 2.2)."""
        return self.force_constant_N_per_A * self.amplifier_gain_A_per_V

    @property
    def natural_frequency_rad_s(self) -> float:
        return math.sqrt(self.stiffness_N_per_m / self.mass_kg)  # eq. 3.4

    @property
    def characteristic_rate_rad_s(self) -> float:
        """The stage's own time scale [rad/s]: sqrt(k/m) (eq. 3.4), or c/m without a spring (k = 0)."""
        if self.stiffness_N_per_m > 0:
            return self.natural_frequency_rad_s
        return self.damping_Ns_per_m / self.mass_kg

    @property
    def damping_ratio(self) -> float:
        """c / (2 sqrt(k m)); infinite without a spring (k = 0: a drive on a rail)."""
        if self.stiffness_N_per_m <= 0:
            return math.inf
        return self.damping_Ns_per_m / (2.0 * math.sqrt(self.stiffness_N_per_m * self.mass_kg))


@dataclass(frozen=True)
class Flexure:
    """The flexure's material and geometry (Appendix A): Young's modulus and yield strength [Pa],
    the CBPM sheets and the XYZ stage's beams [m], and the safety factor of the range (sec. 3.2.4)."""

    youngs_modulus_Pa: float
    yield_strength_Pa: float
    cbpm_sheet_width_m: float  # U
    cbpm_sheet_thickness_m: float  # T
    cbpm_sheet_length_m: float  # L
    cbpm_spanning_size_m: float  # W
    cbpm_stage_thickness_m: float  # H
    xyz_beam_width_m: float  # U_XYZ
    xyz_beam_thickness_m: float  # T_XYZ
    xyz_beam_length_m: float  # L_XYZ
    safety_factor: float  # fraction removed from the stress-limited range (0.30 in 3.2.4)

    @property
    def second_moment_m4(self) -> float:
        return self.cbpm_sheet_width_m * self.cbpm_sheet_thickness_m**3 / 12.0  # App. A **

    @property
    def EI_Nm2(self) -> float:
        return self.youngs_modulus_Pa * self.second_moment_m4

    @property
    def d(self) -> float:
        return 12.0 / (self.cbpm_sheet_thickness_m / self.cbpm_sheet_length_m) ** 2  # App. A *

    @property
    def k_cbpm_N_per_m(self) -> float:
        return 48.0 * self.EI_Nm2 / self.cbpm_sheet_length_m**3  # eq. 3.9, linear term

    @property
    def xyz_second_moment_m4(self) -> float:
        return self.xyz_beam_width_m * self.xyz_beam_thickness_m**3 / 12.0

    @property
    def k_xyz_N_per_m(self) -> float:
        # eq. 3.17: 24 beams of 12 E I / l^3
        return 24.0 * 12.0 * self.youngs_modulus_Pa * self.xyz_second_moment_m4 / self.xyz_beam_length_m**3

    @property
    def cubic_denominator_m5(self) -> float:
        """L^5/d, the x-independent part of the denominator of the cubic term (eq. 3.18)."""
        return self.cbpm_sheet_length_m**5 / self.d

    @property
    def cubic_x2_coefficient_m3(self) -> float:
        """L^3/700, the coefficient of x^2 in that denominator."""
        return self.cbpm_sheet_length_m**3 / 700.0


@dataclass(frozen=True)
class LawSide:
    """The correction factors of eq. 5.3 for one direction: errorL [N/m] (added to the linear
    stiffness) and errorN [-] (scale of the cubic term)."""

    errorL_N_per_m: float
    errorN: float


@dataclass(frozen=True)
class ForceLaw:
    """The elastic force law of eq. 5.3: a LawSide for x >= 0 (``positive``) and for x < 0."""

    positive: LawSide
    negative: LawSide

    def side(self, x_m: float) -> LawSide:
        return self.positive if x_m >= 0 else self.negative

    def averaged(self) -> LawSide:
        """The direction average used in eq. 3.21."""
        return LawSide(
            0.5 * (self.positive.errorL_N_per_m + self.negative.errorL_N_per_m),
            0.5 * (self.positive.errorN + self.negative.errorN),
        )


THEORETICAL_LAW = ForceLaw(LawSide(0.0, 2.88), LawSide(0.0, 2.88))  # eq. 3.18


@dataclass(frozen=True)
class Rig:
    """The instruments between the controller and the stage: the sampling rate [Hz], the DAC (bits,
    range ±V), the amplifier's current limit [A] and input noise [V rms], the encoder's resolution
    [m] and the speed [m/s] beyond which it loses counts."""

    sample_rate_Hz: float
    dac_bits: int
    dac_range_V: float  # output spans +-dac_range_V
    amplifier_current_limit_A: float
    amplifier_noise_V_rms: float  # input-referred, white, held over each sample
    encoder_resolution_m: float
    encoder_max_speed_m_per_s: float

    @property
    def sample_time_s(self) -> float:
        return 1.0 / self.sample_rate_Hz

    @property
    def dac_step_V(self) -> float:
        return 2.0 * self.dac_range_V / 2**self.dac_bits


@dataclass(frozen=True)
class Controller:
    """The controller of Fig. 4.5 (see nanocal.sim.controller for the readings of the thesis)."""

    kp: float  # Table 4.2 units (1 unit = pid_unit_V_per_m)
    ki: float  # per second
    kd: float  # seconds
    pid_unit_V_per_m: float  # volts at the amplifier input per metre of error, per table unit
    newton_gain: float  # scale of the Newton block (1 = the model's k and c as gains)
    newton_stiffness: str  # "constant" (k) or "position" (eq. 3.19 at the encoder position)
    feedforward: str  # "none", "linear" (eq. 3.2) or "nonlinear" (eq. 5.3)
    velocity: str  # "derivative" or "observer-low|medium|high" (Table 4.3)
    computation_delay_samples: int  # samples between reading the encoder and the DAC update
    #: the observer's force input (Fig. 4.11's F^/m): "commanded" (the feedforward's, the thesis)
    #: or "applied" (the DAC code sent, times kf kd); optional in a model file
    observer_force: str = "commanded"


CONTROLLER_CHOICES = {
    "newton_stiffness": ("constant", "position"),
    "feedforward": ("none", "linear", "nonlinear"),
    "velocity": ("derivative", "observer-low", "observer-medium", "observer-high"),
    "observer_force": ("commanded", "applied"),
}
#: controller keys a model file may leave out (older files have none), with the value they then take; a
#: saved model leaves them out too when they have that value, so that older nanocal reads it
_CONTROLLER_OPTIONAL = {f.name: f.default for f in dataclasses.fields(Controller) if f.default is not dataclasses.MISSING}


@dataclass(frozen=True)
class Effect:
    """One extra piece of physics of a model, from the CONTRACT's vocabulary (nanocal.effects.CATALOGUE):
    its ``name`` ("cubic_stiffness", "resonance", "time_delay", ...) and ``params`` in SI units
    (e.g. {"frequency_hz": 107.0, "damping_ratio": 0.02, "weight": 0.05}); what ``diagnose`` adds."""

    name: str
    params: dict[str, float]

    def __hash__(self) -> int:  # params is a dict; hash on its items
        return hash((self.name, tuple(sorted(self.params.items()))))

    def __eq__(self, other: object) -> bool:  # a DiagnosedEffect equals the Effect of the same name and params
        if not isinstance(other, Effect):
            return NotImplemented
        return (self.name, self.params) == (other.name, other.params)


@dataclass(frozen=True, eq=False)
class DiagnosedEffect(Effect):
    """An Effect as the diagnosis reports it (``nanocal.diagnose(...).effects``): its ``name`` and ``params``
    (in the form the contract reports, e.g. errorN for a cubic stiffness on the rig), and what the
    diagnosis says of it: the parameters' standard deviations ``uncertainty``, ``fit_percent``
    ({"before", "after"} its addition), the ``signature`` of the evidence that pointed to it and its physical
    ``meaning``. ``to_dict()`` is its entry in the diagnose command's JSON."""

    uncertainty: dict[str, float] = field(default_factory=dict)
    fit_percent: dict[str, float] = field(default_factory=dict)
    signature: str = ""
    meaning: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"effect": self.name, "params": dict(self.params), "uncertainty": dict(self.uncertainty),
                "fit_percent": dict(self.fit_percent), "signature": self.signature, "meaning": self.meaning}


@dataclass(frozen=True)
class ProvenanceStep:
    """One step of a model's history: which nanocal command wrote it, from which inputs, when.

    ``inputs`` are (file name, SHA-256, role) with role "record" or "model"; ``based_on`` is the
    name of the model the command started from.
    """

    command: str
    nanocal_version: str
    created_utc: str
    based_on: str
    inputs: tuple[tuple[str, str, str], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"command": self.command, "nanocal_version": self.nanocal_version, "created_utc": self.created_utc,
                "based_on": self.based_on,
                "inputs": [{"file": f, "sha256": h, "role": r} for f, h, r in self.inputs]}


#: the past participle of each command that writes a model, for the model's name
_MADE_BY = {"identify": "identified", "tune-feedforward": "tuned", "diagnose": "diagnosed",
            "tune-pid": "PID-tuned", "calibrate": "calibrated", "new-model": "made"}


@dataclass(frozen=True)
class StageModel:
    """The model of a stage, shared by the simulator, the controller, identification, tuning and
    diagnosis (module docstring): ``linear`` (m, c, k, kf, kd), ``flexure``, ``force_law``
    (eq. 5.3), ``spring`` ("law" or "linear": the plant's elastic force), ``rig``, ``controller``
    (Fig. 4.5), ``effects`` and ``provenance``. All values SI. Immutable: ``replace``,
    ``with_linear``, ``with_controller``, ``with_effects``, ... return new models; ``save(path)``
    writes the TOML file that nanocal.model.load (``nanocal.load_model``) reads back equal."""

    name: str
    linear: Linear
    flexure: Flexure
    force_law: ForceLaw
    spring: str
    rig: Rig
    controller: Controller
    effects: tuple[Effect, ...] = field(default_factory=tuple)
    #: where the model came from, oldest step first (empty for a hand-written model)
    provenance: tuple[ProvenanceStep, ...] = field(default_factory=tuple)

    # ---- convenience -------------------------------------------------------------------
    def replace(self, **changes: Any) -> "StageModel":
        new = dataclasses.replace(self, **changes)
        validate(new, "model")
        return new

    def with_linear(self, **changes: float) -> "StageModel":
        return self.replace(linear=dataclasses.replace(self.linear, **changes))

    def law_small_signal_stiffness(self) -> float:
        """Mean slope at x = 0 of the force law over the two directions [N/m] (eq. 5.3)."""
        k0 = self.flexure.k_cbpm_N_per_m + self.flexure.k_xyz_N_per_m
        return k0 + 0.5 * (self.force_law.positive.errorL_N_per_m + self.force_law.negative.errorL_N_per_m)

    def with_stiffness(self, stiffness_N_per_m: float) -> "StageModel":
        """The model with a new small-signal stiffness, kept as one idea of the plant.

        linear.stiffness_N_per_m is set; when the plant's spring is the law (spring = "law"), errorL
        of both directions moves by the same amount so that the law's mean slope at x = 0 is the
        new stiffness too (the asymmetry and errorN are kept).
        """
        new = self.with_linear(stiffness_N_per_m=stiffness_N_per_m)
        if self.spring == "law":
            d = stiffness_N_per_m - self.law_small_signal_stiffness()
            fl = self.force_law
            new = new.replace(force_law=ForceLaw(
                LawSide(fl.positive.errorL_N_per_m + d, fl.positive.errorN),
                LawSide(fl.negative.errorL_N_per_m + d, fl.negative.errorN),
            ))
        return new

    def for_other_system(self) -> "StageModel":
        """The model as it simulates a record of another system (``generic``): the rig's amplifier current
        limit is the rig's hardware, not that system's, and clips nothing (a saturation effect still clips).
        A record in other units (an input in mV, a drive's own scale) would otherwise be cut at it."""
        return self.with_rig(amplifier_current_limit_A=MAGNITUDE_RANGE[1])

    def with_rig(self, **changes: Any) -> "StageModel":
        return self.replace(rig=dataclasses.replace(self.rig, **changes))

    def with_controller(self, **changes: Any) -> "StageModel":
        """The model with controller fields changed; a choice (CONTROLLER_CHOICES) must be one of its values."""
        for key, value in changes.items():
            if key in CONTROLLER_CHOICES and value not in CONTROLLER_CHOICES[key]:
                raise InputError(f"{key} must be one of {', '.join(CONTROLLER_CHOICES[key])}, got {value!r}",
                                 parameter=key)
        return self.replace(controller=dataclasses.replace(self.controller, **changes))

    def with_effects(self, effects: list[Effect] | tuple[Effect, ...]) -> "StageModel":
        return self.replace(effects=tuple(effects))

    def with_provenance(self, command: str, *, nanocal_version: str, created_utc: str,
                        inputs: list[dict[str, str]] = (), source: str | None = None) -> "StageModel":
        """The model as written by ``nanocal <command>``: named after the command and its input
        records (e.g. "identified by nanocal identify from working.csv") or ``source`` (e.g. "the
        virtual rig"), with one more history step (``inputs``: dicts with file, sha256 and role
        "record" or "model")."""
        step = ProvenanceStep(command, str(nanocal_version), str(created_utc), self.name,
                              tuple((str(i["file"]), str(i["sha256"]), str(i.get("role", "record"))) for i in inputs))
        records = [f for f, _, role in step.inputs if role == "record"] or \
            [f"the model file {f}" for f, _, role in step.inputs if role == "model"]
        source = source or ", ".join(records[:3]) + (f" and {len(records) - 3} more" if len(records) > 3 else "")
        if not source:  # a model given in-process: its own name, unless nanocal named it (no nesting)
            source = "an earlier nanocal model (see model.provenance)" if self.provenance else f"the model '{self.name}'"
        name = f"{_MADE_BY.get(command, 'written')} by nanocal {command} from {source}"
        return dataclasses.replace(self, name=name, provenance=self.provenance + (step,))

    def effect(self, name: str) -> Effect | None:
        for e in self.effects:
            if e.name == name:
                return e
        return None

    def to_tf(self):
        """Linear model X(s)/V(s) = kf kd / (m s^2 + c s + k) as control.TransferFunction (eq. 3.3)."""
        import control

        lin = self.linear
        return control.TransferFunction(
            [lin.gain_N_per_V], [lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m]
        )

    # ---- (de)serialisation ------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "model": {"format_version": FORMAT_VERSION, "name": self.name},
            "linear": dataclasses.asdict(self.linear),
            "flexure": dataclasses.asdict(self.flexure),
            "force_law": {
                "positive": dataclasses.asdict(self.force_law.positive),
                "negative": dataclasses.asdict(self.force_law.negative),
            },
            "plant": {"spring": self.spring},
            "rig": dataclasses.asdict(self.rig),
            "controller": {k: v for k, v in dataclasses.asdict(self.controller).items()
                           if not (k in _CONTROLLER_OPTIONAL and v == _CONTROLLER_OPTIONAL[k])},
        }
        if self.effects:
            d["effects"] = [{"effect": e.name, "params": dict(e.params)} for e in self.effects]
        if self.provenance:
            d["model"]["provenance"] = [step.to_dict() for step in self.provenance]
        return d

    def to_toml(self) -> str:
        import tomli_w

        header = (
            "# nanocal stage model (SI units). Sections: linear (eq. 3.3), flexure (App. A),\n"
            "# force_law (errorL [N/m] and errorN of eq. 5.3 per direction), plant.spring\n"
            "# ('law' = eq. 5.3, 'linear' = k*x), rig (instruments), effects (extra physics),\n"
            "# controller (kp, ki, kd in the thesis's Table 4.2 units: SI gain [V/m, V/(m s), V s/m]\n"
            "# = value x pid_unit_V_per_m), model.provenance (which nanocal command wrote the file, from\n"
            "# which inputs by SHA-256, when).\n"
        )
        return header + tomli_w.dumps(self.to_dict())

    def save(self, path: str | Path, *, overwrite: bool = False) -> Path:
        from nanocal.fileio import atomic_write_text

        text = self.to_toml()
        loads(text, str(path))  # never write a model file that nanocal refuses to read (an InputError naming it)
        return atomic_write_text(Path(path), text, overwrite=overwrite)


# ---- parsing and validation ---------------------------------------------------------------

_SECTION_CLASSES = {"linear": Linear, "flexure": Flexure, "rig": Rig}
_INT_FIELDS = {"dac_bits"}
# fields that must be strictly positive; the rest must be >= 0
_NONNEGATIVE = {"damping_Ns_per_m", "stiffness_N_per_m", "amplifier_noise_V_rms", "safety_factor"}  # k = 0: no spring
#: magnitudes (SI) a model's numbers may have: far beyond any stage or benchmark system, and far from
#: where products and quotients of a few of them overflow or underflow (mass_kg = 1e-300 passed the
#: sign checks and then crashed the compiled kernels)
MAGNITUDE_RANGE = (1e-30, 1e30)
#: the fastest rates of the linear part, sqrt(k/m) and c/m [rad/s], at most this many radians per
#: sample: a mode 16 times faster than the sampling shows in no record, and the simulator's RK4
#: substeps (0.1 rad each) grow with it (mass_kg = 1e-9 kg asked for 10^8 substeps per sample)
MAX_RAD_PER_SAMPLE = 100.0


def _number(value: Any, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}.{key} must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:  # a TOML integer beyond float range
        raise ValueError(f"{where}.{key} must be a finite number, got an integer of {len(str(abs(value)))} digits") \
            from None
    if not math.isfinite(value):
        raise ValueError(f"{where}.{key} must be finite, got {value!r}")
    lo, hi = MAGNITUDE_RANGE
    if value != 0 and not lo <= abs(value) <= hi:
        raise ValueError(f"{where}.{key} = {value!r} is outside the magnitudes nanocal computes with "
                         f"({lo:g} to {hi:g} in SI units, or 0)")
    return value


def _check_table(table: Any, where: str, allowed: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ValueError(f"[{where}] must be a table")
    unknown = set(table) - set(allowed)
    if unknown:
        raise ValueError(f"[{where}] has unknown key(s) {', '.join(sorted(unknown))}; expected {', '.join(allowed)}")
    missing = [k for k in allowed if k not in table]
    if missing:
        raise ValueError(f"[{where}] is missing key(s) {', '.join(missing)}")
    return table


def _section(cls: type, table: Any, where: str):
    names = tuple(f.name for f in dataclasses.fields(cls))
    table = _check_table(table, where, names)
    values = {}
    for key in names:
        v = _number(table[key], where, key)
        if key in _INT_FIELDS:
            if v != int(v) or not 1 <= v <= 64:
                raise ValueError(f"{where}.{key} must be a whole number from 1 to 64, got {table[key]!r}")
            v = int(v)
        if key in _NONNEGATIVE:
            if v < 0:
                raise ValueError(f"{where}.{key} must be >= 0, got {v!r}")
        elif v <= 0:
            raise ValueError(f"{where}.{key} must be > 0, got {v!r}")
        values[key] = v
    return cls(**values)


def _controller(table: Any) -> Controller:
    names = tuple(f.name for f in dataclasses.fields(Controller))
    if isinstance(table, dict):
        table = {**_CONTROLLER_OPTIONAL, **table}
    table = _check_table(table, "controller", names)
    values: dict[str, Any] = {}
    for key in names:
        v = table[key]
        if key in CONTROLLER_CHOICES:
            if v not in CONTROLLER_CHOICES[key]:
                raise ValueError(f"controller.{key} must be one of {', '.join(CONTROLLER_CHOICES[key])}, got {v!r}")
        elif key == "computation_delay_samples":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or not 0 <= v <= 100:
                raise ValueError(f"controller.{key} must be a whole number from 0 to 100, got {v!r}")
            v = int(v)
        else:
            v = _number(v, "controller", key)
            if v < 0 or (key == "pid_unit_V_per_m" and v == 0):
                raise ValueError(f"controller.{key} must be {'> 0' if key == 'pid_unit_V_per_m' else '>= 0'}, got {v!r}")
        values[key] = v
    return Controller(**values)


def from_dict(d: Any) -> StageModel:
    """Build and validate a StageModel from the TOML structure. Raises ValueError."""
    if not isinstance(d, dict):
        raise ValueError("the model must be a table")
    allowed = ("model", "linear", "flexure", "force_law", "plant", "rig", "controller", "effects")
    unknown = set(d) - set(allowed)
    if unknown:
        raise ValueError(f"unknown section(s) {', '.join(sorted(unknown))}; expected {', '.join(allowed)}")
    for sec in allowed[:-1]:
        if sec not in d:
            raise ValueError(f"missing section [{sec}]")
    meta = d["model"]
    provenance = _provenance(meta.get("provenance", []) if isinstance(meta, dict) else [])
    if isinstance(meta, dict):  # provenance is optional (older files have none)
        meta = {k: v for k, v in meta.items() if k != "provenance"}
    meta = _check_table(meta, "model", ("format_version", "name"))
    if isinstance(meta["format_version"], bool) or meta["format_version"] != FORMAT_VERSION:
        raise ValueError(f"model.format_version {meta['format_version']!r} is not supported (expected {FORMAT_VERSION})")
    if not isinstance(meta["name"], str):
        raise ValueError("model.name must be a string")
    fl = _check_table(d["force_law"], "force_law", ("positive", "negative"))
    sides = {}
    for s in ("positive", "negative"):
        t = _check_table(fl[s], f"force_law.{s}", ("errorL_N_per_m", "errorN"))
        sides[s] = LawSide(
            _number(t["errorL_N_per_m"], f"force_law.{s}", "errorL_N_per_m"),
            _number(t["errorN"], f"force_law.{s}", "errorN"),
        )
    plant = _check_table(d["plant"], "plant", ("spring",))
    if plant["spring"] not in SPRINGS:
        raise ValueError(f"plant.spring must be one of {', '.join(SPRINGS)}, got {plant['spring']!r}")
    raw_effects = d.get("effects", [])
    if not isinstance(raw_effects, list):
        raise ValueError("effects must be an array of tables ([[effects]])")
    effects = []
    for i, e in enumerate(raw_effects):
        where = f"effects[{i}]"
        if not isinstance(e, dict):
            raise ValueError(f"{where} must be a table")
        extra = set(e) - {"effect", "params"}
        if extra:
            raise ValueError(f"{where} has unknown key(s) {', '.join(sorted(extra))}; expected effect, params")
        effects.append(Effect(e.get("effect"), validate_effect(e.get("effect"), e.get("params", {}), where)))
    model = StageModel(
        name=meta["name"],
        linear=_section(Linear, d["linear"], "linear"),
        flexure=_section(Flexure, d["flexure"], "flexure"),
        force_law=ForceLaw(sides["positive"], sides["negative"]),
        spring=plant["spring"],
        rig=_section(Rig, d["rig"], "rig"),
        controller=_controller(d["controller"]),
        effects=tuple(effects),
        provenance=provenance,
    )
    validate(model, "model")
    return model


def without_provenance_times(text: str) -> str:
    """A model file's text without the times of its provenance steps (created_utc): what a re-run of
    the command that wrote it cannot reproduce."""
    import re

    return re.sub(r'(?m)^created_utc = ".*"\n', "", text)


def _provenance(raw: Any) -> tuple[ProvenanceStep, ...]:
    """[[model.provenance]] tables -> ProvenanceStep (each key a string; inputs with file, sha256, role)."""
    if not isinstance(raw, list):
        raise ValueError("model.provenance must be an array of tables ([[model.provenance]])")
    steps = []
    for i, t in enumerate(raw):
        where = f"model.provenance[{i}]"
        t = _check_table(t, where, ("command", "nanocal_version", "created_utc", "based_on", "inputs"))
        for key in ("command", "nanocal_version", "created_utc", "based_on"):
            if not isinstance(t[key], str):
                raise ValueError(f"{where}.{key} must be a string, got {t[key]!r}")
        if not isinstance(t["inputs"], list):
            raise ValueError(f"{where}.inputs must be an array of tables")
        inputs = []
        for j, e in enumerate(t["inputs"]):
            e = _check_table(e, f"{where}.inputs[{j}]", ("file", "sha256", "role"))
            if not all(isinstance(e[k], str) for k in ("file", "sha256", "role")):
                raise ValueError(f"{where}.inputs[{j}]: file, sha256 and role must be strings")
            inputs.append((e["file"], e["sha256"], e["role"]))
        steps.append(ProvenanceStep(t["command"], t["nanocal_version"], t["created_utc"], t["based_on"], tuple(inputs)))
    return tuple(steps)


def _check_rates(model: StageModel, where: str) -> None:
    """The linear part's rates against the sample rate (MAX_RAD_PER_SAMPLE); also catches values that
    no single-field check refuses (a model built in code, a tiny mass with a usual stiffness)."""
    lin, T = model.linear, 1.0 / model.rig.sample_rate_Hz
    try:
        rates = {"the natural frequency sqrt(k/m)": math.sqrt(lin.stiffness_N_per_m / lin.mass_kg),
                 "the damping rate c/m": lin.damping_Ns_per_m / lin.mass_kg}
    except (ZeroDivisionError, OverflowError, ValueError):
        rates = {"the natural frequency sqrt(k/m)": math.inf}
    for what, w in rates.items():
        if not (math.isfinite(w) and w * T <= MAX_RAD_PER_SAMPLE):
            raise ValueError(
                f"{where}: linear: {what} = {w:.4g} rad/s ({w / (2 * math.pi):.4g} Hz) is "
                f"{w * T / (2 * math.pi):.4g} times the sample rate rig.sample_rate_Hz = {model.rig.sample_rate_Hz:g} Hz; "
                f"nanocal simulates up to {MAX_RAD_PER_SAMPLE / (2 * math.pi):.3g} times it (mass_kg = {lin.mass_kg:g}, "
                f"damping_Ns_per_m = {lin.damping_Ns_per_m:g}, stiffness_N_per_m = {lin.stiffness_N_per_m:g})"
            )


def validate(model: StageModel, where: str) -> None:
    """Cross-field checks that the per-field ones cannot make, and the numbers' magnitudes (a model built
    in code, e.g. identified from a record in other units, is held to what its file would be). Raises ValueError."""
    for section in ("linear", "flexure", "rig", "controller"):
        for f in dataclasses.fields(getattr(model, section)):
            value = getattr(getattr(model, section), f.name)
            if isinstance(value, float):
                _number(value, section, f.name)
    for side in ("positive", "negative"):
        for f in dataclasses.fields(LawSide):
            _number(getattr(getattr(model.force_law, side), f.name), f"force_law.{side}", f.name)
    _check_rates(model, where)
    if model.flexure.safety_factor >= 1:
        raise ValueError(f"{where}: flexure.safety_factor must be below 1, got {model.flexure.safety_factor!r}")
    k0 = model.flexure.k_cbpm_N_per_m + model.flexure.k_xyz_N_per_m
    for name, side in (("positive", model.force_law.positive), ("negative", model.force_law.negative)):
        # a linear law (errorN = 0) may have no stiffness at all: a drive's model (new_model with k = 0)
        no_spring = side.errorN == 0 and k0 + side.errorL_N_per_m >= -1e-12 * k0
        if k0 + side.errorL_N_per_m <= 0 and not no_spring:
            raise ValueError(
                f"{where}: force_law.{name}.errorL_N_per_m = {side.errorL_N_per_m:g} leaves the law no positive "
                f"stiffness (48 E I / L^3 + k_XYZ = {k0:.6g} N/m, eq. 5.3; only a linear law, errorN = 0, may "
                "have none)"
            )
        if side.errorN < 0:
            raise ValueError(f"{where}: force_law.{name}.errorN must be >= 0 (a hardening flexure), got {side.errorN!r}")
    from nanocal.effects import CATALOGUE

    names = [e.name for e in model.effects]
    for n in set(names):
        spec = CATALOGUE.get(n)
        if (spec is None or not spec.repeatable) and names.count(n) > 1:
            raise ValueError(f"{where}: effect {n!r} is listed more than once")
    for e in model.effects:
        f = e.params.get("frequency_hz")  # a mode's frequency (resonance) must be below Nyquist
        if isinstance(f, float) and f >= model.rig.sample_rate_Hz / 2:
            raise ValueError(
                f"{where}: {e.name} at {f:g} Hz is at or above the Nyquist "
                f"frequency {model.rig.sample_rate_Hz / 2:g} Hz"
            )


def loads(text: str, source: str = "<string>") -> StageModel:
    try:
        import tomllib  # type: ignore[import-not-found]
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not a valid TOML model file ({clipped(str(exc))})") from None
    try:
        return from_dict(data)
    except ValueError as exc:  # the names and values it quotes from the file shortened (a 100 kB key is named)
        raise InputError(f"{source}: {clipped(str(exc))}") from None


#: the largest model file read [bytes] (the shipped ones are about 2 kB): a bigger one is not a model
MAX_MODEL_FILE_BYTES = 1 << 20


def load(path: str | Path) -> StageModel:
    from nanocal.fileio import not_a_regular_file

    path = Path(path)
    why = not_a_regular_file(path)
    if why is not None:
        raise InputError(f"{path}: {why}; a model file is a TOML text file")
    try:
        size = path.stat().st_size
    except OSError:
        size = 0
    if size > MAX_MODEL_FILE_BYTES:
        raise InputError(f"{path}: {size} bytes, more than a model file's limit of {MAX_MODEL_FILE_BYTES} bytes "
                         "(a model file is a few kB of TOML); is it the right file?")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: model file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read model file ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: model file is not UTF-8 text") from None
    return loads(text, str(path))


def as_model(model: Any, parameter: str = "model", *, default: bool = False) -> StageModel:
    """``model`` as a StageModel: a StageModel as it is, a model file's path loaded (None: the default model
    when ``default``); anything else is a TypeError that says what to pass."""
    if isinstance(model, StageModel):
        return model
    if model is None and default:
        return default_model()
    if isinstance(model, (str, Path)):
        return load(model)
    raise TypeError(f"{parameter} must be a nanocal.StageModel (nanocal.load_model(path), nanocal.default_model()) "
                    f"or the path of a model file, not {type(model).__name__}")


def default_model() -> StageModel:
    """The thesis rig: Appendix A, kf = 35.14 N/A, kd = 1 A/V, the tuned law of chapter 5."""
    text = resources.files("nanocal").joinpath("resources/thesis_rig.toml").read_text("utf-8")
    return loads(text, "nanocal/resources/thesis_rig.toml")


def load_or_default(path: str | Path | None) -> StageModel:
    return default_model() if path is None else load(path)


# ---- one argument order: records first, then the model ----------------------------------------


def _is_model_like(value: Any) -> bool:
    """A StageModel, a model file's path (.toml), or a non-empty sequence of them: what a model argument holds."""
    if isinstance(value, StageModel):
        return True
    if isinstance(value, (str, Path)):
        return str(value).lower().endswith(".toml")
    if isinstance(value, (list, tuple)) and value:
        return all(isinstance(v, StageModel) or (isinstance(v, (str, Path)) and str(v).lower().endswith(".toml"))
                   for v in value)
    return False


def records_first(records: Any, model: Any, function: str, records_name: str = "records") -> tuple[Any, Any]:
    """(records, model) of a call in the one argument order (records first, then the model, as MATLAB's
    compare(data, sys)). A call in the older order (a model where the records are expected, records where
    the model is) is swapped back with a DeprecationWarning that shows the new call."""
    import warnings

    if _is_model_like(records) and model is not None and not _is_model_like(model):
        warnings.warn(f"nanocal.{function}(model, {records_name}) is deprecated (it stops working in the next minor "
                      f"version): give {records_name} first, then the model: nanocal.{function}({records_name}, "
                      "model, ...)", DeprecationWarning, stacklevel=3)
        return model, records
    return records, model

"""What a trial tunes: the GECO thresholds of AC-HGN's constraints (the paper's Table 1), each switchable.

A trial's parameters are named after :class:`HamiltonianGenerativeNetwork`'s keywords (``poisson``,
``k_poisson``, ...), so the best ones read as the ``world_model_kwargs`` they become.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import optuna


class Constraint(NamedTuple):
    """One optional constraint of AC-HGN: its switch and threshold keywords, Table 1's value and its variant."""

    switch: str
    threshold: str
    paper_value: float
    variant: str


CONSTRAINTS: dict[str, Constraint] = {
    "poisson": Constraint("poisson", "k_poisson", 0.01, "achgn_poiss"),
    "action": Constraint("action_norm", "k_action", 5.0, "achgn_act"),
    "contrastive": Constraint("contrastive", "k_contrastive", 1e-5, "achgn_contr"),
}
"""The three constraints a study can switch on, by their short names (``--constraints``)."""

K_RECONSTRUCTION = 0.02
"""k_R, the reconstruction threshold: the paper gives none, this is the model's default."""
GECO_NU = 0.1
"""GECO's multiplier rate nu (HGN's public code)."""
ALL_CONSTRAINTS_VARIANT = "achgn_all"


def parse_constraints(text: str) -> tuple[str, ...]:
    """``"all"``, ``"none"`` or a comma-separated subset of ``poisson,action,contrastive``."""
    text = text.strip().lower()
    if text in ("all", ""):
        return tuple(CONSTRAINTS)
    if text == "none":
        return ()
    names = tuple(dict.fromkeys(name.strip() for name in text.split(",") if name.strip()))
    unknown = [name for name in names if name not in CONSTRAINTS]
    if unknown:
        raise ValueError(f"Unknown constraint(s) {', '.join(unknown)}; valid: all, none or {', '.join(CONSTRAINTS)}")
    return names


@dataclass(frozen=True)
class SearchSpace:
    """The parameters of a study: log-uniform ranges ``[k / span, k * span]`` around each default ``k``.

    A conditional space: a constraint's threshold is sampled only in trials where its switch is on (with
    ``switches=False``, in every trial). A threshold sampled for a constraint that is off would change nothing, so
    trials that differ only in unused thresholds would train the same model; TPE models the conditional space with
    ``group=True`` (:func:`sb3_achgn.tune.tuner.make_sampler`).
    """

    constraints: tuple[str, ...] = tuple(CONSTRAINTS)
    """Constraints tuned (the others stay off)."""
    switches: bool = True
    """Tune each constraint's on/off switch as well; False: every listed constraint is always on."""
    k_reconstruction: bool = False
    """Also tune k_R (range around 0.02)."""
    nu: bool = False
    """Also tune GECO's multiplier rate nu (range around 0.1)."""
    span: float = 10.0
    """Each range spans ``default / span`` to ``default * span``."""

    def __post_init__(self) -> None:
        parse_constraints(",".join(self.constraints) or "none")
        if self.span <= 1.0:
            raise ValueError(f"span must be > 1, got {self.span}")
        if not (self.constraints or self.k_reconstruction or self.nu):
            raise ValueError("nothing to tune: give --constraints, --tune-k-r or --tune-nu")

    def _log_range(self, trial: optuna.Trial, name: str, default: float) -> float:
        return trial.suggest_float(name, default / self.span, default * self.span, log=True)

    def suggest(self, trial: optuna.Trial) -> dict[str, Any]:
        """Sample a trial's parameters; returns them as model keywords (switches, thresholds, ``geco_kwargs``)."""
        kwargs: dict[str, Any] = {}
        for name in self.constraints:
            constraint = CONSTRAINTS[name]
            on = trial.suggest_categorical(constraint.switch, [True, False]) if self.switches else True
            kwargs[constraint.switch] = bool(on)
            if on:
                kwargs[constraint.threshold] = self._log_range(trial, constraint.threshold, constraint.paper_value)
        if self.k_reconstruction:
            kwargs["k_reconstruction"] = self._log_range(trial, "k_reconstruction", K_RECONSTRUCTION)
        if self.nu:
            kwargs["geco_kwargs"] = {"nu": self._log_range(trial, "nu", GECO_NU)}
        return kwargs

    def settings(self) -> dict[str, Any]:
        return {
            "constraints": list(self.constraints),
            "switches": self.switches,
            "k_reconstruction": self.k_reconstruction,
            "nu": self.nu,
            "span": self.span,
            "thresholds": "sampled when their constraint is on",
        }


def world_model_entry(kwargs: dict[str, Any], digits: int | None = None) -> tuple[str, dict[str, Any]]:
    """The registry name and the keywords that build the model ``kwargs`` describe (as :meth:`suggest` returns).

    The name follows from which constraints are on: ``achgn`` (none), ``achgn_poiss``, ``achgn_act``,
    ``achgn_contr`` (one) or ``achgn_all`` (all three), whose presets switch them on; two of three have no
    registry name: ``achgn`` with both switches written out. Thresholds of constraints that are off are left out.

    :param digits: round the values to this many significant digits (None: as they are).
    """

    def rounded(value: float) -> float:
        return float(f"{value:.{digits}g}") if digits else value

    on = [name for name, constraint in CONSTRAINTS.items() if kwargs.get(constraint.switch)]
    if not on:
        name = "achgn"
    elif len(on) == 1:
        name = CONSTRAINTS[on[0]].variant
    elif len(on) == len(CONSTRAINTS):
        name = ALL_CONSTRAINTS_VARIANT
    else:
        name = "achgn"
    entry: dict[str, Any] = {}
    for constraint_name in on:
        constraint = CONSTRAINTS[constraint_name]
        if name == "achgn":
            entry[constraint.switch] = True
        entry[constraint.threshold] = rounded(kwargs[constraint.threshold])
    if "k_reconstruction" in kwargs:
        entry["k_reconstruction"] = rounded(kwargs["k_reconstruction"])
    if "geco_kwargs" in kwargs:
        entry["geco_kwargs"] = {key: rounded(value) for key, value in kwargs["geco_kwargs"].items()}
    return name, entry


def params_to_kwargs(params: dict[str, Any], space: SearchSpace) -> dict[str, Any]:
    """A finished trial's ``params`` as the keywords :meth:`SearchSpace.suggest` returned for it."""
    kwargs: dict[str, Any] = {}
    for name in space.constraints:
        constraint = CONSTRAINTS[name]
        kwargs[constraint.switch] = bool(params.get(constraint.switch, True))
        if constraint.threshold in params:
            kwargs[constraint.threshold] = params[constraint.threshold]
    if "k_reconstruction" in params:
        kwargs["k_reconstruction"] = params["k_reconstruction"]
    if "nu" in params:
        kwargs["geco_kwargs"] = {"nu": params["nu"]}
    return kwargs

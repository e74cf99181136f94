"""The RL benchmark's measures, per system (regret, steps to threshold, final return, speed) and over systems
(normalized scores: IQM and mean with stratified-bootstrap intervals, performance profiles).

docs/benchmarks.md ("Reinforcement-learning benchmark", "Global normalized regret") defines each. One interval per
kind of figure: per-system numbers are means over seeds with a Student-t interval (:func:`mean_ci`); aggregates over
systems are rliable's (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"): the interquartile
mean and the performance profile of normalized scores with percentile stratified-bootstrap intervals.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from rliable import library as rly_library
from rliable import metrics as rly_metrics
from scipy import stats

from sb3_achgn.benchmarks.rl_presets import DREAMER, parse_algo, split_algo
from sb3_achgn.benchmarks.rl_runs import Run
from sb3_achgn.utils.cli import format_assignments

LAST_EVALUATIONS = 3
"""A run's final return: the mean of its last this many evaluations."""
BOOTSTRAP_SEED = 0
"""The stratified bootstrap's seed: the same runs give the same intervals."""
BOOTSTRAP_REPS = 2_000
"""Resamples for the IQM and mean intervals (rliable's default 50,000 takes 7 s per algorithm: its resampling is a
Python loop)."""
PROFILE_REPS = 2_000
"""Resamples for the performance-profile bands (rliable's default)."""
SEED_INTERVAL = "95 % Student-t interval over seeds"
"""The interval of every per-system number (tables, learning-curve bands)."""
BOOTSTRAP_INTERVAL = (
    "95 % percentile stratified-bootstrap interval (rliable: each system's runs resampled with replacement; "
    f"{BOOTSTRAP_REPS:,} resamples, {PROFILE_REPS:,} for the profile bands; seed {BOOTSTRAP_SEED})"
)
"""The interval of every aggregate over systems."""


# -- per run ---------------------------------------------------------------------------------------------------
def final_return(eval_returns: np.ndarray, last: int = LAST_EVALUATIONS) -> float:
    """A run's final return: the mean of its last ``last`` evaluations."""
    return float(np.mean(eval_returns[-last:]))


def global_normalized_regret(episode_returns: np.ndarray, best_return: float) -> float:
    """Sum over training episodes of (R* - R_i) / |R*| (docs/benchmarks.md): episodes of return lost.

    ``R*`` is the best final return among the compared algorithms on the system. docs/benchmarks.md divides by ``R*``;
    dividing by ``|R*|`` is the same for the seven systems (returns in [0, 1000]) and keeps the regret positive
    when returns are negative (Pendulum-v1, Reacher-v5).
    """
    if best_return == 0:
        raise ValueError("the best return is 0: the normalized regret is undefined")
    returns = np.asarray(episode_returns, dtype=float)
    return float(np.sum(best_return - returns) / abs(best_return))


def convergence_episode(episode_returns: np.ndarray, final: float, tolerance: float = 0.05) -> int:
    """Index of the first episode from which every later return is within ``tolerance·|final|`` below ``final``."""
    returns = np.asarray(episode_returns, dtype=float)
    below = np.flatnonzero(returns < final - tolerance * abs(final))
    return 0 if len(below) == 0 else min(int(below[-1]) + 1, len(returns) - 1)


def local_normalized_regret(episode_returns: np.ndarray, final: float, tolerance: float = 0.05) -> float:
    """The per-run ("local") variant: the run's own final return, summed up to its convergence episode."""
    if final == 0:
        raise ValueError("the final return is 0: the normalized regret is undefined")
    returns = np.asarray(episode_returns, dtype=float)
    stop = convergence_episode(returns, final, tolerance)
    return float(np.sum(final - returns[: stop + 1]) / abs(final))


def first_reached(eval_returns: np.ndarray, threshold: float) -> int | None:
    """The index of the first evaluation whose mean return reaches ``threshold`` (None if none does)."""
    reached = np.flatnonzero(np.asarray(eval_returns) >= threshold)
    return int(reached[0]) if len(reached) else None


def steps_to_threshold(eval_steps: np.ndarray, eval_returns: np.ndarray, threshold: float) -> int | None:
    """The first evaluation step whose mean return reaches ``threshold`` (None if none does)."""
    index = first_reached(eval_returns, threshold)
    return None if index is None else int(eval_steps[index])


def seconds_to_threshold(run: Run, threshold: float) -> float | None:
    """Training wall-clock (evaluations excluded) until the first evaluation at or above ``threshold``: what a user
    waits for; the whole run's where none reaches it. None for a run written before evaluations were timed."""
    if run.eval_seconds is None or run.train_seconds is None:
        return None
    index = first_reached(run.eval_returns, threshold)
    return run.train_seconds if index is None else float(run.eval_seconds[index])


def normalized_score(final: float | np.ndarray, best_return: float) -> float | np.ndarray:
    """``1 - (R* - R) / |R*|``: the regret's normalization applied to a final return ``R``.

    ``R / R*`` where ``R* > 0`` (the seven systems); for negative returns (Pendulum-v1) still 1 at ``R*`` and one
    less per ``|R*|`` of return lost, so that higher is better on every system.
    """
    if best_return == 0:
        raise ValueError("the best return is 0: the normalized score is undefined")
    return 1.0 - (best_return - np.asarray(final, dtype=float)) / abs(best_return)


# -- per system: means over seeds ------------------------------------------------------------------------------
def mean_ci(values: list[float] | np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of the 95% Student-t interval over seeds (0 for one seed)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float(values.mean()), 0.0
    sem = values.std(ddof=1) / math.sqrt(len(values))
    return float(values.mean()), float(stats.t.ppf(0.975, len(values) - 1) * sem)


def best_final_returns(runs: list[Run], last: int = LAST_EVALUATIONS) -> dict[str, float]:
    """``R*`` of each system: the best mean over seeds of the algorithms' final returns."""
    finals: dict[tuple[str, str], list[float]] = {}
    for run in runs:
        finals.setdefault((run.system, run.algo), []).append(final_return(run.eval_returns, last))
    best: dict[str, float] = {}
    for (system, _), values in finals.items():
        best[system] = max(best.get(system, -math.inf), float(np.mean(values)))
    return best


def summarize(
    runs: list[Run], thresholds: dict[str, float], last: int = LAST_EVALUATIONS, regret: str = "global"
) -> list[dict[str, Any]]:
    """One row per (system, algorithm): regret, steps to threshold, final return and speed, over seeds."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.system, run.algo), []).append(run)
    bests = best_final_returns(runs, last)
    rows = []
    for (system, algo), group in sorted(groups.items()):
        best = bests[system]
        if regret == "global":
            regrets = [global_normalized_regret(r.episode_returns, best) for r in group]
        else:
            regrets = [local_normalized_regret(r.episode_returns, final_return(r.eval_returns, last)) for r in group]
        threshold = thresholds.get(system)
        steps = [
            None if threshold is None else steps_to_threshold(r.eval_steps, r.eval_returns, threshold) for r in group
        ]
        reached = [s for s in steps if s is not None]
        sac = groups.get((system, "sac"))
        ms = float(np.mean([r.ms_per_step for r in group]))
        regret_mean, regret_ci = mean_ci(regrets)
        final_mean, final_ci = mean_ci([final_return(r.eval_returns, last) for r in group])
        # IQM (Agarwal et al. 2021): rliable's, of the last evaluations of every seed, pooled
        iqm = float(rly_metrics.aggregate_iqm(np.concatenate([r.eval_returns[-last:] for r in group])))
        rows.append({
            "system": system, "algo": algo, "seeds": len(group), "best_return": float(best),
            "regret": regret_mean, "regret_ci95": regret_ci, "regret_kind": regret,
            "final_return": final_mean, "final_return_ci95": final_ci, "final_return_iqm": iqm,
            "threshold": threshold, "steps_to_threshold": steps, "reached": len(reached),
            "median_steps_to_threshold": float(np.median(reached)) if len(reached) == len(group) else None,
            "ms_per_step": ms,
            "ms_per_step_vs_sac": ms / float(np.mean([r.ms_per_step for r in sac])) if sac else None,
        })  # fmt: skip
    return rows


def time_to_threshold(runs: list[Run], thresholds: dict[str, float]) -> list[dict[str, Any]]:
    """Per (system, algorithm) with a threshold: steps and training seconds to it, mean and 95 % Student-t
    half-width over seeds, a seed that never reaches it counted at its budget (its last evaluation's step, its
    whole training time), so that a mean can be compared between algorithms that both miss on some seeds."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        if run.system in thresholds:
            groups.setdefault((run.system, run.algo), []).append(run)
    rows = []
    for (system, algo), group in sorted(groups.items()):
        threshold = thresholds[system]
        steps = [steps_to_threshold(r.eval_steps, r.eval_returns, threshold) for r in group]
        budgeted = [int(r.eval_steps[-1]) if s is None else s for r, s in zip(group, steps, strict=True)]
        seconds = [seconds_to_threshold(r, threshold) for r in group]
        timed = None if None in seconds else mean_ci(seconds)
        rows.append({
            "system": system, "algo": algo, "seeds": len(group), "threshold": threshold,
            "reached": sum(s is not None for s in steps), "steps": mean_ci(budgeted), "seconds": timed,
        })  # fmt: skip
    return rows


def _median(values: list[float | None]) -> float | None:
    """The median of the measured values, a non-finite one (NaN: a rollout that ran off) counted as infinite."""
    measured = [math.inf if math.isnan(v) else v for v in values if v is not None]
    return float(np.median(measured)) if measured else None


def model_errors(runs: list[Run]) -> list[dict[str, Any]]:
    """Per (system, algorithm) with a learned world model, each seed's world-model error: the one-step error from
    whole-range states at its last evaluation, and the final model's one-step and 1..32-step open-loop errors on its
    own replay windows (None where not measured), with their medians over seeds. Medians, not means: a model whose
    open-loop rollout leaves its data gives an error orders of magnitude above the other seeds', which a mean would
    report as the whole algorithm's."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        if run.model_errors is not None or run.replay_mae is not None:
            groups.setdefault((run.system, run.algo), []).append(run)
    rows = []
    for (system, algo), group in sorted(groups.items()):
        whole = [None if r.model_errors is None else float(r.model_errors[-1]) for r in group]
        replay = [None if r.replay_mae is None else float(r.replay_mae["mean_1_to_32"]) for r in group]
        replay_one = [None if r.replay_mae is None else float(r.replay_mae["one_step"]) for r in group]
        rows.append({
            "system": system, "algo": algo, "seeds": [r.seed for r in group],
            "whole_range_one_step": whole, "whole_range_median": _median(whole),
            "replay_one_step": replay_one, "replay_one_step_median": _median(replay_one),
            "replay_1_to_32": replay, "replay_median": _median(replay),
        })  # fmt: skip
    return rows


def base_of(spec: str, dyna_keywords: frozenset[str]) -> str | None:
    """The model-free run a Dyna spec is compared with: its base agent with the same agent keywords (``None`` for a
    model-free spec). ``"crossq:achgn[gradient_steps=4,real_ratio=0.2]"`` -> ``"crossq[gradient_steps=4]"``."""
    name, extra = parse_algo(spec)
    base, world = split_algo(name)
    if world is None or base == DREAMER:  # the Dreamer is model-based through and through: it has no base
        return None
    agent = {key: value for key, value in extra.items() if key not in dyna_keywords}
    return base + (f"[{','.join(format_assignments(agent))}]" if agent else "")


def model_effect(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every Dyna row beside its model-free base (same system, same agent keywords) where both were run."""
    from sb3_achgn.dyna import DynaMixin

    dyna_keywords = DynaMixin.keywords()

    def key(system: str, spec: str) -> tuple[str, str, str]:
        name, extra = parse_algo(spec)  # specs that differ only in spacing or order are the same algorithm
        return system, name, repr(sorted(extra.items()))

    by_key = {key(row["system"], row["algo"]): row for row in rows}
    effects = []
    for row in rows:
        base_spec = base_of(row["algo"], dyna_keywords)
        base = by_key.get(key(row["system"], base_spec)) if base_spec is not None else None
        if base is None:
            continue
        with_model, without = row["median_steps_to_threshold"], base["median_steps_to_threshold"]
        effects.append({
            "system": row["system"], "base": base["algo"], "dyna": row["algo"],
            "base_steps": base["steps_to_threshold"], "dyna_steps": row["steps_to_threshold"],
            "steps_ratio": with_model / without if with_model is not None and without else None,
            "base_regret": (base["regret"], base["regret_ci95"]), "dyna_regret": (row["regret"], row["regret_ci95"]),
            "base_iqm": base["final_return_iqm"], "dyna_iqm": row["final_return_iqm"],
            "ms_ratio": row["ms_per_step"] / base["ms_per_step"],
        })  # fmt: skip
    return effects


def checkpoint_returns(runs: list[Run], fractions: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)) -> list[dict[str, Any]]:
    """Evaluation return (mean and 95% CI over seeds) at fixed fractions of each system's budget."""
    rows = []
    for system in sorted({run.system for run in runs}):
        group = [run for run in runs if run.system == system]
        budget = max(int(run.eval_steps[-1]) for run in group)
        for algo in sorted({run.algo for run in group}):
            seeds = [run for run in group if run.algo == algo]
            cells = {}
            for fraction in fractions:
                step = round(fraction * budget)
                # Each seed's last evaluation at or before the checkpoint (the evaluations share one schedule).
                values = [
                    run.eval_returns[run.eval_steps <= step][-1] for run in seeds if (run.eval_steps <= step).any()
                ]
                if len(values) == len(seeds):
                    cells[step] = mean_ci(values)
            rows.append({"system": system, "algo": algo, "returns": cells})
    return rows


# -- over systems: rliable's aggregates ------------------------------------------------------------------------
def score_matrices(runs: list[Run], last: int = LAST_EVALUATIONS) -> tuple[dict[str, np.ndarray], list[str], list[str]]:
    """Each algorithm's normalized final scores, ``(runs, systems)`` as rliable arranges them.

    Returns the matrices, the systems (columns) and notes on what was left out: a system whose ``R*`` is 0 (no
    normalization), an algorithm not run on every system. Row ``i`` is one seed (the seeds run on every system).
    """
    bests = best_final_returns(runs, last)
    systems = sorted(system for system, best in bests.items() if best != 0)
    notes = [f"{system} left out: its best final return is 0" for system in sorted(bests) if bests[system] == 0]
    finals = {(r.system, r.algo, r.seed): final_return(r.eval_returns, last) for r in runs}
    matrices = {}
    for algo in sorted({run.algo for run in runs}):
        seeds_by_system = [{s for (sy, a, s) in finals if sy == system and a == algo} for system in systems]
        seeds = sorted(set.intersection(*seeds_by_system)) if systems else []
        if not seeds:
            notes.append(f"{algo} left out: not run on every system ({', '.join(systems)})")
            continue
        # (seeds, systems): rliable's (num_runs, num_tasks)
        matrices[algo] = np.array(
            [[normalized_score(finals[system, algo, seed], bests[system]) for system in systems] for seed in seeds]
        )
    return matrices, systems, notes


@contextmanager
def seeded_numpy(seed: int) -> Iterator[None]:
    """NumPy's global random state seeded for the block, then restored.

    rliable's ``StratifiedBootstrap`` draws its resamples with ``np.random.choice`` (its ``random_state`` reaches
    arch only), so a reproducible interval needs the global state seeded; the caller's state is left as it was.
    """
    state = np.random.get_state()  # noqa: NPY002 (rliable draws from the legacy global state)
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def aggregate_scores(
    matrices: dict[str, np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> list[dict[str, Any]]:
    """IQM and mean normalized score of each algorithm over systems and seeds, with rliable's stratified-bootstrap
    intervals (``library.get_interval_estimates``, percentile method)."""

    def iqm_and_mean(scores: np.ndarray) -> np.ndarray:
        return np.array([rly_metrics.aggregate_iqm(scores), rly_metrics.aggregate_mean(scores)])

    with seeded_numpy(seed):
        points, intervals = rly_library.get_interval_estimates(matrices, iqm_and_mean, reps=reps)
    rows = []
    for algo, scores in matrices.items():
        row: dict[str, Any] = {"algo": algo, "systems": scores.shape[1], "runs": scores.size}
        for i, name in enumerate(("iqm", "mean")):
            lower, upper = intervals[algo][:, i]
            row.update({name: float(points[algo][i]), f"{name}_low": float(lower), f"{name}_high": float(upper)})
        rows.append(row)
    return rows


def profile_taus(matrices: dict[str, np.ndarray], n: int = 101) -> np.ndarray:
    """Thresholds from the lowest to the highest score (at least 0 to 1), where the profiles are drawn."""
    values = np.concatenate([scores.ravel() for scores in matrices.values()])
    return np.linspace(min(0.0, values.min()), max(1.0, values.max()), n)


def performance_profiles(
    matrices: dict[str, np.ndarray], taus: np.ndarray, reps: int = PROFILE_REPS, seed: int = BOOTSTRAP_SEED
) -> dict[str, dict[str, np.ndarray]]:
    """rliable's score distributions (``library.create_performance_profile``): the fraction of runs, pooled over
    systems, whose normalized score exceeds each tau, with its stratified-bootstrap band."""
    with seeded_numpy(seed):
        points, bands = rly_library.create_performance_profile(matrices, taus, reps=reps)
    return {algo: {"fraction": points[algo], "low": bands[algo][0], "high": bands[algo][1]} for algo in matrices}

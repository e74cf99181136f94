"""The pixel benchmark's linear probe against known answers, its data against the rendered data, and the probe's
ceiling against the bilinear identity it rests on."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_achgn.benchmarks import pixel_probes
from sb3_achgn.envs import get_physics_spec

PROTOCOL = {
    "n_encoder_frames": 3, "window_steps": 12, "window_stride": 4, "n_train": 30, "n_test": 10, "length": 40,
    "cart_range": 0.5, "seed": 0,
}  # fmt: skip


def test_ridge_probe_recovers_a_linear_map_and_not_noise() -> None:
    rng = np.random.default_rng(0)
    latents = rng.normal(size=(400, 6))
    weights = rng.normal(size=(6, 3))
    targets = latents @ weights + 0.5
    r2 = pixel_probes.ridge_probe(latents[:300], targets[:300], latents[300:], targets[300:])
    assert r2.shape == (3,) and np.all(r2 > 0.999)
    noise = rng.normal(size=(400, 2))
    assert np.all(pixel_probes.ridge_probe(latents[:300], noise[:300], latents[300:], noise[300:]) < 0.1)


@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_the_states_do_not_depend_on_rendering(system) -> None:
    rendered = pixel_probes.benchmark_trajectories(system, 3, 20, 7, 0.5, render=16, render_extent=2.0)
    states = pixel_probes.benchmark_trajectories(system, 3, 20, 7, 0.5)
    assert rendered.frames is not None and states.frames is None
    np.testing.assert_array_equal(rendered.observations, states.observations)
    np.testing.assert_array_equal(rendered.actions, states.actions)


def test_the_pendulums_velocity_is_out_of_a_linear_probes_reach_but_not_of_a_bilinear_one() -> None:
    """From the true (cos q, sin q) and their rates, the probe reads the positions and rates exactly and q_dot
    poorly; adding the products of the rates with (-sin q, cos q), which sum to q_dot, makes q_dot exact: what
    limits the velocity's ceiling is linearity, not missing information."""
    scores = pixel_probes.true_state_probe("pendulum", PROTOCOL)
    assert list(scores) == list(pixel_probes.PROBE_COLUMNS)
    assert scores["probe_r2_positions"] > 0.999 and scores["probe_r2_position_rates"] > 0.999
    assert scores["probe_r2_velocities"] < 0.5
    assert scores["probe_r2_velocities_from_rates"] > 0.99  # the identity the column applies
    data = pixel_probes.benchmark_trajectories("pendulum", 30, 40, 0, 0.5)
    targets = pixel_probes.probe_targets(data, 12, 4, 3)
    features = pixel_probes.state_features("pendulum", targets)  # cos, sin, their rates
    cos, sin, rate_cos, rate_sin = features.T
    bilinear = np.c_[features, -sin * rate_cos, cos * rate_sin]
    half = len(targets) // 2
    r2 = pixel_probes.ridge_probe(bilinear[:half], targets[:half], bilinear[half:], targets[half:])
    assert r2[2] > 0.99  # q_dot, the observation's third entry


@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_velocities_from_rates_recover_the_true_velocities_and_fail_on_a_wrong_angle(system) -> None:
    """From the true targets the implied velocities are the true ones up to the one-step difference of the rates;
    with the angle's cos and sin swapped (the angle mirrored) the angle's velocity comes out negated."""
    data = pixel_probes.benchmark_trajectories(system, 20, 40, 3, 0.5)
    targets = pixel_probes.probe_targets(data, 12, 4, 3)
    spec = get_physics_spec(system)
    truth = targets[:, spec.n_positions : spec.obs_dim]
    implied = pixel_probes.velocities_from_rates(system, targets)
    assert implied.shape == truth.shape
    assert np.all(pixel_probes.r_squared(truth, implied) > 0.99)
    angle = spec.link_coordinates[0]
    swapped = targets.copy()
    for offset in (0, spec.obs_dim):
        cos, sin = (offset + spec.obs_index(entry, angle) for entry in ("cos", "sin"))
        swapped[:, [cos, sin]] = targets[:, [sin, cos]]
    mirrored = pixel_probes.velocities_from_rates(system, swapped)[:, angle]
    np.testing.assert_allclose(mirrored, -implied[:, angle])

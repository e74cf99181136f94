"""Energy diagnostics of the Hamiltonian world models: rank correlation with the true energy, force against dH/dq."""

import numpy as np
import pytest
import torch as th
from matplotlib.image import imread

from sb3_achgn.benchmarks.plots import energy_correlation_plot
from sb3_achgn.data import generate_trajectories, system_energy
from sb3_achgn.envs import get_physics_spec
from sb3_achgn.world_models import make_world_model
from sb3_achgn.world_models.diagnostics import energy_rank_correlation, force_gradient_ratio

SMALL = {"hidden_sizes": (32, 32), "hamiltonian_sizes": (32, 32), "latent_dim": 4}


class TrueEnergyModel:
    """A stand-in whose latent state is (q, q_dot) and whose H is the true energy times ``sign``."""

    name = "true_energy"

    def __init__(self, system: str, sign: float = 1.0) -> None:
        self.physics_spec, self.sign = get_physics_spec(system), sign
        self.obs_dim = self.physics_spec.obs_dim

    def encode(self, observations: th.Tensor) -> th.Tensor:
        q, q_dot = self.physics_spec.obs_to_generalized(observations[:, -1])  # (B, 1, obs_dim) -> (B, n) each
        return th.cat([q, q_dot], -1)

    def hamiltonian(self, latent: th.Tensor) -> th.Tensor:
        q, q_dot = latent.numpy().reshape(len(latent), 2, -1).transpose(1, 0, 2)
        return self.sign * th.as_tensor(system_energy(self.physics_spec.name, q, q_dot))


@pytest.mark.parametrize("system", ["pendulum", "cartpole", "acrobot"])
def test_true_energy_ranks_perfectly_and_its_negative_inversely(system):
    result = energy_rank_correlation(TrueEnergyModel(system), n_trajectories=12, length=100, seed=1)
    assert result.rho == pytest.approx(1.0, abs=1e-12) and result.abs_rho == pytest.approx(1.0, abs=1e-12)
    assert result.true_energy.shape == result.mean_hamiltonian.shape == result.std_hamiltonian.shape == (12,)
    # H = E is conserved along each unforced trajectory, and the trajectories span a range of energies.
    assert np.all(np.abs(result.mean_hamiltonian - result.true_energy) <= result.energy_drift + 1e-12)
    assert np.ptp(result.true_energy) > 2.0 and np.all(result.energy_drift < 1e-2 * np.ptp(result.true_energy))
    assert result.spread_ratio < 1e-3
    negative = energy_rank_correlation(TrueEnergyModel(system, sign=-1.0), n_trajectories=12, length=100, seed=1)
    assert negative.rho == pytest.approx(-1.0, abs=1e-12) and negative.abs_rho == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(negative.true_energy, result.true_energy)


def test_an_untrained_hamiltonian_does_not_rank_by_energy():
    """A real AC-HGN with the true energy put in place of its H ranks perfectly; its own random H does not."""
    th.manual_seed(0)
    model = make_world_model("achgn", system="pendulum", **SMALL)
    assert model.training
    random_h = energy_rank_correlation(model, n_trajectories=12, length=50)
    assert random_h.abs_rho < 0.99
    assert model.training  # the diagnostic restores the mode it found
    stand_in = TrueEnergyModel("pendulum")
    model.encode = lambda observations: stand_in.encode(observations.double())
    model.hamiltonian = stand_in.hamiltonian
    assert energy_rank_correlation(model, n_trajectories=12, length=50).rho == pytest.approx(1.0, abs=1e-12)


def test_energy_rank_correlation_refuses_models_without_h_and_wrong_systems():
    with pytest.raises(TypeError, match=r"dnn has none.*achgn.*dnn.*lnn"):
        energy_rank_correlation(make_world_model("dnn", system="pendulum"))
    with pytest.raises(ValueError, match="observations of size 3; cartpole's have 5"):
        energy_rank_correlation(make_world_model("achgn", system="pendulum", **SMALL), system="cartpole")
    with pytest.raises(ValueError, match="n_trajectories >= 3"):
        energy_rank_correlation(TrueEnergyModel("pendulum"), n_trajectories=2)
    with pytest.raises(ValueError, match="pass system="):
        energy_rank_correlation(make_world_model("achgn", obs_dim=3, act_dim=1, dt=0.02, **SMALL))


@pytest.fixture(scope="module")
def pendulum_observations() -> np.ndarray:
    return generate_trajectories("pendulum", 4, 50, seed=0).observations  # (4, 51, 3)


@pytest.mark.parametrize("form", ["zero_force", "affine"])
def test_force_is_exactly_zero_at_zero_action_for_zero_force_forms(form, pendulum_observations):
    th.manual_seed(0)
    model = make_world_model("achgn", system="pendulum", action_embedding=form, **SMALL)
    result = force_gradient_ratio(model, pendulum_observations)
    assert result.n_states == 4 * 51
    assert result.mean_force_norm == 0.0 and result.mean_gradient_impulse > 0 and result.ratio == 0.0


def test_paper_force_is_nonzero_and_the_impulse_is_dt_times_dh_dq(pendulum_observations):
    th.manual_seed(0)
    model = make_world_model("achgn", system="pendulum", action_embedding="paper", **SMALL)
    result = force_gradient_ratio(model, pendulum_observations, batch_size=50)
    assert result.mean_force_norm > 0 and result.ratio == result.mean_force_norm / result.mean_gradient_impulse
    with th.no_grad():
        latent = model.encode(th.as_tensor(pendulum_observations, dtype=th.float32).reshape(-1, 1, 3))
        force = model.force(model.decoder(latent), th.zeros(len(latent), 1))
        dh_dq = model.hamiltonian_net.gradient(latent)[:, :4]  # the analytic gradient the step uses
    assert result.mean_force_norm == pytest.approx(float(force.norm(dim=-1).mean()), rel=1e-5)
    assert result.mean_gradient_impulse == pytest.approx(0.02 * float(dh_dq.norm(dim=-1).mean()), rel=1e-5)


def test_force_gradient_ratio_without_an_action_embedding_and_bad_input(pendulum_observations):
    hgn = make_world_model("hgn", system="pendulum", **SMALL)
    assert force_gradient_ratio(hgn, pendulum_observations[0]).mean_force_norm == 0.0
    with pytest.raises(TypeError, match="force_gradient_ratio needs"):
        force_gradient_ratio(make_world_model("dnn", system="pendulum"), pendulum_observations)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        force_gradient_ratio(hgn, np.zeros((5, 4)))
    with pytest.raises(ValueError, match="NaN or inf"):
        force_gradient_ratio(hgn, np.full((2, 3), np.nan))


def test_energy_correlation_plot_draws_one_panel_per_result(tmp_path):
    results = [
        energy_rank_correlation(TrueEnergyModel(system), n_trajectories=6, length=20)
        for system in ("pendulum", "cartpole")
    ]
    path = energy_correlation_plot(results, tmp_path / "energy.png", labels=["E", "E"])
    picture = imread(path)
    assert picture.ndim == 3 and picture.shape[1] > picture.shape[0] and picture.std() > 0.05
    with pytest.raises(ValueError, match="1 labels for 2 results"):
        energy_correlation_plot(results, tmp_path / "bad.png", labels=["E"])
    with pytest.raises(ValueError, match="no results"):
        energy_correlation_plot([], tmp_path / "empty.png")

"""Coordinates read from MuJoCo models, observation layouts, and the physics models on Gymnasium MuJoCo tasks."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch as th
from gymnasium.envs.mujoco import MujocoEnv

from sb3_achgn.data import generate_trajectories
from sb3_achgn.data.tasks import generate_task_trajectories, sample_task_states
from sb3_achgn.dyna import ACHGNDyna, true_dynamics
from sb3_achgn.envs import SYSTEMS, ControlSystemEnv, NonSmoothMechanicsError, declare_layout, find_layout
from sb3_achgn.envs.layouts import coordinate_bounds, whole_range_observations
from sb3_achgn.envs.mujoco_lagrangian import MujocoLagrangian
from sb3_achgn.envs.mujoco_model import MODELS_WITHOUT_COORDINATES, read_mechanics
from sb3_achgn.world_models import WorldModelTrainer, evaluate, load_world_model, make_world_model, save_world_model
from sb3_achgn.world_models.registry import WORLD_MODELS

TASKS = ("InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Reacher-v5")


# -- 1. the seven systems' specs, rebuilt from their MuJoCo models -----------------------------------------------------
@pytest.mark.parametrize("name", list(SYSTEMS))
def test_the_seven_systems_specs_rebuilt_from_their_mujoco_models_equal_the_typed_ones(name):
    spec, env = SYSTEMS[name], ControlSystemEnv(name)
    joints = [mujoco.mj_id2name(env.model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(env.model.njnt)]
    mechanics = read_mechanics(env.model, joints, frame_skip=1, what=name)
    rebuilt = (mechanics.coordinates, mechanics.actuated, mechanics.action_scale, mechanics.gravity, mechanics.dt)
    assert rebuilt == (spec.coordinates, spec.actuated, spec.action_scale, spec.gravity, spec.dt)
    assert mechanics.damping == (0.0,) * spec.n and mechanics.ranges == (None,) * spec.n  # no damping, no limits


# -- 2. the three tasks' layouts -----------------------------------------------------------------------------------
def test_the_tasks_mechanics_are_their_models():
    pendulum, double, reacher = (find_layout(task).spec for task in TASKS)
    # inverted_pendulum.xml: slider (range +-1) and hinge, motor gear 100 on ctrlrange +-3; timestep 0.02, skip 2
    assert (pendulum.coordinates, pendulum.actuated, pendulum.action_scale) == (("slide", "hinge"), (0,), (300.0,))
    assert (pendulum.dt, pendulum.gravity, pendulum.damping) == (0.04, 9.81, (1.0, 1.0))
    assert find_layout(TASKS[0]).mechanics.ranges == ((-1.0, 1.0), pytest.approx((-np.pi / 2, np.pi / 2)))
    assert (double.coordinates, double.action_scale, double.dt) == (("slide", "hinge", "hinge"), (500.0,), 0.05)
    assert double.gravity == pytest.approx(9.81)  # gravity="1e-5 0 -9.81"
    # the reacher turns about z, so gravity does no work; its target's slides are not coordinates
    assert (reacher.coordinates, reacher.actuated, reacher.action_scale) == (("hinge", "hinge"), (0, 1), (200.0, 200.0))
    assert (reacher.gravity, reacher.joint_names, reacher.carried_indices) == (0.0, ("joint0", "joint1"), (4, 5))
    assert find_layout(TASKS[2]).mechanics.ranges == (None, (-3.0, 3.0))
    with pytest.raises(ValueError, match="has no swing-up reward; the task's reward is its env's"):
        reacher.reward(np.zeros((1, 10)), np.zeros((1, 2)), np.zeros((1, 10)))


@pytest.mark.parametrize("task", TASKS)
def test_a_layout_maps_the_envs_observations_to_its_state_and_back(task):
    layout = find_layout(task)
    spec, env = layout.spec, gym.make(task).unwrapped
    obs, _ = env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    q, q_dot = spec.obs_to_generalized(obs)
    np.testing.assert_allclose(q, env.data.qpos[list(layout.mechanics.qpos_index)], atol=1e-12)
    q_dot_true = env.data.qvel[list(layout.mechanics.dof_index)]
    clipped = np.clip(q_dot_true, -10, 10) if task == "InvertedDoublePendulum-v5" else q_dot_true  # its obs clips them
    np.testing.assert_allclose(q_dot, clipped, atol=1e-12)
    np.testing.assert_allclose(spec.generalized_to_obs(q, q_dot, spec.exogenous(obs)), obs, atol=1e-12)


def test_the_true_lagrangian_read_from_the_model_is_mujocos(full_mass_matrix):
    for task in (*TASKS, "cart2pole"):
        layout = find_layout(task)
        model = ControlSystemEnv(task).model if layout is None else gym.make(task).unwrapped.model
        index = range(model.nq) if layout is None else layout.mechanics.qpos_index
        lagrangian, data = MujocoLagrangian(model, index), mujoco.MjData(model)
        model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
        for seed in range(3):
            data.qpos[:] = model.qpos0 + np.random.default_rng(seed).uniform(-1, 1, model.nq)
            mujoco.mj_forward(model, data)
            q = th.as_tensor(data.qpos[list(index)])
            dofs = np.ix_(list(index), list(index))  # qpos and qvel indices agree for hinges and slides
            np.testing.assert_allclose(
                lagrangian.mass_matrix(q).numpy(), full_mass_matrix(model, data)[dofs], atol=1e-12
            )
            assert float(lagrangian.potential(q)) == pytest.approx(data.energy[0], abs=1e-10)


# -- 3. LNN with the true Lagrangian predicts the real envs' next observations ------------------------------------
# Max error over 300 whole-range transitions on which no joint limit acts (and, InvertedDoublePendulum, no velocity
# reaches the observation's clip at 10), with 8 Ralston substeps per env step; MuJoCo integrates with RK4. Measured:
# 5.4e-4, 2.9e-2 (the fast second pole) and 4e-6; each falls 4x per doubling of the substeps (the integrator's
# order: what is left is integration error, not a difference in the mechanics).
BOUNDS = {"InvertedPendulum-v5": 1e-3, "InvertedDoublePendulum-v5": 5e-2, "Reacher-v5": 1e-5}


def real_transitions(task: str, n: int = 300) -> tuple[np.ndarray, ...]:
    layout = find_layout(task)
    env = gym.make(task).unwrapped
    qpos, qvel = sample_task_states(task, n, seed=1)
    actions = np.random.default_rng(0).uniform(-1, 1, (n, layout.spec.act_dim))
    before, after, smooth = [], [], []
    for i in range(n):
        env.reset(seed=i)
        env.set_state(qpos[i], qvel[i])
        before.append(env._get_obs())
        env.data.ctrl[:] = env.action_space.low + 0.5 * (actions[i] + 1) * (
            env.action_space.high - env.action_space.low
        )
        free = env.data.nefc == 0
        for _ in range(env.frame_skip):  # env.step's do_simulation, watching the constraints
            mujoco.mj_step(env.model, env.data)
            free &= env.data.nefc == 0
        after.append(env._get_obs())
        fast = max(np.abs(qvel[i]).max(), np.abs(env.data.qvel).max()) >= 10
        smooth.append(free and not (fast and task == "InvertedDoublePendulum-v5"))  # it clips its velocities to +-10
    return np.array(before), actions, np.array(after), np.array(smooth)


@pytest.mark.parametrize("task", TASKS)
def test_lnn_with_the_true_lagrangian_predicts_the_next_observation_and_carries_the_exogenous_entries(task):
    spec, truth = find_layout(task).spec, MujocoLagrangian.of_task(task)
    model = make_world_model("lnn", system=spec, mass_matrix=truth.mass_matrix, potential=truth.potential, substeps=8)
    before, actions, after, smooth = real_transitions(task)
    with th.no_grad():
        predicted = model.double().rollout(th.as_tensor(before), th.as_tensor(actions)[:, None])[:, 1].numpy()
    mechanical = [i for i, entry in enumerate(spec.observation_layout) if entry.kind not in ("carried", "predicted")]
    assert smooth.mean() > 0.2  # what the bound covers
    assert np.abs(predicted - after)[smooth][:, mechanical].max() < BOUNDS[task]
    carried = list(spec.carried_indices)
    np.testing.assert_array_equal(predicted[:, carried], after[:, carried])  # exactly, on every transition


def test_a_predicted_entry_is_learned_from_the_state(tmp_path):
    """Reacher's fingertip-minus-target, a function of the arm's angles and the target: the LNN's head, fitted alone
    on states decoded from their encoding (the head's loss term, without the equations of motion to pay for)."""
    spec = find_layout("Reacher-v5").spec
    th.manual_seed(0)
    model = make_world_model("lnn", system=spec)
    train, test = (
        th.as_tensor(generate_trajectories("Reacher-v5", n, 20, seed=seed, initial_states="whole_range").observations)
        .reshape(-1, 10)
        .float()
        for n, seed in ((100, 0), (20, 7))
    )
    model.set_normalization(train, th.zeros(len(train), 2))
    optimizer = th.optim.Adam(model.exogenous.head.parameters(), lr=3e-3)
    generator = th.Generator().manual_seed(0)

    def error(obs: th.Tensor) -> th.Tensor:
        return (model.decode(model.encode(obs[:, None]))[:, 8:] - obs[:, 8:]).abs()

    untrained = error(test).median().item()
    for _ in range(600):
        batch = train[th.randint(len(train), (256,), generator=generator)]
        loss = error(batch).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        assert error(test).median() < min(0.01, 0.2 * untrained)  # metres; the vector spans about +-0.4 m
    again = load_world_model(save_world_model(model, tmp_path / "reacher.pt"))  # rebuilt from the task's id
    assert again.physics_spec is spec
    actions = th.rand(len(test), 3, 2, generator=generator) * 2 - 1
    th.testing.assert_close(again.rollout(test, actions), model.rollout(test, actions), rtol=0, atol=0)


# -- 4. whole-range draws ----------------------------------------------------------------------------------------
def test_whole_range_draws_cover_joint_ranges_the_circle_and_the_widened_velocities():
    layout = find_layout("Reacher-v5")
    reference = generate_task_trajectories("Reacher-v5", 4, 50, seed=0).observations.reshape(-1, 10)
    q_low, q_high, v_low, v_high = coordinate_bounds(layout, reference, widening=1.5)
    np.testing.assert_allclose([q_low, q_high], [[-np.pi, -3.0], [np.pi, 3.0]])  # joint0 unlimited, joint1 +-3
    seen = reference[:, [6, 7]]
    np.testing.assert_allclose(v_high - v_low, 1.5 * (seen.max(0) - seen.min(0)))
    drawn = whole_range_observations(layout, 2000, np.random.default_rng(0), reference)
    targets = {tuple(row) for row in reference[:, 4:6].astype(np.float32)}
    assert all(tuple(row) in targets for row in drawn[:, 4:6])  # exogenous entries: real rows
    q, q_dot = layout.spec.obs_to_generalized(drawn.astype(np.float64))
    assert q[:, 0].min() < -3.0 and q[:, 0].max() > 3.0 and np.abs(q[:, 1]).max() <= 3.0
    assert (q_dot.min(0) < seen.min(0)).all() and (q_dot.max(0) > seen.max(0)).all()


def test_generate_trajectories_starts_a_task_at_the_given_states():
    qpos, qvel = sample_task_states("InvertedDoublePendulum-v5", 6, seed=2)
    data = generate_trajectories("InvertedDoublePendulum-v5", 6, 3, seed=2, initial_states=(qpos, qvel))
    q, _ = find_layout("InvertedDoublePendulum-v5").spec.obs_to_generalized(data.observations[:, 0])
    np.testing.assert_allclose(q, qpos, atol=1e-12)
    assert np.abs(qvel).max() <= 10  # the layout's bounds: the env clips its observed velocities there
    assert np.abs(q[:, 1:]).max() > 2.5 and (np.abs(q[:, 0]) <= 1).all()  # hinges over the circle, the cart on its rail
    assert data.dt == 0.05 and data.observations.shape == (6, 4, 9)


# -- 5. a user's own MuJoCo env, from an MJCF string ---------------------------------------------------------------
ARM = """
<mujoco model="arm">
  <option timestep="0.01" integrator="RK4" gravity="0 0 -9.81"/>
  <default><geom contype="0" conaffinity="0"/><joint damping="0.02"/></default>
  <worldbody>
    <body name="upper"><joint name="shoulder" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.5" size="0.03" mass="0.5"/>
      <body name="lower" pos="0 0 0.5"><joint name="elbow" type="hinge" axis="0 1 0" range="-2.5 2.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.4" size="0.03" mass="0.3"/>
      </body>
    </body>
    <body name="target" pos="0.3 0 0.3">
      <joint name="target_x" type="slide" axis="1 0 0"/><joint name="target_z" type="slide" axis="0 0 1"/>
      <geom type="sphere" size="0.02" mass="0.01"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="2" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="elbow" gear="1" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


class ArmEnv(MujocoEnv):
    """A two-link arm swinging in a vertical plane, observed as (elbow raw, shoulder cos and sin, target, speeds)."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 50}

    def __init__(self, xml_file: str, **kwargs):
        space = gym.spaces.Box(-np.inf, np.inf, (7,), np.float64)
        MujocoEnv.__init__(self, xml_file, 2, observation_space=space, **kwargs)

    def _get_obs(self) -> np.ndarray:
        qpos, qvel = self.data.qpos, self.data.qvel
        return np.array([qpos[1], np.cos(qpos[0]), np.sin(qpos[0]), qpos[2], qpos[3], qvel[0], qvel[1]])

    def step(self, action):
        self.do_simulation(action, self.frame_skip)
        return self._get_obs(), 0.0, False, False, {}

    def reset_model(self) -> np.ndarray:
        qpos = self.init_qpos + self.np_random.uniform(-0.1, 0.1, self.model.nq)
        qpos[2:] = self.np_random.uniform(-0.3, 0.3, 2)
        self.set_state(qpos, np.zeros(self.model.nv))
        return self._get_obs()


ARM_LAYOUT = dict(positions={"shoulder": (1, 2), "elbow": 0}, velocities={"shoulder": 5, "elbow": 6}, carried=(3, 4))


@pytest.fixture(scope="module")
def arm_id(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm") / "arm.xml"
    path.write_text(ARM)
    gym.register("TestArm-v0", entry_point=ArmEnv, kwargs={"xml_file": str(path)}, max_episode_steps=200)
    declare_layout("TestArm-v0", **ARM_LAYOUT)
    yield "TestArm-v0"
    gym.registry.pop("TestArm-v0")


def test_a_declared_env_trains_the_lnn_and_the_mechanical_achgn_forms(arm_id):
    spec = find_layout(arm_id).spec
    assert (spec.coordinates, spec.action_scale, spec.dt, spec.damping) == (
        ("hinge", "hinge"),
        (2.0, 1.0),
        0.02,
        (0.02, 0.02),
    )
    data = generate_trajectories(arm_id, 24, 40, seed=0, initial_states="whole_range")
    train, val = data.split(0.25, 0)
    nets = {"hidden_sizes": (32, 32)}
    for name, kwargs, steps in (
        ("lnn", {**nets, "learning_rate": 3e-3}, 150),
        ("achgn_mech", {**nets, "hamiltonian_sizes": (32, 32), "latent_dim": 4, "learning_rate": None}, 400),
        ("achgn_coords", {**nets, "hamiltonian_sizes": (32, 32), "learning_rate": 3e-3}, 150),
    ):
        th.manual_seed(0)
        learning_rate = kwargs.pop("learning_rate")
        model = make_world_model(name, env=gym.make(arm_id), **kwargs)
        assert model.physics_spec is spec
        trainer = WorldModelTrainer(
            model, gradient_steps=steps, batch_size=32, learning_rate=learning_rate, eval_every=50
        )
        before = evaluate(model, val.windows(4)).mae
        trainer.fit(train.windows(4, 2), val.windows(4))
        after = evaluate(model, val.windows(4)).mae
        assert trainer.nonfinite_steps == 0 and after < 0.8 * before, (name, before, after)
        with th.no_grad():  # the target rides through the rollout unchanged
            rollout = model.rollout(th.as_tensor(val.observations[:, 0]).float(), th.zeros(len(val.observations), 5, 2))
        if name != "achgn_mech":  # the coordinate models carry it in their latent state; AC-HGN decodes it
            th.testing.assert_close(rollout[..., 3:5], rollout[:, :1, 3:5].expand(-1, 6, -1), rtol=0, atol=0)


def test_the_agents_find_a_declared_layout_and_draw_whole_range_branches(arm_id):
    agent = ACHGNDyna("MlpPolicy", arm_id, world_model="lnn", branch_starts="whole_range", branch_starts_fraction=0.5,
                      learning_starts=50, model_learning_starts=100, model_train_freq=100, model_gradient_steps=10,
                      model_window=4, branches_per_step=1, rollout_freq=50, rollout_horizon=2, ensemble_size=1,
                      n_elites=1, clip_sigma=1e9, world_model_kwargs={"hidden_sizes": (16, 16)}, seed=0,
                      policy_kwargs={"net_arch": [16, 16]})  # fmt: skip
    assert agent.world_model.physics_spec.env_id == arm_id
    agent.learn(150)
    starts = agent.imagine(40).observations.numpy()[20:]  # the drawn half
    np.testing.assert_allclose(starts[:, 1] ** 2 + starts[:, 2] ** 2, 1.0, atol=1e-5)
    assert np.abs(starts[:, 0]).max() <= 2.5  # the elbow within its range
    default = ACHGNDyna("MlpPolicy", arm_id, learning_starts=10)
    assert default.world_model_name == "achgn_mech"  # a MuJoCo task's layout: the mechanical AC-HGN


def test_the_exact_step_refuses_a_declared_env_whose_exogenous_joints_it_cannot_place(arm_id):
    with pytest.raises(ValueError, match=r"exact step of TestArm-v0 cannot set joints \['target_x', 'target_z'\]"):
        true_dynamics(arm_id)


# -- 6. errors -----------------------------------------------------------------------------------------------------
def test_layouts_that_do_not_match_the_observation_are_refused(arm_id):
    env = gym.make(arm_id)
    with pytest.raises(ValueError, match=r"names observation entry 7 .* has 7 entries .* does not match"):
        declare_layout(env, **{**ARM_LAYOUT, "carried": (3, 7)}, register=False)
    with pytest.raises(ValueError, match=r"observation entries \[4\] are named by no layout entry; name each in"):
        declare_layout(env, **{**ARM_LAYOUT, "carried": (3,)}, register=False)
    with pytest.raises(ValueError, match="observation entry 3 is named twice"):
        declare_layout(env, **{**ARM_LAYOUT, "predicted": (3,)}, register=False)
    with pytest.raises(ValueError, match="must name the same joints"):
        declare_layout(env, **{**ARM_LAYOUT, "velocities": {"shoulder": 5}}, register=False)
    with pytest.raises(ValueError, match="has no joint 'wrist'"):
        declare_layout(env, positions={"wrist": 0}, velocities={"wrist": 5}, register=False)
    with pytest.raises(ValueError, match="pass env_id= to register its layout"):
        declare_layout(env.unwrapped.__class__(**env.spec.kwargs), **ARM_LAYOUT)  # an instance made without an id
    model = env.unwrapped.model
    motors = [model.actuator_gear.copy(), model.actuator_ctrlrange.copy(), model.actuator_biastype.copy()]
    try:
        model.actuator_ctrlrange[1] = (-1.0, 2.0)
        with pytest.raises(ValueError, match=r"control range \[-1.0, 2.0\]; .* symmetric about 0"):
            declare_layout(env, **ARM_LAYOUT, register=False)
        model.actuator_ctrlrange[1] = (-1.0, 1.0)
        model.actuator_biastype[0] = mujoco.mjtBias.mjBIAS_AFFINE  # a position servo, not a motor
        with pytest.raises(ValueError, match="is not a motor on a joint"):
            declare_layout(env, **ARM_LAYOUT, register=False)
    finally:
        model.actuator_gear[:], model.actuator_ctrlrange[:], model.actuator_biastype[:] = motors

    class Wider(gym.ObservationWrapper):  # the same id, one more entry than its layout describes
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float64)

        def observation(self, obs):
            return np.append(obs, 0.0)

    with pytest.raises(ValueError, match="describes 7 entries, but this env's observation has 8"):
        make_world_model("lnn", env=Wider(gym.make(arm_id)))


def test_models_without_smooth_mechanics_are_refused_with_the_models_that_still_apply(tmp_path):
    for name in MODELS_WITHOUT_COORDINATES:
        cls, preset = WORLD_MODELS[name]
        assert not cls.needs_spec(preset)
    free = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><freejoint name="f"/><geom size="0.1"/></body></worldbody></mujoco>'
    )
    with pytest.raises(
        NonSmoothMechanicsError, match=r"free or ball joints \['f'\].*assume smooth, contact-free"
    ) as error:
        read_mechanics(free, ["f"], 1, "ball")
    assert all(name in str(error.value) for name in MODELS_WITHOUT_COORDINATES)
    touching = ARM.replace('<geom contype="0" conaffinity="0"/>', "<geom/>")
    with pytest.raises(NonSmoothMechanicsError, match=r"enabled contacts between bodies \(\d+ geom pairs can touch"):
        read_mechanics(mujoco.MjModel.from_xml_string(touching), ["shoulder", "elbow"], 1, "arm")
    switched_off = touching.replace('integrator="RK4"', 'integrator="RK4"><flag contact="disable"/></option><option')
    assert read_mechanics(mujoco.MjModel.from_xml_string(switched_off), ["shoulder", "elbow"], 1, "arm").dt == 0.01

"""Rendered frames: deterministic, beside unchanged states, showing the state (angles and cart positions read back
from the pixels), aligned with observations in windows, saved and loaded; clear errors; datasets without frames."""

import numpy as np
import pytest

from sb3_achgn.data import (
    FrameRenderer,
    TrajectoryDataset,
    Windows,
    default_extent,
    generate_trajectories,
    render_frames,
    world_to_pixel,
)
from sb3_achgn.data.preview import main as preview_main
from sb3_achgn.envs import get_physics_spec

SIZE = 32


def link_mask(frames: np.ndarray) -> np.ndarray:
    """Orange link pixels ``(..., H, W)``: red well above blue (the cart is blue, the rail and base grey)."""
    frames = frames.astype(np.int16)
    return frames[..., 0] - frames[..., 2] > 60


def cart_mask(frames: np.ndarray) -> np.ndarray:
    frames = frames.astype(np.int16)
    return frames[..., 2] - frames[..., 0] > 60


def centroid(mask: np.ndarray) -> tuple[float, float]:
    """(row, col) of the pixels of a mask ``(H, W)``."""
    rows, cols = np.nonzero(mask)
    return rows.mean(), cols.mean()


@pytest.fixture(scope="module")
def cartpole_frames() -> TrajectoryDataset:
    return generate_trajectories("cartpole", 3, 24, seed=4, render=SIZE, initial_states="whole_range")


def test_frames_are_deterministic_and_leave_the_states_unchanged(cartpole_frames):
    dataset = cartpole_frames
    again = generate_trajectories("cartpole", 3, 24, seed=4, render=SIZE, initial_states="whole_range", n_threads=1)
    plain = generate_trajectories("cartpole", 3, 24, seed=4, initial_states="whole_range")
    assert dataset.frames.shape == (3, 25, SIZE, SIZE, 3) and dataset.frames.dtype == np.uint8
    np.testing.assert_array_equal(dataset.frames, again.frames)
    assert plain.frames is None
    for name in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(getattr(dataset, name), getattr(plain, name))
    # The frames follow the states: they change as the system moves, and differ between trajectories.
    assert not np.array_equal(dataset.frames[:, 0], dataset.frames[:, -1])
    assert not np.array_equal(dataset.frames[0, 0], dataset.frames[1, 0])


def test_pendulum_angle_is_read_back_from_the_frames():
    # Whole-range angles, read from the stored observations: the frames' sign convention is the dataset's.
    dataset = generate_trajectories("pendulum", 12, 2, seed=1, render=SIZE, initial_states="whole_range")
    q, _ = get_physics_spec("pendulum").obs_to_generalized(dataset.observations)  # (12, 3, 1)
    pivot_row, pivot_col = world_to_pixel("pendulum", 0.0, 0.0, SIZE)
    errors = []
    for angle, frame in zip(q.reshape(-1), dataset.frames.reshape(-1, SIZE, SIZE, 3), strict=True):
        row, col = centroid(link_mask(frame))
        # q = 0 is upright and the hinge turns about +y: the bob is at (x, z) = (sin q, cos q), x to the right.
        seen = np.arctan2(col - pivot_col, pivot_row - row)
        errors.append(np.angle(np.exp(1j * (seen - angle))))
    assert np.ptp(q) > 3.0  # the angles cover the circle
    assert np.max(np.abs(errors)) < 0.15


def test_cart_position_is_read_back_from_the_frames(cartpole_frames):
    x = cartpole_frames.observations[..., 0].reshape(-1)  # the cart's position, the first entry
    metres_per_pixel = 2 * default_extent("cartpole") / SIZE
    _, expected = world_to_pixel("cartpole", x, 0.0, SIZE)
    seen = np.array([centroid(mask)[1] for mask in cart_mask(cartpole_frames.frames).reshape(-1, SIZE, SIZE)])
    assert np.ptp(x) > 1.0
    assert np.max(np.abs(seen - expected)) * metres_per_pixel < 0.15


def test_thin_links_are_thickened_into_unbroken_chains(system):
    """At 32 px the 4 cm links would fall between pixel centres; every row the tilted chain crosses shows it."""
    spec = get_physics_spec(system)
    pose = np.zeros((1, spec.n))
    pose[0, spec.link_coordinates[0]] = 0.5  # a straight chain tilted from upright
    mask = link_mask(render_frames(system, pose, SIZE))[0]
    reach = len(spec.link_coordinates)
    top, _ = world_to_pixel(system, reach * np.sin(0.5), reach * np.cos(0.5), SIZE)
    pivot, _ = world_to_pixel(system, 0.0, 0.0, SIZE)
    crossed = np.arange(int(np.ceil(top)), int(pivot) - 1)  # not the row at the pivot, where a cart hides the link
    assert len(crossed) >= 2  # a cartpole of 32 px shows 5 rows of pole: a cart range of view each side
    assert mask[crossed].any(axis=1).all()


def test_window_frames_are_the_renderings_of_their_observations(cartpole_frames):
    dataset, spec = cartpole_frames, get_physics_spec("cartpole")
    rng = np.random.default_rng(0)
    for windows in (dataset.windows(8, stride=4), dataset.sample_windows(5, 6, rng), dataset.test_windows(2, steps=8)):
        steps = windows.actions.shape[1]
        assert windows.frames.shape == (len(windows), steps + 1, SIZE, SIZE, 3)
        for t in (0, steps // 2, steps):
            q, _ = spec.obs_to_generalized(windows.observations[:, t])
            np.testing.assert_array_equal(render_frames("cartpole", q, SIZE), windows.frames[:, t])
    windows = dataset.windows(8)
    taken = windows.take(np.array([2, 0]))
    np.testing.assert_array_equal(taken.frames, windows.frames[[2, 0]])
    np.testing.assert_array_equal(taken.observations, windows.observations[[2, 0]])


def test_frames_survive_save_load_subset_and_split(cartpole_frames, tmp_path):
    dataset = cartpole_frames
    loaded = TrajectoryDataset.load(dataset.save(tmp_path / "cartpole.npz"))
    assert loaded.frames.dtype == np.uint8
    np.testing.assert_array_equal(loaded.frames, dataset.frames)
    np.testing.assert_array_equal(loaded.observations, dataset.observations)
    subset = dataset.subset(np.array([2, 0]))
    np.testing.assert_array_equal(subset.frames, dataset.frames[[2, 0]])
    train, test = dataset.split(0.34, seed=0)
    for part in (train, test):
        for observations, frames in zip(part.observations, part.frames, strict=True):
            source = np.flatnonzero([np.array_equal(observations, o) for o in dataset.observations])
            np.testing.assert_array_equal(frames, dataset.frames[source[0]])


def test_bad_frames_sizes_and_poses_are_refused(cartpole_frames):
    dataset = cartpole_frames
    arrays = (dataset.observations, dataset.actions, dataset.rewards, "cartpole", 0.01)
    with pytest.raises(ValueError, match="uint8"):
        TrajectoryDataset(*arrays, frames=dataset.frames.astype(np.float32))
    with pytest.raises(ValueError, match=r"L \+ 1"):
        TrajectoryDataset(*arrays, frames=dataset.frames[:, 1:])  # one frame short: (N, L, H, W, 3)
    with pytest.raises(ValueError, match=r"H, W, 3"):
        TrajectoryDataset(*arrays, frames=dataset.frames[..., :1])
    with pytest.raises(ValueError, match="size"):
        FrameRenderer("pendulum", size=4)
    with pytest.raises(ValueError, match="size"):
        generate_trajectories("pendulum", 2, 5, render=0)
    with pytest.raises(ValueError, match="extent"):
        render_frames("pendulum", np.zeros((1, 1)), SIZE, extent=-1.0)
    with FrameRenderer("cartpole", SIZE) as renderer:
        with pytest.raises(ValueError, match=r"\(N, 2\)"):
            renderer.render(np.zeros((3, 1)))
        with pytest.raises(ValueError, match="NaN"):
            renderer.render(np.array([[0.0, np.nan]]))


def test_a_dataset_without_frames_works_as_before(tmp_path):
    dataset = generate_trajectories("acrobot", 3, 20, seed=2)
    assert dataset.frames is None
    path = dataset.save(tmp_path / "acrobot.npz")
    with np.load(path) as archive:
        assert "frames" not in archive
    loaded = TrajectoryDataset.load(path)
    assert loaded.frames is None
    np.testing.assert_array_equal(loaded.observations, dataset.observations)
    windows = loaded.windows(5)
    assert windows.frames is None and len(windows) == 12
    assert windows.take(slice(2)).frames is None
    copied = windows.copy()
    assert copied.observations.flags.writeable and copied.frames is None
    np.testing.assert_array_equal(copied.observations, windows.observations)
    three = Windows(windows.observations, windows.actions, windows.rewards)  # built as before frames existed
    assert three.frames is None and len(three.take(np.array([0, 3]))) == 2
    assert loaded.test_windows(2, steps=5).frames is None


def test_cli_saves_frames(tmp_path):
    argv = ["--systems", "pendulum", "--n-trajectories", "2", "--length", "5", "--render", "16"]
    preview_main([*argv, "--no-pictures", "--output", str(tmp_path)])
    saved = TrajectoryDataset.load(tmp_path / "pendulum.npz")
    assert saved.frames.shape == (2, 6, 16, 16, 3)
    np.testing.assert_array_equal(saved.frames, generate_trajectories("pendulum", 2, 5, render=16).frames)

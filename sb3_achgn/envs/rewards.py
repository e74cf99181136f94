"""The swing-up reward of the seven systems, batched, for numpy arrays and torch tensors.

docs/environments.md, "Reward": computed on the state after the step, in [0, 1], exactly 1 at the goal
(every link upright, at rest, the cart at x = 0). The environments' ``step`` calls this very function
on the new observation, so the reward of imagined transitions equals the simulator's by construction.

The reward reads observations through :class:`ObservationLayout`, the part of a
:class:`~sb3_achgn.envs.systems.PhysicsSpec` it needs, so that the systems import the rewards and not the reverse.
"""

from __future__ import annotations

import math
from typing import Any, Literal, Protocol

from sb3_achgn.utils import array_namespace

# dm_control's rewards.tolerance(v, bounds=(0, 0), margin, sigmoid="gaussian", value_at_margin=0.1)
# is exp(-0.5 * (v / margin * scale)^2) with scale = sqrt(-2 ln 0.1).
_GAUSSIAN_SCALE = math.sqrt(-2.0 * math.log(0.1))
VELOCITY_MARGIN = 20.0
CART_MARGIN = 2.0
CART_OFF_TRACK_REWARD = 0.1


def tolerance(value: Any, margin: float) -> Any:
    """dm_control's Gaussian tolerance around 0: 1 at 0, 0.1 at ``|value| = margin``."""
    xp = array_namespace(value)
    return xp.exp(-0.5 * (value / margin * _GAUSSIAN_SCALE) ** 2)


class ObservationLayout(Protocol):
    """Where a system's observation vector holds each link's angle and velocity and the cart's position."""

    @property
    def link_coordinates(self) -> tuple[int, ...]:
        """Indices of the hinge angles among the generalized coordinates, base to tip."""

    @property
    def has_cart(self) -> bool: ...

    @property
    def cart_coordinate(self) -> int | None: ...

    def obs_index(self, kind: Literal["position", "cos", "sin", "velocity"], coordinate: int) -> int:
        """Position in the observation vector of the entry ``kind`` of generalized coordinate ``coordinate``."""


def absolute_link_angles(spec: ObservationLayout, obs: Any) -> tuple[list[Any], list[Any], list[Any]]:
    """Cosines, sines and angular velocities of every link's absolute angle, from observations.

    The absolute angle of link i is the sum of the relative joint angles up to it; its cosine and sine
    follow from the observed cosines and sines by the angle-addition formulas, without arctan2.
    Returns three lists with one ``(...)`` array per link, base to tip.
    """
    cos_abs: list[Any] = []
    sin_abs: list[Any] = []
    omega_abs: list[Any] = []
    c, s, w = None, None, None
    for coordinate in spec.link_coordinates:
        ci = obs[..., spec.obs_index("cos", coordinate)]
        si = obs[..., spec.obs_index("sin", coordinate)]
        wi = obs[..., spec.obs_index("velocity", coordinate)]
        if c is None:
            c, s, w = ci, si, wi
        else:
            c, s, w = c * ci - s * si, s * ci + c * si, w + wi
        cos_abs.append(c)
        sin_abs.append(s)
        omega_abs.append(w)
    return cos_abs, sin_abs, omega_abs


def swing_up_reward(spec: ObservationLayout, obs: Any, action: Any, next_obs: Any) -> Any:
    """Reward ``(...)`` of transitions ``obs (..., obs_dim), action (..., act_dim) -> next_obs (..., obs_dim)``.

    reward = mean_i(upright_i) * small_velocity [* centered], on ``next_obs``:
    upright_i = (cos theta_abs_i + 1) / 2; small_velocity = (1 + min_i tol(omega_abs_i, 20)) / 2;
    centered = (1 + tol(x, 2)) / 2 for |x| <= 2, else 0.1 (cart systems only).
    ``obs`` and ``action`` are accepted for the (obs, action, next_obs) signature that model-based
    code expects, and are not used: the task rewards the state reached.
    """
    del obs, action
    xp = array_namespace(next_obs)
    cos_abs, _, omega_abs = absolute_link_angles(spec, next_obs)
    # (links, ...) -> (...)
    upright = xp.mean((xp.stack(cos_abs, 0) + 1.0) / 2.0, 0)
    small_velocity = (1.0 + xp.amin(tolerance(xp.stack(omega_abs, 0), VELOCITY_MARGIN), 0)) / 2.0
    reward = upright * small_velocity
    if spec.has_cart:
        x = next_obs[..., spec.obs_index("position", spec.cart_coordinate)]
        centered = xp.where(xp.abs(x) <= CART_MARGIN, (1.0 + tolerance(x, CART_MARGIN)) / 2.0, CART_OFF_TRACK_REWARD)
        reward = reward * centered
    return reward

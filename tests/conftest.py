"""Shared fixtures. Tests render headless through Mesa's EGL (set by sb3_achgn.envs when there is no display)."""

import pytest

from sb3_achgn.envs import SYSTEMS


@pytest.fixture(params=list(SYSTEMS))
def system(request: pytest.FixtureRequest) -> str:
    """Each of the seven systems in turn, as dm_control's suite tests iterate over tasks."""
    return request.param

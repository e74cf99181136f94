"""``python -m sb3_achgn.enjoy`` without a display: a clear refusal instead of GLFW aborting the process."""

import sys

import pytest

from sb3_achgn import enjoy


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is Linux's")
def test_rendering_without_a_display_is_refused_naming_the_fix(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(SystemExit, match="--no-render"):
        enjoy.main(["--algo", "sac", "--env", "pendulum", "-f", "no-such-folder"])


def test_no_render_or_a_display_lets_rl_zoo3_run(monkeypatch):
    # Past the check, rl_zoo3 itself runs: here it stops at the missing log folder, which proves it was reached.
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(AssertionError, match="no-such-folder/sac folder was not found"):
        enjoy.main(["--algo", "sac", "--env", "pendulum", "-f", "no-such-folder", "--no-render"])
    monkeypatch.setenv("DISPLAY", ":99")
    enjoy.check_display(["--algo", "sac"])  # a display: nothing to refuse

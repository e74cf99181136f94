"""Model-based RL with SB3: world-model windows from replay buffers (ACHGNDyna arrives with its issue)."""

from sb3_achgn.dyna.windows import sample_buffer_windows, valid_window_starts

__all__ = ["sample_buffer_windows", "valid_window_starts"]

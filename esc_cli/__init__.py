"""esc: embodied set construction on MiniGrid (pre-train once, reuse downstream)."""

__version__ = "0.3.0"

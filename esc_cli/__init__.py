"""esc: embodied set construction on MiniGrid (pre-train once, reuse downstream)."""

__version__ = "0.2.0"

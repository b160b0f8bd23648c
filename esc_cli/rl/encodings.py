"""Q's x from MiniGrid views (..., 7, 7, 3): the raw cell values, the values scaled to
[0, 1], or MiniGrid's one-hot bits (``--hp obs_encoding``)."""

from __future__ import annotations

import torch
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

from esc_cli.pretrain.domains import VIEW

OBS_ENCODINGS = ("raw", "scaled", "onehot")
N_OBJECTS, N_COLORS, N_STATES = len(OBJECT_TO_IDX), len(COLOR_TO_IDX), len(STATE_TO_IDX)
ONEHOT_CELL = N_OBJECTS + N_COLORS + N_STATES  # 20 bits a cell, as OneHotPartialObsWrapper
CELL_OFFSETS = torch.tensor([0, N_OBJECTS, N_OBJECTS + N_COLORS])  # object, colour, state bits
# each channel's largest index (object, colour, state): ``scaled`` divides by these
CELL_MAX = torch.tensor([N_OBJECTS - 1, N_COLORS - 1, N_STATES - 1], dtype=torch.float32)


def onehot_views(views: torch.Tensor) -> torch.Tensor:
    """MiniGrid's one-hot view (``OneHotPartialObsWrapper``), flattened: (..., 7, 7, 3)
    uint8 -> (..., 7 * 7 * 20) float32, each cell's object, colour and state bits. Set by
    one scatter of the 147 bit positions (3x faster than concatenated ``F.one_hot``s)."""
    cells = views.shape[-3] * views.shape[-2]
    bits = views.long().flatten(-3).unflatten(-1, (cells, 3)) + CELL_OFFSETS  # (..., 49, 3)
    bits = bits + torch.arange(cells).unsqueeze(-1) * ONEHOT_CELL  # each cell's own 20 bits
    out = torch.zeros(*views.shape[:-3], cells * ONEHOT_CELL)
    return out.scatter_(-1, bits.flatten(-2), 1.0)


def encode_views(views: torch.Tensor, encoding: str) -> torch.Tensor:
    """Q's x from views (..., 7, 7, 3): the 147 raw cell values, those values divided by
    their channel's maximum (scaled, each in [0, 1]), or the one-hot bits."""
    if encoding == "onehot":
        return onehot_views(views)
    if encoding == "scaled":
        return (views.float() / CELL_MAX).flatten(-3)
    return views.flatten(-3).float()


def encoded_size(encoding: str) -> int:
    """The width of :func:`encode_views`'s output for one view."""
    return VIEW * VIEW * (ONEHOT_CELL if encoding == "onehot" else 3)

"""Pixel checks shared by the tests that look at rendered frames (imported by name: pytest puts this folder on
``sys.path``)."""

from __future__ import annotations


def reddish(rgb) -> bool:
    """Whether one ``(3,)`` uint8 RGB pixel is clearly red, like the button's cap under the table's light."""
    r, g, b = (int(v) for v in rgb)
    return r > 120 and r > 2 * g and r > 2 * b

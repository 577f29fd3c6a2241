"""Loading the pretrained encoders (BERT, CLIP ViT) with ``from_pretrained``, and the one error
users see when that fails (no network, an id not in the Hugging Face cache, a wrong folder).

:class:`EncoderUnavailable` is an ``OSError`` whose message is one line naming the encoder, what to
download and which option points at a local folder instead; ``robobert train`` prints it and exits
with code 2.
"""

from __future__ import annotations

from typing import Any, Callable


class EncoderUnavailable(OSError):
    """A pretrained encoder could not be loaded; the message says what to download or point to."""


def _first_line(error: BaseException) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


def load_pretrained(load: Callable[[str], Any], reference: str, what: str, option: str) -> Any:
    """``load(reference)`` or :class:`EncoderUnavailable`: ``what`` names the encoder ("text encoder"),
    ``option`` the setting that points it at a folder (e.g. "--text-encoder / policy.text.encoder")."""
    try:
        return load(reference)
    except (OSError, ValueError) as e:
        raise EncoderUnavailable(
            f"could not load the {what} {reference!r} ({_first_line(e)}): download it while online "
            f"(hf download {reference}) or point {option} at a local folder") from e

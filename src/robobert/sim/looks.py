"""Random looks of the play table: its table's texture and tint and its fixtures' body colour.

Not part of the paper or of CALVIN. The scenes A-D differ in how they look as well as in where their fixtures
stand (:mod:`robobert.sim.scenes`); a policy that has seen three looks can take the fourth for a new thing.
:func:`paint` gives a scene a random look (half the time a random procedural texture, else its own with a
random tint, and one random colour for the fixtures' bodies) and gives it its own look back. The parts that
name an object (the button's cap, the switch's knob, the handles, the lights, the blocks) keep their colours,
so the instructions still mean what they say.

Used by the grounding frames (:mod:`robobert.sim.grounding_frames`) and by the recorder, which paints a share
of its units (``robobert collect --random-looks PROB``).
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

TEXTURES = 24  # random table textures per rendering process and scene


def random_texture(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A random procedural table texture ``(size, size, 3) uint8``: waves, checks, stripes or grain of a
    random colour, scale and contrast (none of the scenes' own textures)."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    angle = rng.uniform(0, np.pi)
    u = np.cos(angle) * xx + np.sin(angle) * yy
    contrast = rng.uniform(0.05, 0.3)
    kind = int(rng.integers(4))
    if kind == 0:
        wave = np.sin(rng.uniform(10, 60) * u + rng.uniform(1, 5) * np.sin(rng.uniform(2, 10) * xx))
    elif kind == 1:
        n = int(rng.integers(3, 16))
        wave = np.where(((xx * n).astype(int) + (yy * n).astype(int)) % 2 == 0, 1.0, -1.0)
    elif kind == 2:
        wave = np.where((u * rng.uniform(4, 20)).astype(int) % 2 == 0, 1.0, -1.0)
    else:
        cells = int(rng.choice([8, 16, 32, 64, 128]))
        grain = rng.uniform(-1, 1, (cells, cells))
        wave = np.kron(grain, np.ones((size // cells, size // cells)))
    base = rng.uniform(0.3, 0.9, 3) * 255
    return np.clip(base * (1.0 + contrast * wave)[..., None], 0, 255).astype(np.uint8)


_PAINTED: "weakref.WeakSet[Any]" = weakref.WeakSet()  # envs in a random look now
# env -> (its scene's own texture id, random texture ids); by the env object, since a closed env's client id is reused
_TEXTURES: "weakref.WeakKeyDictionary[Any, tuple[int, list[int]]]" = weakref.WeakKeyDictionary()


def _textures(env: Any, rng: np.random.Generator) -> tuple[int, list[int]]:
    import tempfile

    from PIL import Image

    from robobert.sim.assets import texture_image

    if env not in _TEXTURES:
        ids = []
        with tempfile.TemporaryDirectory(prefix="robobert_tex_") as tmp:
            for i, img in enumerate([texture_image(env.spec)] + [random_texture(rng) for _ in range(TEXTURES)]):
                path = f"{tmp}/t{i}.png"
                Image.fromarray(img).save(path)
                ids.append(env.p.loadTexture(path, physicsClientId=env.client))
        _TEXTURES[env] = (ids[0], ids[1:])
    return _TEXTURES[env]


def paint(env: Any, rng: np.random.Generator | None) -> None:
    """Give ``env``'s table a random look (half the time a random texture, :func:`random_texture`, else its own
    with a random tint) and its fixtures' bodies (the shelf, the drawer's housing, the button's and the
    switch's bases, the lightbulb's post) one random colour; ``rng`` None: the scene's own look. The parts
    that name an object (the button's cap, the switch's knob, the handles, the lights, the blocks) keep
    their colours. An env that shows its own look already is left as it is."""
    if rng is None and env not in _PAINTED:
        return
    p, c, h = env.p, env.client, env.handles
    own, pool = _textures(env, np.random.default_rng([ord(env.spec.name[0]), 7]))  # the same pool in every process
    texture, tint = own, (1.0, 1.0, 1.0, 1.0)
    if rng is not None:
        if rng.random() < 0.5:
            texture = pool[int(rng.integers(len(pool)))]
        else:
            tint = (*rng.uniform(0.45, 1.0, 3), 1.0)
    body = (*env.spec.fixture_rgb, 1.0) if rng is None else (*rng.uniform(0.1, 0.95, 3), 1.0)
    p.changeVisualShape(h.table, -1, textureUniqueId=texture, rgbaColor=tint, physicsClientId=c)
    for uid in (h.shelf, h.drawer, h.button, h.switch, h.lightbulb):
        p.changeVisualShape(uid, -1, rgbaColor=body, physicsClientId=c)
    if rng is None:
        _PAINTED.discard(env)
    else:
        _PAINTED.add(env)


def is_painted(env: Any) -> bool:
    """Whether ``env`` shows a random look (:func:`paint` with a generator), not its scene's own."""
    return env in _PAINTED

"""The scenes' surface colours (synthetic.textures): each pattern, the logo's band, the
busy and handle looks deterministic from their generator."""

from __future__ import annotations

import numpy as np

from affordance_ros.synthetic import textures

S = np.linspace(0.0, 0.999, 50)
V = np.linspace(0.0, 0.999, 50)[::-1].copy()


def test_patterns_alternate_their_two_colours_in_0_1():
    red, blue = (np.array(c, float) / 255 for c in ((255, 0, 0), (0, 0, 255)))
    flat = textures.plain((255, 0, 0))(S, V)
    assert flat.shape == (50, 3) and np.array_equal(flat, np.tile(red, (50, 1)))
    band = textures.stripes((255, 0, 0), (0, 0, 255), 4.0)(S, V)
    even = np.floor(S * 4) % 2 == 0
    assert even.any() and not even.all()
    assert (band[even] == red).all() and (band[~even] == blue).all()
    across = textures.stripes((255, 0, 0), (0, 0, 255), 4.0, along_s=False)(S, V)
    np.testing.assert_array_equal(across, band[::-1])   # V is S reversed
    checks = textures.checker((255, 0, 0), (0, 0, 255), 3.0)(S, S)
    assert np.array_equal(checks, np.tile(red, (50, 1)))   # the diagonal: s and t agree
    spots = textures.dots((255, 0, 0), (0, 0, 255), 5.0)(np.array([0.1, 0.0]),
                                                          np.array([0.1, 0.0]))
    np.testing.assert_array_equal(spots, [blue, red])   # a dot's centre, between dots
    grain = textures.wood((150, 100, 60), seed=3)(S, V)
    assert grain.min() >= 0 and grain.max() <= 1
    np.testing.assert_array_equal(grain, textures.wood((150, 100, 60), seed=3)(S, V))
    assert not np.array_equal(grain, textures.wood((150, 100, 60), seed=4)(S, V))


def test_a_logo_inks_only_its_band():
    base = textures.plain((200, 200, 200))
    printed = textures.logo(base, "ACME", (10, 10, 10), (0.3, 0.7, 0.25, 0.75))
    s, t = np.meshgrid(np.linspace(0, 0.999, 80), np.linspace(0, 0.999, 80))
    s, t = s.ravel(), t.ravel()
    out = printed(s, t)
    inside = (s >= 0.3) & (s < 0.7) & (t >= 0.25) & (t < 0.75)
    np.testing.assert_array_equal(out[~inside], base(s[~inside], t[~inside]))
    assert (out[inside] < base(s[inside], t[inside])).any()   # some ink in the band


def test_the_looks_follow_their_generator():
    def looks(seed: int) -> list[np.ndarray]:
        rng = np.random.default_rng(seed)
        return [textures.busy(rng)(S, V), textures.handle_look(rng)(S, V)]

    for a, b in zip(looks(1), looks(1), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not all(np.array_equal(a, b) for a, b in zip(looks(1), looks(2), strict=True))

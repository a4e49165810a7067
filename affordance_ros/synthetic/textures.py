"""The surface colours of the synthetic scenes (:mod:`.scenes`): albedo functions of a
part's surface coordinates, from plain and wood grain to the loud stripes, checks, dots and
printed brand logos that the non-graspable parts wear (so a scorer that likes texture is
pulled away from the handles). Drawn here, deterministic from their arguments."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

Albedo = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (s, t) -> (N, 3) in [0, 1]


def _rgb(colour) -> np.ndarray:
    return np.asarray(colour, dtype=np.float64) / 255.0


def plain(colour) -> Albedo:
    col = _rgb(colour)
    return lambda s, v: np.broadcast_to(col, (len(s), 3)).copy()


def wood(colour, rings: float = 9.0, seed: int = 0) -> Albedo:
    """Grain along s: a calm texture for wooden handles."""
    col = _rgb(colour)
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, 3)

    def albedo(s: np.ndarray, v: np.ndarray) -> np.ndarray:
        grain = np.sin(rings * 2 * np.pi * v + 1.5 * np.sin(6 * s + phase[0]) + phase[1])
        return col * (0.88 + 0.12 * grain)[:, None]

    return albedo


def stripes(c1, c2, count: float, along_s: bool = True) -> Albedo:
    a, b = _rgb(c1), _rgb(c2)

    def albedo(s: np.ndarray, v: np.ndarray) -> np.ndarray:
        x = s if along_s else v
        return np.where((np.floor(x * count) % 2 == 0)[:, None], a, b)

    return albedo


def checker(c1, c2, count: float) -> Albedo:
    a, b = _rgb(c1), _rgb(c2)

    def albedo(s: np.ndarray, v: np.ndarray) -> np.ndarray:
        odd = (np.floor(s * count) + np.floor(v * count)) % 2 == 0
        return np.where(odd[:, None], a, b)

    return albedo


def dots(background, dot, count: float) -> Albedo:
    bg, fg = _rgb(background), _rgb(dot)

    def albedo(s: np.ndarray, v: np.ndarray) -> np.ndarray:
        fs, fv = np.mod(s * count, 1.0) - 0.5, np.mod(v * count, 1.0) - 0.5
        return np.where((fs ** 2 + fv ** 2 < 0.09)[:, None], fg, bg)

    return albedo


def logo(base: Albedo, text: str, ink, band: tuple[float, float, float, float]) -> Albedo:
    """Print ``text`` (and a ring mark) over ``base`` inside band = (s0, s1, v0, v1)."""
    tex = np.zeros((48, 48 * max(2, len(text)) // 2 + 48), np.uint8)
    cv2.circle(tex, (24, 24), 18, 255, 4, cv2.LINE_AA)
    cv2.circle(tex, (24, 24), 7, 255, -1, cv2.LINE_AA)
    cv2.putText(tex, text, (50, 36), cv2.FONT_HERSHEY_DUPLEX, 1.1, 255, 2, cv2.LINE_AA)
    tex = tex.astype(np.float64) / 255.0
    col = _rgb(ink)
    s0, s1, v0, v1 = band

    def albedo(s: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = base(s, v)
        ls, lv = (s - s0) / (s1 - s0), (v - v0) / (v1 - v0)
        inside = (ls >= 0) & (ls < 1) & (lv >= 0) & (lv < 1)
        ix = np.clip((ls * tex.shape[1]).astype(int), 0, tex.shape[1] - 1)
        iy = np.clip((lv * tex.shape[0]).astype(int), 0, tex.shape[0] - 1)
        ink_w = np.where(inside, tex[iy, ix], 0.0)[:, None]
        return out * (1 - ink_w) + col * ink_w

    return albedo


#: Printed on the busy parts; their loud colours; the calm colours of handles (and glass).
BRANDS = ("ACME", "KOCH", "NOVA", "ZEN", "BRIO", "OLA", "VOLT", "MIRA")
BRIGHT = [(214, 40, 40), (247, 127, 0), (252, 191, 73), (42, 157, 143), (38, 70, 83),
           (131, 56, 236), (58, 134, 255), (255, 0, 110), (6, 214, 160), (17, 138, 178)]
HANDLE = [(40, 40, 42), (150, 100, 60), (120, 75, 40), (25, 60, 110), (170, 35, 35),
           (30, 30, 30)]


def busy(rng: np.random.Generator) -> Albedo:
    """A random loud texture with a brand logo: what the non-graspable parts wear."""
    c1, c2 = (BRIGHT[i] for i in rng.choice(len(BRIGHT), 2, replace=False))
    kind = int(rng.integers(3))
    base = (stripes(c1, c2, float(rng.integers(6, 14)), along_s=bool(rng.integers(2)))
            if kind == 0 else checker(c1, c2, float(rng.integers(5, 10)))
            if kind == 1 else dots(c1, c2, float(rng.integers(5, 9))))
    ink = (255, 255, 255) if rng.random() < 0.5 else (10, 10, 10)
    return logo(base, str(rng.choice(BRANDS)), ink, (0.3, 0.7, 0.25, 0.75))


def handle_look(rng: np.random.Generator) -> Albedo:
    colour = HANDLE[int(rng.integers(len(HANDLE)))]
    return wood(colour, seed=int(rng.integers(1 << 30))) if rng.random() < 0.5 else plain(colour)

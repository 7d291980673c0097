"""The scoop's dish: a thin floor with back and side walls, open at its front (+x). The Scoop task's free scoop and
Z1's scoop tool are both built around it."""

from __future__ import annotations

DISH = (0.04, 0.035, 0.0015)  # half extents of the dish floor, metres
DISH_WALL = 0.025  # height of its back and side walls, metres


def dish_geoms(prefix: str) -> str:
    """The dish (thin floor, back and side walls; open front) in a frame at the floor's bottom centre, x forward."""
    dx, dy, dz = DISH
    h = DISH_WALL / 2
    t = 0.0015
    metal = 'density="3000" rgba="0.3 0.55 0.8 1" condim="4" friction="0.6 0.01 0.001"'
    return (
        f'<geom name="{prefix}_floor" type="box" pos="0 0 {dz}" size="{dx} {dy} {dz}" {metal}/>'
        f'<geom name="{prefix}_back" type="box" pos="{-dx - t} 0 {h}" size="{t} {dy + 2 * t} {h}" {metal}/>'
        f'<geom name="{prefix}_left" type="box" pos="0 {dy + t} {h}" size="{dx} {t} {h}" {metal}/>'
        f'<geom name="{prefix}_right" type="box" pos="0 {-dy - t} {h}" size="{dx} {t} {h}" {metal}/>'
    )

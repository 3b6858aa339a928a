"""The catalogue of simulated surgical fields: tissue terrain, injection points, lighting.

A scene is a height field of tissue (mm, z up against gravity) over a rectangle of the
cavity floor, with named injection points where a ruptured vessel (or the paper's syringe)
releases blood, and the look of the view (light, stains, instruments). `cavity` is the
paper's suction phantom as ClearField first built it (a bowl), `paper-phantom` the phantom
as the paper's text describes it (Sec. V-B, Fig. 4: docs/simulator.md, "The paper's
phantom", gives every parameter's source); the six detection scenes echo its Fig. 3.

Coordinates: a terrain is sampled on cells (row, col) of `cell_mm`; world x runs along
columns, y along rows, both in mm from the top-left corner of the field.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim.appearance import band_noise
from sim.fluid import FluidParams

__all__ = ["DETECTION_SCENES", "SCENES", "Injection", "Instrument", "Lighting", "PhantomShape",
           "Scene", "build_terrain", "get_scene", "paper_phantom"]


@dataclass(frozen=True)
class Injection:
    """Where and how fast blood enters: a point on the field floor."""

    xy_mm: tuple[float, float]  # (x, y) on the field
    rate_ml_s: float = 2.5  # the paper's syringe: roughly 50 mL in 20 s
    total_ml: float = 50.0  # Sec. IV-D: "roughly 50 mL of liquid is injected"
    radius_mm: float = 1.5  # the opening the blood wells up from


@dataclass(frozen=True)
class Instrument:
    """A static metal instrument lying in view: shaft segments (x0, y0, x1, y1, radius) in mm."""

    segments: tuple[tuple[float, float, float, float, float], ...]


@dataclass(frozen=True)
class Lighting:
    """The scope's light and sensor."""

    exposure: float = 1.0  # overall brightness
    falloff: float = 1.4  # vignetting, in half-diagonals (smaller: darker corners)
    noise_sigma: float = 2.5  # sensor noise, grey levels
    flicker: float = 1.0  # scale of the auto-exposure flicker
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # gains on B, G, R


@dataclass(frozen=True)
class Scene:
    """One simulated field. `terrain` builds the (rows, cols) height map from a seeded rng."""

    name: str
    description: str
    terrain: Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]
    injections: dict[str, Injection]
    size_mm: tuple[float, float] = (120.0, 90.0)  # (width x, height y) of the field
    cell_mm: float = 0.75
    lighting: Lighting = field(default_factory=Lighting)
    stains: tuple[int, int] = (3, 6)  # dried stains (on the blood's path, elsewhere)
    instruments: tuple[Instrument, ...] = ()
    camera_height_mm: float = 100.0  # scope tip above the field's z = 0
    # The blood's hue: 0 the simulator's own, towards +1 bright (oxygenated, arterial),
    # towards -1 dark (venous); it scales the red channel's absorption and scatter.
    blood_tone: float = 0.0
    # The liquid (its cell size is the scene's); None: blood's, sim.fluid.FluidParams().
    liquid: FluidParams | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the terrain grid."""
        return round(self.size_mm[1] / self.cell_mm), round(self.size_mm[0] / self.cell_mm)

    def injection(self, name: str | None = None) -> Injection:
        """The named injection point (None: the scene's first); ValueError names the valid ones."""
        if name is None:
            return next(iter(self.injections.values()))
        if name not in self.injections:
            raise ValueError(f"scene {self.name!r} has no injection point {name!r}; "
                             f"choose one of: {', '.join(self.injections)}")
        return self.injections[name]


def _gauss(x, y, x0, y0, sx, sy=None):
    sy = sx if sy is None else sy
    return np.exp(-(((x - x0) / sx) ** 2 + ((y - y0) / sy) ** 2) / 2)


def _walls(x, y, size, height_mm=25.0, width_mm=6.0):
    """Steep walls at the field's border: a closed cavity, nothing flows out."""
    d = np.minimum.reduce([x, y, size[0] - x, size[1] - y])
    return height_mm * np.clip(1.0 - d / width_mm, 0.0, 1.0) ** 2


def _groove(x, y, path, depth_mm, width_mm):
    """A channel of Gaussian section along a polyline path [(x, y), ...] in mm."""
    dist = np.full(x.shape, np.inf)
    for (x0, y0), (x1, y1) in zip(path[:-1], path[1:], strict=True):
        dx, dy = x1 - x0, y1 - y0
        t = np.clip(((x - x0) * dx + (y - y0) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
        dist = np.minimum(dist, np.hypot(x - (x0 + t * dx), y - (y0 + t * dy)))
    return -depth_mm * np.exp(-((dist / width_mm) ** 2))


def _roughness(rng, shape, amplitude_mm=0.25):
    return amplitude_mm * band_noise(rng, shape, [6.0, 2.0], [1.0, 0.4])


def _cavity(x, y, rng):
    # A bowl whose floor is lowest towards the bottom-left (the paper's observation),
    # with a dimple beside the bottom-left injection point where liquid pools.
    bowl = 18.0 * (((x - 55.0) / 62.0) ** 2 + ((y - 50.0) / 48.0) ** 2)
    return bowl - 2.5 * _gauss(x, y, 30.0, 66.0, 9.0) + _walls(x, y, (120, 90))


def _channel(x, y, rng):
    slope = 0.22 * (120.0 - x)  # falls towards +x
    return slope + _groove(x, y, [(10, 20), (45, 38), (80, 42), (115, 70)], 4.0, 6.0) \
        + _walls(x, y, (120, 90))


def _slope_pool(x, y, rng):
    slope = 0.25 * (90.0 - y)
    basin = -8.0 * _gauss(x, y, 68.0, 66.0, 20.0, 13.0)
    return slope + basin + _groove(x, y, [(40, 6), (52, 30), (66, 58)], 2.5, 5.0) \
        + _walls(x, y, (120, 90))


def _branching(x, y, rng):
    slope = 0.24 * (90.0 - y)
    trunk = _groove(x, y, [(60, 5), (60, 32)], 3.5, 5.0)
    left = _groove(x, y, [(60, 32), (38, 60), (26, 86)], 3.0, 4.5)
    right = _groove(x, y, [(60, 32), (82, 58), (96, 86)], 3.0, 4.5)
    mid = _groove(x, y, [(60, 32), (62, 86)], 2.2, 3.5)
    return slope + np.minimum.reduce([trunk, left, right, mid]) + _walls(x, y, (120, 90))


def _shallow(x, y, rng):
    # Nearly flat and gently tilted: the blood spreads as a wide, thin, slow sheet.
    return 0.04 * (120.0 - x) + 0.03 * (90.0 - y) + _walls(x, y, (120, 90))


def _stained(x, y, rng):
    slope = 0.2 * (90.0 - y)
    return slope + _groove(x, y, [(20, 8), (50, 40), (70, 50), (100, 84)], 3.5, 7.0) \
        + _walls(x, y, (120, 90))


def _dim(x, y, rng):
    slope = 0.22 * (120.0 - x)
    return slope + _groove(x, y, [(12, 60), (50, 52), (85, 30), (114, 22)], 3.5, 6.0) \
        + _walls(x, y, (120, 90))


# The paper's phantom (Sec. V-B, "Automated Suction in Cavity"). Its Fig. 4 is not in the
# text ClearField has, so neither its shape nor its arrows are read from it. Every value's
# source, and each chosen value's measured effect: docs/simulator.md, "The paper's phantom".
@dataclass(frozen=True)
class PhantomShape:
    """The silicone mold's cavity: a floor inside a rim, tilted down to the bottom-left."""

    floor_mm: tuple[float, float, float, float] = (14.0, 12.0, 106.0, 78.0)  # x0, y0, x1, y1
    rim_mm: float = 12.0  # the mold's rim above the floor's lowest corner (chosen)
    wall_run_mm: float = 9.0  # the wall's horizontal run, rounded like a cast (chosen)
    # "slightly lower with respect to gravity than the rest of the cavity" (Sec. V-B): the
    # bottom-left corner lowest; how much is not stated: the top-right corner of the floor
    # lies tilt_mm above it, the other two half that (chosen).
    tilt_mm: float = 3.0
    inlet_mm: float = 8.0  # the tubing's end, this far in from each floor corner (chosen)


# "water with red coloring dye is drained into the cavity" (Sec. V-B): water at 20 C.
WATER = FluidParams(viscosity_mm2_s=1.0)
# Water does not wet silicone: its edge stands a puddle's thickness 2 l_c sin(theta / 2) high
# before it advances over dry silicone (l_c = 2.7 mm, water's capillary length; theta =
# 110 deg, its advancing contact angle on PDMS): 4.4 mm. Pinned cell by cell on the 0.75 mm
# grid, the edge advances as a staircase, unlike a puddle's smooth rim, so the shipped
# phantom leaves it out; `python -m bench phantom` measures what it would change.
WATER_ON_SILICONE = FluidParams(viscosity_mm2_s=1.0, front_mm=4.4)


def _phantom_terrain(shape: PhantomShape):
    x0, y0, x1, y1 = shape.floor_mm

    def terrain(x, y, rng):
        # The floor: a plane, 0 at its bottom-left corner (x0, y1), tilt_mm at the top-right.
        u = np.clip((x - x0) / (x1 - x0), 0.0, 1.0)
        v = np.clip((y1 - y) / (y1 - y0), 0.0, 1.0)
        floor = 0.5 * shape.tilt_mm * (u + v)
        # The wall: from the floor's edge up to the rim over wall_run_mm, smoothstep-rounded.
        out = np.hypot(np.maximum(np.maximum(x0 - x, x - x1), 0.0),
                       np.maximum(np.maximum(y0 - y, y - y1), 0.0))
        t = np.clip(out / shape.wall_run_mm, 0.0, 1.0)
        return floor + shape.rim_mm * t * t * (3.0 - 2.0 * t)

    return terrain


def paper_phantom(shape: PhantomShape = PhantomShape(), name: str = "paper-phantom") -> Scene:
    """The paper's suction phantom as its text describes it (docs/simulator.md)."""
    x0, y0, x1, y1 = shape.floor_mm
    d = shape.inlet_mm
    inlets = {"top-left": (x0 + d, y0 + d), "top-right": (x1 - d, y0 + d),
              "bottom-left": (x0 + d, y1 - d), "bottom-right": (x1 - d, y1 - d)}
    return Scene(name, "the paper's phantom from its text: a silicone mold's cavity, its floor "
                 "tilted slightly down to the bottom-left, dyed water fed by tubing at four "
                 "points", _phantom_terrain(shape),
                 {point: Injection(xy) for point, xy in inlets.items()},
                 stains=(0, 0), liquid=WATER)


_CORNERS = {"top-left": (22.0, 18.0), "top-right": (98.0, 18.0),
            "bottom-left": (22.0, 72.0), "bottom-right": (98.0, 72.0)}

SCENES: dict[str, Scene] = {s.name: s for s in (
    Scene("cavity", "the suction phantom: a bowl with four injection points, lowest near the "
          "bottom-left", _cavity, {k: Injection(v) for k, v in _CORNERS.items()}),
    Scene("channel", "one stream running down a groove across the view", _channel,
          {"source": Injection((12.0, 21.0))}),
    Scene("slope-pool", "a stream down a slope into a pool", _slope_pool,
          {"source": Injection((40.0, 8.0))}),
    Scene("branching", "a stream that splits into three branches", _branching,
          {"source": Injection((60.0, 7.0))}),
    Scene("shallow-spread", "a wide, thin, slow sheet on nearly flat tissue", _shallow,
          {"source": Injection((30.0, 25.0))}),
    Scene("stains", "a stream through many old blood-red stains", _stained,
          {"source": Injection((20.0, 10.0))}, stains=(8, 14)),
    Scene("dim-clamp", "poor light and a reflective static clamp beside the stream", _dim,
          {"source": Injection((14.0, 60.0))},
          lighting=Lighting(exposure=0.55, falloff=0.9, noise_sigma=3.0),
          instruments=(Instrument(((110.0, 100.0, 62.0, 42.0, 5.5), (62.0, 42.0, 50.0, 22.0, 2.2),
                                   (62.0, 42.0, 44.0, 30.0, 2.2))),)),
    paper_phantom(),
)}

DETECTION_SCENES: tuple[str, ...] = ("channel", "slope-pool", "branching", "shallow-spread",
                                     "stains", "dim-clamp")


def get_scene(name: str) -> Scene:
    """The named scene; ValueError lists the valid names."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; choose one of: {', '.join(SCENES)}")
    return SCENES[name]


def build_terrain(scene: Scene, seed: int = 0) -> np.ndarray:
    """The scene's tissue height map, float64 (rows, cols) in mm, z up; deterministic per seed."""
    rows, cols = scene.shape
    y, x = (np.mgrid[0:rows, 0:cols] + 0.5) * scene.cell_mm
    rng = np.random.default_rng([seed, 17])
    return (scene.terrain(x, y, rng) + _roughness(rng, (rows, cols))).astype(np.float64)

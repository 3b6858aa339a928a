"""Height-field shallow-water model of blood flowing over tissue (virtual-pipe method).

Each cell holds a blood depth (mm) over a fixed tissue surface (mm, higher = up against
gravity), joined to its 4 neighbours by virtual pipes (O'Brien & Hodgins 1995; Mei et al.
2007) that carry outflow fluxes (mm^3/s, >= 0). Sources add blood (mL/s, up to a total in
mL), sinks (the suction tip) remove it; volume is conserved to float64 rounding, and the
grid border is a wall (closed cavity). `step` sub-steps under a derived stability bound.
The method, its departures from Mei et al. for thin films and the bound:
docs/simulator.md.

Coordinates are (row, col) cells; velocities are (row, col) components in mm/s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

ML_PER_MM3 = 1e-3
_SAFETY = 0.85  # fraction of the derived stability bound used as the sub-step
_DEFAULT_MAX_DT_S = _SAFETY * math.sqrt(1.0 / (4.0 * 9810.0))  # 4.29 ms for the defaults
_MAX_SUBSTEPS = 1_000_000  # per step() call; beyond it the caller should loop
_WET_MM = 1e-3  # depth floor of the film drag; shallower cells report zero velocity
_TINY = 1e-30  # fluxes (mm^3/s) and depths (mm) below this are flushed to 0 after each step()


def _finite(name: str, value: float, *, positive: bool = False) -> float:
    """``value`` as float; ValueError unless it is a finite number >= 0 (> 0 if ``positive``)."""
    v = float(value) if isinstance(value, int | float | np.number) else math.nan
    if not math.isfinite(v) or v < 0 or (positive and v == 0) or isinstance(value, bool):
        need = "> 0" if positive else ">= 0"
        raise ValueError(f"{name} must be a finite number {need}, got {value!r}")
    return v


def _cell(name: str, cell: tuple[int, int]) -> None:
    """ValueError unless ``cell`` is a (row, col) pair of integers."""
    ok = isinstance(cell, tuple) and len(cell) == 2
    if not ok or any(isinstance(v, bool) or not isinstance(v, int | np.integer) for v in cell):
        raise ValueError(f"{name} must be a (row, col) tuple of integers, got {cell!r}")


@dataclass(frozen=True)
class FluidParams:
    """Physical and numerical constants of the blood model.

    Attributes:
        cell_mm: Grid spacing (mm), the same along rows and columns.
        gravity_mm_s2: Gravitational acceleration (mm/s^2) along -terrain.
        pipe_length_mm: Virtual pipe length (mm); None means ``cell_mm``. Longer pipes slow the
            waves (speed ``sqrt(g * cell_mm**2 / pipe_length_mm)``) and relax the time step.
        damping_per_s: Depth-independent drag rate (1/s) on the fluxes, implicit (stable for any
            value); 0 is allowed. 5/s critically damps the sloshing mode of a ~12 cm basin
            (omega = pi c / L, c = 99 mm/s), so cavity-sized pools settle within ~2 s; it also
            stands in for the extra friction of unsteady flow that the laminar term misses.
        max_dt_s: Largest internal sub-step (s). ``step()`` also never exceeds 0.85 of the
            derived bound ``sqrt(pipe_length_mm / (4 g))`` (``substep_s``), so any spacing stays
            stable; the default equals that cap for 1 mm cells (4.29 ms).
        viscosity_mm2_s: Kinematic viscosity (mm^2/s) for the laminar film drag
            ``3 nu / depth^2`` (depths floored at 1e-3 mm). Blood (3.5 mPa s / 1.06 g/mL)
            is ~3.3; the paper's dyed water 1.0; 0 turns it off.
        front_mm: How high a liquid's edge must stand over dry ground before it wets it (mm):
            a puddle's thickness ``2 l_c sin(theta / 2)``, ``l_c = sqrt(gamma / (rho g))``
            the capillary length and theta the contact angle (de Gennes, Brochard-Wyart and
            Quere, "Capillarity and Wetting Phenomena", 2004, ch. 2). Blood on wet tissue
            wets it: 0, no pinning (the default). Dry ground: depth under ``dry_mm``.
        dry_mm: Depth under which a cell counts as dry for ``front_mm`` (mm).
    """

    cell_mm: float = 1.0
    gravity_mm_s2: float = 9810.0
    pipe_length_mm: float | None = None
    damping_per_s: float = 5.0
    max_dt_s: float = _DEFAULT_MAX_DT_S
    viscosity_mm2_s: float = 3.3
    front_mm: float = 0.0
    dry_mm: float = 0.01

    def __post_init__(self) -> None:
        for name in ("cell_mm", "gravity_mm_s2", "max_dt_s", "pipe_length_mm"):
            if getattr(self, name) is not None:
                _finite(f"FluidParams.{name}", getattr(self, name), positive=True)
        _finite("FluidParams.damping_per_s", self.damping_per_s)
        _finite("FluidParams.viscosity_mm2_s", self.viscosity_mm2_s)
        _finite("FluidParams.front_mm", self.front_mm)
        _finite("FluidParams.dry_mm", self.dry_mm)

    @property
    def pipe_mm(self) -> float:
        """Pipe length used (mm)."""
        return float(self.cell_mm if self.pipe_length_mm is None else self.pipe_length_mm)

    @property
    def stability_bound_s(self) -> float:
        """Derived linear stability limit ``sqrt(l / (4 g))`` of one sub-step (s)."""
        return math.sqrt(self.pipe_mm / (4.0 * self.gravity_mm_s2))

    @property
    def substep_s(self) -> float:
        """Largest sub-step ``step()`` takes (s): max_dt_s, capped at 0.85 of the bound."""
        return min(float(self.max_dt_s), _SAFETY * self.stability_bound_s)

    @property
    def wave_speed_mm_s(self) -> float:
        """Fastest surface wave in the model (mm/s), reached at depths >= cell_mm."""
        return math.sqrt(self.gravity_mm_s2 * self.cell_mm**2 / self.pipe_mm)


@dataclass(frozen=True)
class Source:
    """A bleeding point: injects ``rate_ml_s`` over a disc from ``start_s`` until ``total_ml``.

    ``cell`` is the (row, col) centre; cells within ``radius_cells`` of it (0 = the centre only)
    get equal shares. Rates, volumes, radius and ``start_s`` (absolute sim time) are >= 0.
    """

    cell: tuple[int, int]
    rate_ml_s: float
    total_ml: float
    radius_cells: float = 1.5
    start_s: float = 0.0

    def __post_init__(self) -> None:
        _cell("Source.cell", self.cell)
        for name in ("rate_ml_s", "total_ml", "radius_cells", "start_s"):
            _finite(f"Source.{name}", getattr(self, name))


@dataclass(frozen=True)
class Sink:
    """The suction tip: removes up to ``max_rate_ml_s`` from a disc, proportionally per cell.

    ``cell`` is the (row, col) centre, ``radius_cells`` >= 0, ``max_rate_ml_s`` >= 0 (mL/s).
    """

    cell: tuple[int, int]
    radius_cells: float
    max_rate_ml_s: float

    def __post_init__(self) -> None:
        _cell("Sink.cell", self.cell)
        for name in ("radius_cells", "max_rate_ml_s"):
            _finite(f"Sink.{name}", getattr(self, name))


class FluidSim:
    """Blood depth over a fixed tissue surface in a closed cavity.

    Args:
        terrain_mm: (H, W) float tissue surface height (mm); copied as float64.
        params: Physical and numerical constants.
        sources: Bleeding points (more can be added with ``add_source``).

    Attributes:
        time_s: Simulated time (s).
        removed_ml: Volume taken by sinks so far (mL).
        lost_ml: Volume that left the grid (mL); always 0 (the border is a wall).

    Raises:
        ValueError: If the terrain is not a non-empty 2-D finite float array, or a source lies
            outside the grid.
    """

    def __init__(
        self,
        terrain_mm: np.ndarray,
        params: FluidParams = FluidParams(),
        sources: Sequence[Source] = (),
    ) -> None:
        t = np.asarray(terrain_mm)
        if t.ndim != 2 or t.size == 0 or not np.issubdtype(t.dtype, np.floating):
            raise ValueError(f"terrain_mm must be a non-empty (H, W) float array in mm, got shape "
                             f"{t.shape} dtype {t.dtype}; convert with np.asarray(x, np.float64)")
        if not np.isfinite(t).all():
            raise ValueError("terrain_mm contains NaN or inf; fill the holes before simulating")
        if not isinstance(params, FluidParams):
            raise ValueError(f"params must be a FluidParams, got {type(params).__name__}")
        self.params = params
        self._terrain = t.astype(np.float64, copy=True)
        self._depth = np.zeros_like(self._terrain)
        self._flux = np.zeros((4,) + t.shape, np.float64)  # out to up, down, left, right
        self._area_mm2 = params.cell_mm**2
        self._accel_per_mm = params.gravity_mm_s2 * params.cell_mm / params.pipe_mm
        self._work = np.empty((7, t.size))  # scratch rows for _substep
        self.time_s = self.removed_ml = self.lost_ml = self._initial_ml = 0.0
        self._sources: list[Source] = []
        self._src_cells: list[np.ndarray] = []
        self._src_done_ml: list[float] = []
        for s in sources:
            self.add_source(s)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the grid (cells)."""
        return self._terrain.shape

    def _disc(self, name: str, cell: tuple[int, int], radius: float) -> tuple:
        """(row slice, col slice, bool mask) of the disc around ``cell``, clipped to the grid."""
        h, w = self.shape
        r0, c0 = cell
        if not (0 <= r0 < h and 0 <= c0 < w):
            raise ValueError(f"{name} cell {cell} is outside the {h}x{w} grid (row, col)")
        k = int(math.floor(radius))
        rs = slice(max(r0 - k, 0), min(r0 + k + 1, h))
        cs = slice(max(c0 - k, 0), min(c0 + k + 1, w))
        rr, cc = np.ogrid[rs, cs]
        return rs, cs, (rr - r0) ** 2 + (cc - c0) ** 2 <= radius**2

    def add_source(self, source: Source) -> None:
        """Start tracking another bleeding point (its ``start_s`` is absolute sim time)."""
        if not isinstance(source, Source):
            raise ValueError(f"sources must be Source objects, got {type(source).__name__}")
        rs, cs, mask = self._disc("Source", source.cell, source.radius_cells)
        rows, cols = np.nonzero(mask)
        self._src_cells.append(np.ravel_multi_index((rows + rs.start, cols + cs.start), self.shape))
        self._sources.append(source)
        self._src_done_ml.append(0.0)

    def add_depth(self, depth_mm: np.ndarray) -> None:
        """Add blood instantly (e.g. a pre-existing pool); counted in ``injected_ml``.

        Args:
            depth_mm: (H, W) finite, non-negative depth to add (mm).
        """
        d = np.asarray(depth_mm, np.float64)
        if d.shape != self.shape or not np.isfinite(d).all() or (d < 0).any():
            raise ValueError(f"depth_mm must be a finite, non-negative {self.shape} array")
        self._depth += d
        self._initial_ml += float(d.sum()) * self._area_mm2 * ML_PER_MM3

    @property
    def depth_mm(self) -> np.ndarray:
        """(H, W) float64 blood depth (mm), >= 0; a copy."""
        return self._depth.copy()

    def depth_at(self, row: int, col: int) -> float:
        """Blood depth (mm) of one cell, without copying the grid."""
        return float(self._depth[row, col])

    @property
    def terrain_mm(self) -> np.ndarray:
        """(H, W) float64 tissue height (mm); a copy."""
        return self._terrain.copy()

    @property
    def sources(self) -> tuple[Source, ...]:
        """The bleeding points, in the order added."""
        return tuple(self._sources)

    @property
    def surface_mm(self) -> np.ndarray:
        """(H, W) float64 terrain + depth (mm)."""
        return self._terrain + self._depth

    @property
    def injected_ml(self) -> float:
        """Volume injected so far by sources and ``add_depth`` (mL)."""
        return self._initial_ml + math.fsum(self._src_done_ml)

    @property
    def present_ml(self) -> float:
        """Volume on the grid now (mL): depth sum * cell area * ML_PER_MM3."""
        return float(self._depth.sum()) * self._area_mm2 * ML_PER_MM3

    def volume_error_ml(self) -> float:
        """injected - present - removed - lost (mL); 0 up to float rounding."""
        return self.injected_ml - self.present_ml - self.removed_ml - self.lost_ml

    def velocity_mm_s(self) -> np.ndarray:
        """(H, W, 2) float64 depth-averaged velocity (row, col) in mm/s from the last fluxes.

        Net flux through each face, averaged over a cell's two faces per axis, divided by the
        flow cross-section ``depth * cell_mm``; cells shallower than 1e-3 mm report 0.
        """
        f = self._flux
        v = np.zeros(self.shape + (2,))
        face_r = f[1, :-1] - f[0, 1:]  # +row flux through the face below each cell
        face_c = f[3, :, :-1] - f[2, :, 1:]
        v[:-1, :, 0] += face_r
        v[1:, :, 0] += face_r
        v[:, :-1, 1] += face_c
        v[:, 1:, 1] += face_c
        wet = self._depth > _WET_MM
        v[wet] /= (2.0 * self._depth[wet] * self.params.cell_mm)[:, None]
        v[~wet] = 0.0
        return v

    def step(self, dt_s: float, sinks: Sequence[Sink] = ()) -> None:
        """Advance ``dt_s`` seconds in equal sub-steps no longer than ``params.substep_s``.

        Args:
            dt_s: Time to advance (s), finite and > 0.
            sinks: Suction tips active (and fixed) for this whole call.

        Raises:
            ValueError: On a bad dt_s, a sink outside the grid, or more than 1e6 sub-steps.
        """
        dt = _finite("dt_s", dt_s, positive=True)
        n = max(1, math.ceil(dt / self.params.substep_s - 1e-9))
        if n > _MAX_SUBSTEPS:
            raise ValueError(f"dt_s={dt_s} needs {n} sub-steps; call step() with smaller dt_s")
        prepared = []
        for s in sinks:
            if not isinstance(s, Sink):
                raise ValueError(f"sinks must be Sink objects, got {type(s).__name__}")
            prepared.append((*self._disc("Sink", s.cell, s.radius_cells), s.max_rate_ml_s))
        t0, sub = self.time_s, dt / n
        for i in range(n):
            self._substep(t0 + i * sub, sub, prepared)
        self.time_s = t0 + dt
        # Flush decaying fluxes and drained films before they turn subnormal (slow arithmetic);
        # this drops < 1e-30 mm of depth per cell.
        self._flux[self._flux < _TINY] = 0.0
        self._depth[self._depth < _TINY] = 0.0

    def _substep(self, t: float, dt: float, sinks: list) -> None:
        """One explicit pipe-model update over [t, t + dt]: inject, flow, suck."""
        d, f, area = self._depth, self._flux, self._area_mm2
        for k, src in enumerate(self._sources):
            rest = src.total_ml - self._src_done_ml[k]
            active = min(dt, t + dt - src.start_s)
            if rest <= 0.0 or active <= 0.0 or src.rate_ml_s == 0.0:
                continue
            amount = src.rate_ml_s * active
            if amount >= rest:
                amount, self._src_done_ml[k] = rest, src.total_ml  # exact stop at total_ml
            else:
                self._src_done_ml[k] += amount
            cells = self._src_cells[k]
            d.flat[cells] += amount / (ML_PER_MM3 * area * cells.size)

        # Flat row-major views (row neighbours W apart, column neighbours 1 apart) and
        # preallocated buffers: fresh 150 kB temporaries cost more than the arithmetic.
        n, w, prm = d.size, self.shape[1], self.params
        flat_d, f4 = d.reshape(-1), f.reshape(4, -1)
        up, down, left, right = f4
        h, gain, drop, tmp, drag, out, scale = self._work
        np.add(self._terrain.reshape(-1), flat_d, out=h)
        np.minimum(flat_d, prm.cell_mm, out=gain)  # pipe cross-section cell * min(depth, cell)
        gain *= dt * self._accel_per_mm  # dt * g * A / l: mm^3/s gained per mm of head
        pinned = prm.front_mm > 0.0
        if pinned:
            dry = flat_d < prm.dry_mm
            terrain = self._terrain.reshape(-1)
        for off, fwd, back in ((w, down, up), (1, right, left)):
            dh, t = drop[: n - off], tmp[: n - off]
            np.subtract(h[:-off], h[off:], out=dh)  # > 0 where a cell stands above its neighbour
            fwd[:-off] += np.multiply(gain[:-off], dh, out=t)
            back[off:] -= np.multiply(gain[off:], dh, out=t)
            if pinned:  # no pipe into dry ground from an edge lower than front_mm over it
                fwd[:-off][dry[off:] & (h[:-off] - terrain[off:] < prm.front_mm)] = 0.0
                back[off:][dry[:-off] & (h[off:] - terrain[:-off] < prm.front_mm)] = 0.0
        right[w - 1 :: w] = 0.0  # walls: no pipe across the left/right border
        left[::w] = 0.0
        np.maximum(f, 0.0, out=f)

        # Implicit drag 1 / (1 + dt (k0 + 3 nu / d^2)) = d^2 / (d^2 (1 + k0 dt) + 3 nu dt).
        np.maximum(flat_d, _WET_MM, out=drag)
        drag *= drag
        np.multiply(drag, 1.0 + prm.damping_per_s * dt, out=tmp)
        tmp += 3.0 * prm.viscosity_mm2_s * dt
        drag /= tmp
        np.add(up, down, out=out)  # mm^3/s wanted out of each cell (before drag)
        out += left
        out += right
        out *= drag
        np.multiply(flat_d, area / dt, out=scale)  # the outflow that would empty the cell
        scale /= np.maximum(out, 1e-200, out=tmp)
        np.minimum(scale, 1.0, out=scale)  # drain at most what is there
        out *= scale
        scale *= drag
        f4 *= scale
        np.negative(out, out=out)  # net inflow, mm^3/s: each flux leaves one cell, enters one
        out[w:] += down[:-w]
        out[:-w] += up[w:]
        out[1:] += right[:-1]
        out[:-1] += left[1:]
        out *= dt / area
        flat_d += out
        np.maximum(flat_d, 0.0, out=flat_d)  # rounding only (~1e-19 mm); keeps depth >= 0

        for rs, cs, mask, rate in sinks:
            block = d[rs, cs]
            have = block[mask]
            have_mm3 = float(have.sum()) * area
            cap_mm3 = rate * dt / ML_PER_MM3
            if have_mm3 <= 0.0 or cap_mm3 <= 0.0:
                continue
            if have_mm3 <= cap_mm3:
                block[mask] = 0.0
                self.removed_ml += have_mm3 * ML_PER_MM3
            else:
                kept = have * (1.0 - cap_mm3 / have_mm3)
                block[mask] = kept
                self.removed_ml += (have_mm3 - float(kept.sum()) * area) * ML_PER_MM3

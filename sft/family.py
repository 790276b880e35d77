"""Families of cloths: one grid cloth (:class:`ClothSpec`) and a distribution over them (:class:`ClothFamily`).

A :class:`ClothSpec` names a grid template completely (size, vertices, texture kind and seed), so a
dataset that stores one per sample is self-describing and any sample's template can be rebuilt
bit for bit. A :class:`ClothFamily` draws specs: aspect ratios, physical sizes, vertex spacings
and textures. A learned model's checkpoint declares the family it was trained on.

Lengths: the shorter side is the cloth's unit (every simulator and camera length is relative to
it), so the physical size changes the numbers, not the shapes.

    >>> spec = ClothSpec(width=0.3, height=0.3, nx=21, ny=21, texture="plain")
    >>> spec.template().num_verts, spec.aspect
    (441, 1.0)
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from sft.errors import InputError
from sft.settings import Settings, check_int, check_positive
from sft.texture import TEXTURE_KINDS

__all__ = ["ClothSpec", "ClothFamily", "TEXTURE_CODES", "grid_relabellings", "grid_rest"]

#: Texture kind <-> the integer stored in a dataset's ``cloth`` field.
TEXTURE_CODES = {kind: i for i, kind in enumerate(TEXTURE_KINDS)}

# Texture pixels along the shorter side whatever its physical length (the 4 x 6 cloth's 128 px per unit).
_TEXTURE_PX_SHORTER = 512


@dataclass(frozen=True)
class ClothSpec(Settings):
    """One rectangular grid cloth: ``width`` x ``height`` (template units), ``nx`` x ``ny``
    vertices, and its texture (``texture`` kind, ``texture_seed``). A ``plain`` cloth's colour
    comes from the seed too (seed 0 is the default light blue-grey)."""

    width: float = 4.0
    height: float = 6.0
    nx: int = 21
    ny: int = 31
    texture: str = "textured"
    texture_seed: int = 0

    def _check(self) -> None:
        for name in ("width", "height"):
            check_positive(f"ClothSpec.{name}", getattr(self, name))
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"ClothSpec.{name} must be finite, got {getattr(self, name)!r}")
        check_int("ClothSpec.nx", self.nx, minimum=2)
        check_int("ClothSpec.ny", self.ny, minimum=2)
        if self.texture not in TEXTURE_KINDS:
            raise InputError(f"ClothSpec.texture must be one of {list(TEXTURE_KINDS)}, got {self.texture!r}")
        check_int("ClothSpec.texture_seed", self.texture_seed, minimum=0)

    @property
    def shorter_side(self) -> float:
        return float(min(self.width, self.height))

    @property
    def aspect(self) -> float:
        """Longer side over shorter side (>= 1)."""
        return float(max(self.width, self.height) / min(self.width, self.height))

    @property
    def num_verts(self) -> int:
        return int(self.nx * self.ny)

    def template(self):
        """The :class:`~sft.Template` (cached: the same spec gives the same object)."""
        return _template(self)

    # storage as one float64 row: width, height, nx, ny, texture code, texture seed
    def to_array(self) -> np.ndarray:
        """(6,) float64: width, height, nx, ny, texture code (:data:`TEXTURE_CODES`), texture seed."""
        return np.array([self.width, self.height, self.nx, self.ny, TEXTURE_CODES[self.texture], self.texture_seed], np.float64)

    @classmethod
    def from_array(cls, row: np.ndarray) -> ClothSpec:
        row = np.asarray(row, np.float64)
        if row.shape != (6,):
            raise InputError(f"a cloth row has 6 numbers (width, height, nx, ny, texture, seed), got shape {row.shape}")
        kinds = {i: k for k, i in TEXTURE_CODES.items()}
        code = int(row[4])
        if code not in kinds:
            raise InputError(f"unknown texture code {code} in a cloth row; known: {kinds}")
        return cls(width=float(row[0]), height=float(row[1]), nx=int(row[2]), ny=int(row[3]), texture=kinds[code],
                   texture_seed=int(row[5]))


@functools.lru_cache(maxsize=32)
def _template(spec: ClothSpec):
    from sft.template import Template

    px = _TEXTURE_PX_SHORTER / spec.shorter_side
    if spec.texture == "plain" and spec.texture_seed:
        from sft.texture import make_texture

        colour = tuple(int(c) for c in np.random.default_rng(spec.texture_seed).integers(30, 235, 3))
        tw, th = (max(8, int(round(side * px))) for side in (spec.width, spec.height))
        image = make_texture("plain", width=tw, height=th, colour=colour)
        t = Template.grid(spec.width, spec.height, spec.nx, spec.ny, texture=image)
    else:
        t = Template.grid(spec.width, spec.height, spec.nx, spec.ny, texture=spec.texture, texture_seed=spec.texture_seed,
                          texture_px_per_unit=px)
    return t


@dataclass(frozen=True)
class ClothFamily(Settings):
    """A distribution over :class:`ClothSpec`.

    Attributes:
        aspect: (min, max) longer over shorter side, drawn uniformly ...
        exclude_aspect: ... outside these (min, max) bands (by default the ``aspect`` protocol's
            1.3 and 2.2, which a model trained on the family has then never seen).
        shorter_side: (min, max) physical length of the shorter side, drawn log-uniformly.
        shorter_verts: vertex counts along the shorter side to choose from (the longer side gets
            the count that keeps the spacing equal).
        textures: texture kinds to choose from, with ...
        texture_weights: ... their probabilities.
        landscape: probability that the longer side lies along x (else along y, as the 4 x 6 cloth).
        aspects: when not empty, the aspect ratios to choose from (uniformly) in place of ``aspect``
            and ``exclude_aspect``.
    """

    aspect: tuple[float, float] = (1.0, 2.5)
    exclude_aspect: tuple[tuple[float, float], ...] = ((1.2, 1.4), (2.1, 2.3))
    shorter_side: tuple[float, float] = (0.3, 4.0)
    shorter_verts: tuple[int, ...] = (11, 16, 21)
    textures: tuple[str, ...] = ("textured", "plain", "patterned")
    texture_weights: tuple[float, ...] = (0.4, 0.3, 0.3)
    landscape: float = 0.0
    aspects: tuple[float, ...] = ()

    def _check(self) -> None:
        try:  # JSON gives lists of lists
            bands = tuple((float(a), float(b)) for a, b in self.exclude_aspect)
        except (TypeError, ValueError):
            raise InputError(f"ClothFamily.exclude_aspect holds (min, max) bands, got {self.exclude_aspect!r}") from None
        object.__setattr__(self, "exclude_aspect", bands)
        for a in self.aspects:
            check_positive("ClothFamily.aspects", a)
            if a < 1.0:
                raise InputError(f"ClothFamily.aspects are longer over shorter side (>= 1), got {a!r}")
        lo, hi = self.aspect
        if not (1.0 <= lo <= hi):
            raise InputError(f"ClothFamily.aspect must be a range 1 <= min <= max, got {self.aspect!r}")
        for band in self.exclude_aspect:
            if not band[0] <= band[1]:
                raise InputError(f"ClothFamily.exclude_aspect holds (min, max) bands, got {band!r}")
        if self._allowed_length() <= 0:
            raise InputError(f"ClothFamily.exclude_aspect {self.exclude_aspect!r} leaves nothing of aspect {self.aspect!r}")
        lo, hi = self.shorter_side
        if not (0 < lo <= hi):
            raise InputError(f"ClothFamily.shorter_side must be a range 0 < min <= max, got {self.shorter_side!r}")
        if not self.shorter_verts:
            raise InputError("ClothFamily.shorter_verts must name at least one vertex count")
        for n in self.shorter_verts:
            check_int("ClothFamily.shorter_verts", n, minimum=3)
        bad = [t for t in self.textures if t not in TEXTURE_KINDS]
        if bad or not self.textures:
            raise InputError(f"ClothFamily.textures must be kinds of {list(TEXTURE_KINDS)}, got {self.textures!r}")
        w = self.texture_weights
        if len(w) != len(self.textures) or any(x < 0 for x in w) or abs(sum(w) - 1.0) > 1e-6:
            raise InputError(f"ClothFamily.texture_weights must be {len(self.textures)} probabilities summing to 1, got {w!r}")
        if not 0.0 <= self.landscape <= 1.0:
            raise InputError(f"ClothFamily.landscape must lie in [0, 1], got {self.landscape!r}")

    def _allowed_length(self) -> float:
        lo, hi = self.aspect
        if hi == lo:
            return 1.0 if not any(a <= lo <= b for a, b in self.exclude_aspect) else 0.0
        cut = sum(max(0.0, min(b, hi) - max(a, lo)) for a, b in _merged(self.exclude_aspect))
        return hi - lo - cut

    def covers_aspect(self, aspect: float) -> bool:
        """Whether ``aspect`` lies in the family's range and outside its excluded bands (or, with
        ``aspects``, is one of them)."""
        if self.aspects:
            return any(abs(aspect - a) < 0.051 for a in self.aspects)
        lo, hi = self.aspect
        return lo - 1e-9 <= aspect <= hi + 1e-9 and not any(a < aspect < b for a, b in self.exclude_aspect)

    def draw(self, rng: np.random.Generator) -> ClothSpec:
        """One cloth of the family (every draw from ``rng``, in a fixed order)."""
        lo, hi = self.aspect
        # Uniform over the allowed part of [lo, hi] by rejection (the bands are narrow); the grid's
        # own aspect, (n_long - 1) / (n_short - 1), must be allowed too.
        for _ in range(1000):
            if self.aspects:
                aspect = float(self.aspects[int(rng.integers(0, len(self.aspects)))])
            else:
                aspect = float(rng.uniform(lo, hi)) if hi > lo else lo
            n_short = int(self.shorter_verts[int(rng.integers(0, len(self.shorter_verts)))])
            n_long = max(n_short, int(round((n_short - 1) * aspect)) + 1)
            grid_aspect = (n_long - 1) / (n_short - 1)
            if (abs(grid_aspect - aspect) < 0.051) if self.aspects else self.covers_aspect(grid_aspect):
                break
        else:
            raise InputError(f"ClothFamily: no grid of {self.shorter_verts} vertices has an allowed aspect in {self.aspect}")
        side = float(math.exp(rng.uniform(math.log(self.shorter_side[0]), math.log(self.shorter_side[1]))))
        long_side = side * (n_long - 1) / (n_short - 1)  # equal spacing along both sides
        texture = str(self.textures[int(rng.choice(len(self.textures), p=np.asarray(self.texture_weights, float)))])
        seed = int(rng.integers(1, 2**31 - 1))
        if rng.uniform() < self.landscape:
            return ClothSpec(width=long_side, height=side, nx=n_long, ny=n_short, texture=texture, texture_seed=seed)
        return ClothSpec(width=side, height=long_side, nx=n_short, ny=n_long, texture=texture, texture_seed=seed)

    @property
    def max_verts(self) -> int:
        """The most vertices a drawn cloth can have."""
        n = max(self.shorter_verts)
        top = max(self.aspects) if self.aspects else self.aspect[1]
        return n * (int(round((n - 1) * top)) + 1)


def _merged(bands) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for a, b in sorted(bands):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def grid_relabellings(ny: int, nx: int, *, square: bool | None = None) -> np.ndarray:
    """The vertex relabellings of a flat ``ny`` x ``nx`` grid (vertex ``j * nx + i`` at column ``i``,
    row ``j``) that map the rest grid onto itself: (S, V) int64, row 0 the identity.

    A rectangle has 4: the identity, the mirror across the vertical centre line (``i -> nx - 1 - i``),
    across the horizontal one (``j -> ny - 1 - j``) and the half turn (both). A square grid
    (``nx == ny``, and ``square`` not False: its spacing is equal both ways) has 4 more: the two
    diagonal mirrors and the two quarter turns. Row ``s`` lists, for each vertex, the vertex whose
    rest position it takes: ``truth[:, p]`` is the same surface under another labelling. Mirrors are
    included: a cloth whose two faces look alike, turned over, is the same surface relabelled.
    """
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    maps = [(j, i), (j, nx - 1 - i), (ny - 1 - j, i), (ny - 1 - j, nx - 1 - i)]
    if (nx == ny) if square is None else square:
        if nx != ny:
            raise InputError(f"a square grid has nx == ny, got {ny} x {nx}")
        maps += [(i, j), (nx - 1 - i, ny - 1 - j), (i, ny - 1 - j), (nx - 1 - i, j)]
    return np.stack([(jj * nx + ii).ravel() for jj, ii in maps]).astype(np.int64)


def grid_rest(spec: ClothSpec) -> np.ndarray:
    """(V, 3) float32 rest vertices of ``spec``'s grid, as :meth:`sft.Template.grid` places them
    (without building its texture)."""
    u = np.linspace(0.0, 1.0, spec.nx)
    v = np.linspace(0.0, 1.0, spec.ny)
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu.ravel() - 0.5) * spec.width, (vv.ravel() - 0.5) * spec.height, np.zeros(spec.num_verts)],
                    axis=1).astype(np.float32)

"""How a varied key of a sweep file takes its values: a grid, or a named distribution.

Each distribution is a strict, frozen pydantic record of its parameters (``dist`` names it, as in
the sweep file) with ``draw(rng)``, one value from a ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["DISTRIBUTIONS", "Choice", "Grid", "Integers", "LogNormal", "LogUniform", "Normal",
           "Triangular", "Uniform"]


class StrictModel(BaseModel):
    """A record of a sweep file: unknown keys refused, no type coercion, frozen."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Uniform(StrictModel):
    """Uniform on [low, high)."""

    dist: Literal["uniform"]
    low: float
    high: float

    @model_validator(mode="after")
    def _order(self) -> Uniform:
        if not self.high > self.low:
            raise ValueError(f"high ({self.high:g}) must be > low ({self.low:g})")
        return self

    def draw(self, rng) -> float:
        return float(rng.uniform(self.low, self.high))


class LogUniform(StrictModel):
    """Log-uniform on [low, high), 0 < low < high (scale parameters such as gains)."""

    dist: Literal["loguniform"]
    low: float = Field(gt=0.0)
    high: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _order(self) -> LogUniform:
        if not self.high > self.low:
            raise ValueError(f"high ({self.high:g}) must be > low ({self.low:g})")
        return self

    def draw(self, rng) -> float:
        return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))


class Normal(StrictModel):
    """Normal(mean, std), optionally truncated to [low, high] (exact inverse-CDF draw)."""

    dist: Literal["normal"]
    mean: float
    std: float = Field(gt=0.0)
    low: float | None = None
    high: float | None = None

    @model_validator(mode="after")
    def _order(self) -> Normal:
        if self.low is not None and self.high is not None and not self.high > self.low:
            raise ValueError(f"high ({self.high:g}) must be > low ({self.low:g})")
        return self

    def draw(self, rng) -> float:
        if self.low is None and self.high is None:
            return float(rng.normal(self.mean, self.std))
        from scipy.stats import truncnorm

        a = -math.inf if self.low is None else (self.low - self.mean) / self.std
        b = math.inf if self.high is None else (self.high - self.mean) / self.std
        return float(truncnorm.ppf(rng.uniform(), a, b, loc=self.mean, scale=self.std))


class LogNormal(StrictModel):
    """exp(Normal(mu, sigma)): positive, right-skewed."""

    dist: Literal["lognormal"]
    mu: float
    sigma: float = Field(gt=0.0)

    def draw(self, rng) -> float:
        return float(rng.lognormal(self.mu, self.sigma))


class Triangular(StrictModel):
    """Triangular on [low, high] with its peak at mode."""

    dist: Literal["triangular"]
    low: float
    mode: float
    high: float

    @model_validator(mode="after")
    def _order(self) -> Triangular:
        if not (self.low <= self.mode <= self.high and self.high > self.low):
            raise ValueError("need low <= mode <= high and high > low")
        return self

    def draw(self, rng) -> float:
        return float(rng.triangular(self.low, self.mode, self.high))


class Integers(StrictModel):
    """Uniform integers low..high, both included."""

    dist: Literal["integers"]
    low: int
    high: int

    @model_validator(mode="after")
    def _order(self) -> Integers:
        if self.high < self.low:
            raise ValueError(f"high ({self.high}) must be >= low ({self.low})")
        return self

    def draw(self, rng) -> int:
        return int(rng.integers(self.low, self.high, endpoint=True))


class Choice(StrictModel):
    """One of ``values`` (any TOML scalars), with optional relative ``weights``."""

    dist: Literal["choice"]
    values: list[bool | int | float | str] = Field(min_length=1)
    weights: list[float] | None = None

    @model_validator(mode="after")
    def _weights(self) -> Choice:
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise ValueError(f"weights has {len(self.weights)} entries, values "
                                 f"{len(self.values)}")
            if any(w < 0 for w in self.weights) or not sum(self.weights) > 0:
                raise ValueError("weights must be >= 0 with a positive sum")
        return self

    def draw(self, rng):
        p = None
        if self.weights is not None:
            total = sum(self.weights)
            p = [w / total for w in self.weights]
        return self.values[int(rng.choice(len(self.values), p=p))]


DISTRIBUTIONS: dict[str, type[StrictModel]] = {
    "uniform": Uniform, "loguniform": LogUniform, "normal": Normal, "lognormal": LogNormal,
    "triangular": Triangular, "integers": Integers, "choice": Choice,
}


class Grid(StrictModel):
    """Grid values: every run of a sample is flown once per value (crossed with other grids)."""

    values: list[bool | int | float | str] = Field(min_length=1)

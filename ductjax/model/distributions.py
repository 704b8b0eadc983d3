"""The distributions of an ``[uncertainty]`` entry (docs/model.md §8, §9), one small frozen
class per kind of the study file, ``{ <kind> = [numbers] }``. Every consumer goes through
them: the random draws (``montecarlo``), the Sobol draws (``qmc``), the standard-normal map of
subset simulation (``rare``), the worst-case box (``worstcase``), SALib's problem (``gsa``) and
the study file's checks (``config``). A new distribution is one class here: defining it
registers its kind in :data:`DISTRIBUTIONS`.

The maps take a NumPy array (the Sobol points, rare's coordinates; scipy's special functions)
or a JAX array, traced or not (the random draws; jax's), and return one of the same kind.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import numpy as np

from ductjax.base import lazyjax
from ductjax.base.lazyjax import jax, jnp, jsp_special
from ductjax.model.params import satisfies

__all__ = [
    "Distribution",
    "Uniform",
    "Normal",
    "TruncatedNormal",
    "LogNormal",
    "DISTRIBUTIONS",
]

#: kind of the study file -> its class, in the order the classes are defined
DISTRIBUTIONS: dict[str, type[Distribution]] = {}


def _ops(x: Any) -> tuple[Any, Any]:
    """(array module, special functions) for ``x``: jax's for a JAX array or tracer, NumPy's
    and scipy's otherwise, so that the Sobol draws stay NumPy computations."""
    if lazyjax.imported() and isinstance(x, jax.Array):  # no JAX array before JAX
        return jnp, jsp_special
    from scipy import special

    return np, special


def _uniforms(keys: Any) -> Any:
    return jax.vmap(lambda k: jax.random.uniform(k, (), jnp.float64))(keys)


def _normals(keys: Any) -> Any:
    return jax.vmap(lambda k: jax.random.normal(k, (), jnp.float64))(keys)


class Distribution:
    """The interface of a distribution; a subclass is a frozen dataclass whose fields are the
    study file's numbers, in their order, and sets :attr:`kind` and :attr:`form`.

    Constructing one checks its numbers and raises ValueError with the study file's words
    (``config`` prefixes the key). Values are float64; ``u`` in [0, 1], ``z`` a standard
    normal coordinate, ``x`` a plant value, each an array [n] (NumPy or JAX).
    """

    kind: ClassVar[str]  # the study file's key, { kind = [numbers] }
    form: ClassVar[str]  # the names of its numbers, "[lo, hi]"
    #: the draw from a key: jax.random.uniform then :meth:`from_unit`, or, where True,
    #: jax.random.normal then :meth:`from_standard`
    draws_standard: ClassVar[bool] = False
    #: whether the random-draws program takes the numbers as run-time values, so that one
    #: compiled program serves every range; where False they are constants of the program,
    #: and a new range compiles it again (the truncated normal: its frame is chosen in
    #: Python from the numbers, and XLA folds Φ(α), Φ(β) at compile time)
    numbers_at_run_time: ClassVar[bool] = False
    #: said after a refused bound: the kinds that can keep it
    bounded_instead: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        DISTRIBUTIONS[cls.kind] = cls

    def __post_init__(self) -> None:
        self.check()

    # --- the study file

    @property
    def numbers(self) -> tuple[float, ...]:
        return dataclasses.astuple(self)

    def with_numbers(self, numbers: Any) -> Distribution:
        """The same kind with ``numbers`` (run-time values inside a traced program) in place
        of its own, unchecked: the numbers were checked when the study file was read."""
        new = object.__new__(type(self))
        for f, v in zip(dataclasses.fields(self), numbers, strict=True):
            object.__setattr__(new, f.name, v)
        return new

    def toml(self) -> dict[str, list[float]]:
        """The study file's entry, ``{ kind = [numbers] }``."""
        return {self.kind: list(self.numbers)}

    def describe(self) -> str:
        """``kind(n1, n2, ...)``: the ``distribution`` attribute of ``/samples/<p>``."""
        return f"{self.kind}({', '.join(repr(x) for x in self.numbers)})"

    def check(self) -> None:
        """Refuse numbers that define no distribution (ValueError)."""

    def check_bound(self, name: str, bound: str) -> None:
        """Refuse (ValueError) a distribution that can draw a value outside parameter
        ``name``'s bound (docs/model.md §9): its support's low end must keep it."""
        lo = self.support[0]
        if not satisfies(lo, bound):
            how = "draws values on the whole real line" if math.isinf(lo) else f"can draw {lo!r}"
            raise ValueError(f"{how}, but {name} must be {bound}{self.bounded_instead}")

    # --- the values

    @property
    def support(self) -> tuple[float, float]:
        """The closed range [lo, hi] of the values a draw can take."""
        raise NotImplementedError

    @property
    def fixed(self) -> bool:
        """Whether every draw is the same value (a zero spread: ``support`` is one point);
        gsa's design and its budget leave such a parameter out of the varied ones."""
        lo, hi = self.support
        return lo == hi

    def nominal(self, default: float) -> float:
        """The distribution's central value, where the worst-case search starts and its box
        scales about; ``default`` (the plant's value) where it has none of its own."""
        raise NotImplementedError

    def box(self, sigma_box: float) -> tuple[float, float]:
        """(lo, hi) of the worst-case search box (docs/model.md §13)."""
        raise NotImplementedError

    def salib(self) -> tuple[str, list[float]]:
        """SALib's (dist, bounds) of the distribution, for ``gsa``'s Saltelli design."""
        raise NotImplementedError

    # --- the maps

    def from_unit(self, u: Any) -> Any:
        """The inverse CDF: uniforms u -> values x of the distribution."""
        return self.from_standard(_ops(u)[1].ndtri(u))

    def from_standard(self, z: Any) -> Any:
        """The isoprobabilistic map of standard-normal z to x (``rare``)."""
        return self.from_unit(_ops(z)[1].ndtr(z))

    def to_standard(self, x: Any) -> Any:
        """The inverse of :meth:`from_standard`: x -> z."""
        raise NotImplementedError

    def draw(self, keys: Any) -> Any:
        """The random draws of one parameter from its keys [n] (docs/model.md §8): float64 [n],
        a JAX array."""
        if self.draws_standard:
            return self.from_standard(_normals(keys))
        return self.from_unit(_uniforms(keys))


@dataclasses.dataclass(frozen=True)
class Uniform(Distribution):
    """``{ uniform = [lo, hi] }``: lo + (hi − lo) u."""

    kind: ClassVar[str] = "uniform"
    form: ClassVar[str] = "[lo, hi]"
    numbers_at_run_time: ClassVar[bool] = True
    lo: float
    hi: float

    def check(self) -> None:
        if self.lo > self.hi:
            raise ValueError(f"uniform lo > hi ({self.lo!r} > {self.hi!r})")

    @property
    def support(self) -> tuple[float, float]:
        return self.lo, self.hi

    def nominal(self, default: float) -> float:
        return min(max(default, self.lo), self.hi)

    def box(self, sigma_box: float) -> tuple[float, float]:
        return self.lo, self.hi

    def salib(self) -> tuple[str, list[float]]:
        return "unif", [self.lo, self.hi]

    def from_unit(self, u: Any) -> Any:
        return self.lo + (self.hi - self.lo) * u

    def to_standard(self, x: Any) -> Any:
        return _ops(x)[1].ndtri((x - self.lo) / (self.hi - self.lo))


@dataclasses.dataclass(frozen=True)
class Normal(Distribution):
    """``{ normal = [mean, std] }``: mean + std z; std = 0 is the constant mean."""

    kind: ClassVar[str] = "normal"
    form: ClassVar[str] = "[mean, std]"
    numbers_at_run_time: ClassVar[bool] = True
    draws_standard: ClassVar[bool] = True
    bounded_instead: ClassVar[str] = " (use uniform or truncated_normal)"
    mean: float
    std: float

    def check(self) -> None:
        if self.std < 0:
            raise ValueError(f"normal std must be >= 0, got {self.std!r}")

    @property
    def support(self) -> tuple[float, float]:
        return (self.mean, self.mean) if self.std == 0 else (-math.inf, math.inf)

    def nominal(self, default: float) -> float:
        return self.mean

    def box(self, sigma_box: float) -> tuple[float, float]:
        return self.mean - sigma_box * self.std, self.mean + sigma_box * self.std

    def salib(self) -> tuple[str, list[float]]:
        return "norm", [self.mean, self.std]

    def from_standard(self, z: Any) -> Any:
        return self.mean + self.std * z

    def to_standard(self, x: Any) -> Any:
        return (x - self.mean) / self.std


@dataclasses.dataclass(frozen=True)
class TruncatedNormal(Distribution):
    """``{ truncated_normal = [mean, std, lo, hi] }``: normal(mean, std) cut to [lo, hi], by
    inverse CDF: with α = (lo − mean)/std, β = (hi − mean)/std,
    x = mean + std Φ⁻¹(Φ(α) + u (Φ(β) − Φ(α))). In the upper tail (α > 0) the mirror image
    is drawn from 1 − u, where Φ keeps its precision; the result is clipped to [lo, hi]
    against the last bit of rounding."""

    kind: ClassVar[str] = "truncated_normal"
    form: ClassVar[str] = "[mean, std, lo, hi]"
    mean: float
    std: float
    lo: float
    hi: float

    def check(self) -> None:
        if self.std < 0:
            raise ValueError(f"truncated_normal std must be >= 0, got {self.std!r}")
        if not self.std > 0 or not self.lo < self.hi:
            raise ValueError(
                f"truncated_normal needs std > 0 and lo < hi, got {list(self.numbers)!r}"
            )
        alpha, beta, _ = self._frame()
        if 0.5 * (math.erfc(-beta / math.sqrt(2)) - math.erfc(-alpha / math.sqrt(2))) == 0.0:
            raise ValueError(
                f"truncated_normal [lo, hi] = [{self.lo!r}, {self.hi!r}] lies too far in the "
                f"tail of normal({self.mean!r}, {self.std!r}) to draw from in float64"
            )

    def _frame(self) -> tuple[float, float, float]:
        """(α, β, sign) of the interval in the frame it is drawn in: the mirror image
        (sign −1) in the upper tail."""
        alpha, beta = (self.lo - self.mean) / self.std, (self.hi - self.mean) / self.std
        if alpha > 0:
            return -beta, -alpha, -1.0
        return alpha, beta, 1.0

    def _from_frame(self, v: Any, alpha: float, beta: float, sign: float) -> Any:
        xp, sp = _ops(v)
        pa, pb = sp.ndtr(alpha), sp.ndtr(beta)
        z = sp.ndtri(pa + v * (pb - pa))
        return xp.clip(self.mean + sign * self.std * z, self.lo, self.hi)

    @property
    def support(self) -> tuple[float, float]:
        return self.lo, self.hi

    def nominal(self, default: float) -> float:
        return self.mean

    def box(self, sigma_box: float) -> tuple[float, float]:
        return (
            max(self.mean - sigma_box * self.std, self.lo),
            min(self.mean + sigma_box * self.std, self.hi),
        )

    def salib(self) -> tuple[str, list[float]]:
        return "truncnorm", [self.lo, self.hi, self.mean, self.std]  # SALib's order

    def from_unit(self, u: Any) -> Any:
        alpha, beta, sign = self._frame()
        return self._from_frame(u if sign > 0 else 1.0 - u, alpha, beta, sign)

    def from_standard(self, z: Any) -> Any:
        alpha, beta, sign = self._frame()  # 1 − Φ(z) = Φ(−z), exactly
        return self._from_frame(_ops(z)[1].ndtr(sign * z), alpha, beta, sign)

    def to_standard(self, x: Any) -> Any:
        alpha, beta, sign = self._frame()
        sp = _ops(x)[1]
        pa, pb = sp.ndtr(alpha), sp.ndtr(beta)
        v = (sp.ndtr(sign * (x - self.mean) / self.std) - pa) / (pb - pa)
        return sign * sp.ndtri(v)


@dataclasses.dataclass(frozen=True)
class LogNormal(Distribution):
    """``{ lognormal = [mu, sigma] }``: x = exp(mu + sigma z), mu and sigma the mean and std
    of ln x; sigma = 0 is the constant e^mu. Every value is > 0, so it keeps every bound.
    Drawn as the normal is, from jax.random.normal."""

    kind: ClassVar[str] = "lognormal"
    form: ClassVar[str] = "[mu, sigma]"
    numbers_at_run_time: ClassVar[bool] = True
    draws_standard: ClassVar[bool] = True
    mu: float
    sigma: float

    def check(self) -> None:
        if self.sigma < 0:
            raise ValueError(f"lognormal sigma must be >= 0, got {self.sigma!r}")
        # a draw's z stays within ±10 (jax.random.normal's and the Sobol points' reach): its
        # value must neither underflow to 0 nor overflow in float64 (e^±700 does not)
        if not abs(self.mu) + 10 * self.sigma < 700:
            raise ValueError(
                f"lognormal [mu, sigma] = [{self.mu!r}, {self.sigma!r}] draws values that "
                "underflow or overflow float64 (needs |mu| + 10 sigma < 700)"
            )

    def check_bound(self, name: str, bound: str) -> None:
        if not satisfies(math.ulp(0.0), bound):  # its values reach down to (not to) 0
            raise ValueError(f"draws values down to 0, but {name} must be {bound}")

    @property
    def support(self) -> tuple[float, float]:
        return (math.exp(self.mu),) * 2 if self.sigma == 0 else (0.0, math.inf)

    def nominal(self, default: float) -> float:
        return math.exp(self.mu)  # the median

    def box(self, sigma_box: float) -> tuple[float, float]:
        return math.exp(self.mu - sigma_box * self.sigma), math.exp(
            self.mu + sigma_box * self.sigma
        )

    def salib(self) -> tuple[str, list[float]]:
        return "lognorm", [self.mu, self.sigma]

    def from_standard(self, z: Any) -> Any:
        return _ops(z)[0].exp(self.mu + self.sigma * z)

    def to_standard(self, x: Any) -> Any:
        return (_ops(x)[0].log(x) - self.mu) / self.sigma

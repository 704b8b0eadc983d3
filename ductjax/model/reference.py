"""Reference paths (docs/model.md §3).

A path is a frozen pytree with a ``position(t) -> (x_r, y_r)`` method [m]. Heading, speed, yaw
rate and their time derivatives follow from it exactly, through nested ``jax.jvp`` (no finite
differences):

    phi_r = atan2(y', x'),   v_ref = |p'|,   omega_r = (x' y'' - y' x'') / |p'|^2
    v_ref' = (p' . p'') / |p'|
    omega_r' = (x' y''' - y' x''') / |p'|^2 - 2 (x' y'' - y' x'') (p' . p'') / |p'|^4

A path that needs v_ref = 0 (a pivot turn) overrides ``sample`` and supplies phi_r and omega_r
itself. Adding a path is adding one class here and one entry in :data:`PATHS`.

Every path starts at the origin heading along +X unless its keys say otherwise. Shape-fixing
values (a turn list, a turn direction) are static pytree metadata; the rest are array leaves.
``docs/paths.md`` describes each path and what the controllers do on it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from ductjax.base import lazyjax
from ductjax.base.lazyjax import jax, jnp

__all__ = [
    "RefSample",
    "PaperSine",
    "Line",
    "Circle",
    "FigureEight",
    "DuctRoute",
    "PivotTurn",
    "PATHS",
    "sample_from_position",
    "smoothstep",
    "CORNER_LENGTH",
    "CORNER_CUTBACK",
]


class RefSample(NamedTuple):
    """The reference at one time t; every field is a scalar."""

    X: Any  # X_r [m]
    Y: Any  # Y_r [m]
    phi: Any  # phi_r [rad]
    v: Any  # v_ref [m/s]
    omega: Any  # omega_r [rad/s]
    dv: Any  # d v_ref / dt [m/s^2]
    domega: Any  # d omega_r / dt [rad/s^2]


def _derivatives(position: Callable[[Any], Any], t: Any) -> tuple[Any, Any, Any, Any]:
    """p, p', p'', p''' of a position function at t, by nested forward-mode differentiation."""
    one = jnp.ones_like(t)

    def d1(s):
        return jax.jvp(position, (s,), (one,))

    def d2(s):
        return jax.jvp(lambda u: d1(u)[1], (s,), (one,))

    def d3(s):
        return jax.jvp(lambda u: d2(u)[1], (s,), (one,))

    p, dp = d1(t)
    _, ddp = d2(t)
    _, dddp = d3(t)
    return p, dp, ddp, dddp


def sample_from_position(position: Callable[[Any], Any], t: Any) -> RefSample:
    """The full reference at t from a position function p_r(t) -> (x, y) (docs/model.md §3)."""
    (x, y), (dx, dy), (ddx, ddy), (dddx, dddy) = _derivatives(lambda s: jnp.stack(position(s)), t)
    speed2 = dx * dx + dy * dy
    speed = jnp.sqrt(speed2)
    cross = dx * ddy - dy * ddx
    dot = dx * ddx + dy * ddy
    return RefSample(
        X=x,
        Y=y,
        phi=jnp.arctan2(dy, dx),
        v=speed,
        omega=cross / speed2,
        dv=dot / speed,
        domega=(dx * dddy - dy * dddx) / speed2 - 2.0 * cross * dot / (speed2 * speed2),
    )


def _pytree(cls: type | None = None, *, meta: tuple[str, ...] = ()) -> Any:
    """Freeze a dataclass and register it; the fields in ``meta`` are static metadata."""

    def wrap(cls: type) -> type:
        cls = dataclasses.dataclass(frozen=True)(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        return lazyjax.register_dataclass(
            cls, data_fields=[n for n in names if n not in meta], meta_fields=list(meta)
        )

    return wrap if cls is None else wrap(cls)


@_pytree
class PaperSine:
    """The paper's path (§3): p_r(t) = (v_r t, A sin(2 pi t / P))."""

    speed: Any = 0.1  # v_r [m/s]
    amplitude: Any = 0.5  # A [m]
    period: Any = 60.0  # P [s]

    def position(self, t: Any) -> tuple[Any, Any]:
        return self.speed * t, self.amplitude * jnp.sin(2.0 * jnp.pi * t / self.period)

    def validate(self) -> None:
        _positive(speed=self.speed, period=self.period)  # t / period: period 0 is all NaN

    def sample(self, t: Any) -> RefSample:
        return sample_from_position(self.position, t)


# ----------------------------------------------------------------------------------------
# Helpers


def smoothstep(x: Any) -> Any:
    """The quintic smoothstep 10x^3 - 15x^4 + 6x^5 of x clipped to [0, 1]: it rises from 0 to 1
    with zero first and second derivatives at both ends, so a profile built from it is C^2.

    At the clip points JAX splits the derivative of ``clip`` evenly between its branches; that
    is harmless here because the first two derivatives of the polynomial vanish there.
    """
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _smoothstep_integral(x: Any) -> Any:
    """int_0^x smoothstep = 2.5x^4 - 3x^5 + x^6 for x in [0, 1], continued linearly beyond 1."""
    c = jnp.clip(x, 0.0, 1.0)
    return c**4 * (2.5 + c * (-3.0 + c)) + jnp.maximum(x - 1.0, 0.0)


def _positive(**values: Any) -> None:
    for key, value in values.items():
        if not value > 0:
            raise ValueError(f"{key}: must be > 0, got {value!r}")


def _turn_sign(key: str, turn: str) -> float:
    if turn not in ("left", "right"):
        raise ValueError(f'{key}: must be "left" or "right", got {turn!r}')
    return 1.0 if turn == "left" else -1.0


# ----------------------------------------------------------------------------------------
# Paths


@_pytree
class Line:
    """A straight line at constant speed: p_r(t) = v_r t (cos h, sin h).

    Keys: ``speed`` v_r [m/s] (> 0), ``heading`` h [rad]. omega_r = 0 throughout.
    """

    speed: Any = 0.1  # v_r [m/s]
    heading: Any = 0.0  # h [rad]

    def position(self, t: Any) -> tuple[Any, Any]:
        s = self.speed * t
        return s * jnp.cos(self.heading), s * jnp.sin(self.heading)

    def sample(self, t: Any) -> RefSample:
        return sample_from_position(self.position, t)

    def validate(self) -> None:
        _positive(speed=self.speed)


@_pytree(meta=("turn",))
class Circle:
    """A circle of radius R at constant speed, starting at the origin heading along +X:
    p_r(t) = (R sin(v_r t / R), +-R (1 - cos(v_r t / R))).

    Keys: ``radius`` R [m] (> 0), ``speed`` v_r [m/s] (> 0), ``turn`` "left" (counter-clockwise,
    the default) or "right". omega_r = +-v_r / R.
    """

    radius: Any = 1.0  # R [m]
    speed: Any = 0.1  # v_r [m/s]
    turn: str = "left"  # static

    def position(self, t: Any) -> tuple[Any, Any]:
        a = self.speed * t / self.radius
        sign = 1.0 if self.turn == "left" else -1.0
        return self.radius * jnp.sin(a), sign * self.radius * (1.0 - jnp.cos(a))

    def sample(self, t: Any) -> RefSample:
        return sample_from_position(self.position, t)

    def validate(self) -> None:
        _positive(radius=self.radius, speed=self.speed)
        _turn_sign("turn", self.turn)


@_pytree
class FigureEight:
    """The lemniscate of Gerono: p_r(t) = a (sin wt, sin wt cos wt), w = 2 pi / P.

    It starts at the crossing point (the origin) heading at 45 degrees, and runs the right
    lobe clockwise and then the left lobe counter-clockwise, once per period. The speed varies
    between a w (at the tips) and sqrt(2) a w (at the crossing); the yaw rate changes sign at
    the crossing, where the curvature is zero.

    Keys: ``size`` a [m] (> 0): the half-width, the lobes span [-a, a] x [-a/2, a/2];
    ``period`` P [s] (> 0).
    """

    size: Any = 0.75  # a [m]
    period: Any = 60.0  # P [s]

    def position(self, t: Any) -> tuple[Any, Any]:
        wt = 2.0 * jnp.pi * t / self.period
        s = jnp.sin(wt)
        return self.size * s, self.size * s * jnp.cos(wt)

    def sample(self, t: Any) -> RefSample:
        return sample_from_position(self.position, t)

    def validate(self) -> None:
        _positive(size=self.size, period=self.period)


# Gauss-Legendre nodes and weights on [0, 1] for the corner integrals of DuctRoute. The
# integrand cos/sin of a quintic is smooth: 16 nodes integrate a full corner to ~1e-16.
_GL_X, _GL_W = (np.asarray(a) for a in np.polynomial.legendre.leggauss(16))
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W
#: Corner arc length per unit radius: the heading turns by pi/2 smoothstep(s / S_c), whose
#: peak curvature (pi/2)(15/8)/S_c is 1/R when S_c = (15 pi / 16) R.
CORNER_LENGTH = 15.0 * np.pi / 16.0
#: Distance from a corner's vertex to where its straights end, per unit radius:
#: S_c int_0^1 cos(pi/2 smoothstep(x)) dx (the same for both legs, by symmetry).
CORNER_CUTBACK = float(
    CORNER_LENGTH * _GL_W @ np.cos(0.5 * np.pi * _GL_X**3 * (10 - 15 * _GL_X + 6 * _GL_X**2))
)


def _corner_offset(sigma: Any, length: Any) -> tuple[Any, Any]:
    """Displacement after arc length ``sigma`` into a left corner of arc length ``length``,
    in the corner's entry frame: int_0^sigma (cos theta, sin theta), theta = pi/2 smoothstep."""
    u = sigma * _GL_X  # nodes on [0, sigma]
    theta = 0.5 * jnp.pi * smoothstep(u / length)
    return sigma * jnp.sum(_GL_W * jnp.cos(theta)), sigma * jnp.sum(_GL_W * jnp.sin(theta))


#: Candidate start points of :meth:`DuctRoute.lateral_offset`, in units of 0.1 m of path
#: from the reference's own position: a robot within the divergence limit (1 m, §7) of it.
PROJECTION_CANDIDATES = tuple(float(j) for j in range(-12, 13))


@_pytree(meta=("turns", "duct_width"))
class DuctRoute:
    """A duct run: straight segments joined by 90 degree corners, driven at constant speed.

    The centre line is a polyline from the origin, first along +X, with vertex-to-vertex
    segment lengths L_1..L_n and a left or right 90 degree turn at each inner vertex. Each
    corner is a C^2 fillet parametrised by arc length s = v_r t: over the corner's arc length
    S_c the heading turns by +-(pi/2) smoothstep(s / S_c), so the curvature rises from 0 to
    1/R and back with zero slope at both ends. Position, velocity and acceleration (and even
    the jerk) are continuous where a corner meets a straight; v_ref = v_r everywhere and
    omega_r peaks at v_r / R at the middle of each corner.

    The fillet's size: S_c = (15 pi / 16) R = 2.95 R, and each straight is cut back by
    CORNER_CUTBACK R = 1.73 R at each end (a circular fillet of radius R would cut back R).
    After the last vertex the path goes on straight past L_n.

    Keys: ``segments`` [L_1, ..., L_n] [m] (n >= 1, each long enough for its cut-backs);
    ``turns`` ["left" | "right"] * (n - 1); ``radius`` R [m] (> 0), the smallest radius of
    curvature of each corner; ``speed`` v_r [m/s] (> 0); ``duct_width`` w [m] (static; 0,
    the default, means no walls are modelled), the inner width of the duct whose walls are the
    centre line's parallels at +-w/2 (docs/model.md, "Requirements as formulas": it gives the
    signals ``wall_left``, ``wall_right`` and ``wall_clearance``). It must exceed no corner's
    2R, so that both walls are smooth curves and the distance to them is w/2 - |lateral
    offset|.
    """

    segments: Any = (1.5, 1.5, 1.5, 1.5)  # L_i [m], vertex to vertex
    turns: tuple[str, ...] = ("left", "right", "left")  # static
    radius: Any = 0.2  # R [m]
    speed: Any = 0.1  # v_r [m/s]
    duct_width: float = 0.0  # w [m], static; 0: no walls

    def pieces(self) -> tuple[Any, Any, Any, Any, np.ndarray]:
        """The route as 2n - 1 pieces (straight, corner, straight, ...): arc length at the
        start of each [m], start point x and y [m], entry heading [rad], and the static turn
        sign of each (+1 left corner, -1 right corner, 0 straight). Straights are cut back by
        the corners at their ends."""
        n = len(self.segments)
        cut = CORNER_CUTBACK * self.radius
        s_c = CORNER_LENGTH * self.radius
        signs = np.zeros(2 * n - 1)
        signs[1::2] = [1.0 if tr == "left" else -1.0 for tr in self.turns]
        table = []  # (s, x, y, h) at the start of each piece
        s, x, y, h = 0.0, 0.0, 0.0, 0.0
        for i, seg in enumerate(self.segments):
            straight = seg - (i > 0) * cut - (i < n - 1) * cut
            table.append((s, x, y, h))
            s = s + straight
            x, y = x + straight * jnp.cos(h), y + straight * jnp.sin(h)
            if i == n - 1:
                break
            table.append((s, x, y, h))
            cx, cy = _corner_offset(s_c, s_c)
            cy = signs[2 * i + 1] * cy
            x, y = x + jnp.cos(h) * cx - jnp.sin(h) * cy, y + jnp.sin(h) * cx + jnp.cos(h) * cy
            s, h = s + s_c, h + signs[2 * i + 1] * 0.5 * jnp.pi
        cols = (jnp.stack(jnp.broadcast_arrays(*col)) for col in zip(*table))
        return (*cols, signs)

    def joint_times(self) -> np.ndarray:
        """Times [s] where a corner meets a straight (for tests and plots)."""
        return np.asarray(self.pieces()[0], dtype=float)[1:] / float(self.speed)

    def position(self, t: Any) -> tuple[Any, Any]:
        starts, xs, ys, hs, signs = self.pieces()
        s = self.speed * t
        # The piece index is piecewise constant in t, so only the local offset is
        # differentiated; each piece is evaluated on its own, never across a joint.
        j = jnp.clip(jnp.searchsorted(starts, s, side="right") - 1, 0, len(signs) - 1)
        sigma = s - starts[j]
        sign = jnp.asarray(signs)[j]
        cx, cy = _corner_offset(sigma, CORNER_LENGTH * self.radius)
        lx = jnp.where(sign != 0, cx, sigma)
        ly = sign * cy
        c, sn = jnp.cos(hs[j]), jnp.sin(hs[j])
        return xs[j] + c * lx - sn * ly, ys[j] + sn * lx + c * ly

    def sample(self, t: Any) -> RefSample:
        return sample_from_position(self.position, t)

    def in_corner(self, t: Any) -> Any:
        """Whether the reference is in a corner (a fillet piece) at time t: bool."""
        starts, _, _, _, signs = self.pieces()
        j = jnp.clip(jnp.searchsorted(starts, self.speed * t, side="right") - 1, 0, len(signs) - 1)
        return jnp.asarray(signs)[j] != 0

    def lateral_offset(self, x: Any, y: Any, t: Any, *, iterations: int = 3) -> Any:
        """Signed distance [m] of the point (x, y) from the centre line, left of it positive:
        (p - c(tau*)) . n(tau*), with c(tau*) the centre line's closest point and n its left
        normal. tau* is the best of :data:`PROJECTION_CANDIDATES` times around the
        reference's own t (every 0.1 m of path within 1.2 m), refined by Newton's method on
        |p - c(tau)|^2 / 2, tau <- tau + (p - c) . c' / (|c'|^2 - (p - c) . c''), the
        denominator held >= |c'|^2 / 4 and the step within one candidate spacing (a point
        beyond a corner's centre of curvature would otherwise step to a far maximum):
        quadratic convergence from the candidate (docs/model.md, "Requirements as
        formulas", gives the error)."""
        one = jnp.ones_like(t)
        spacing = 0.1 / self.speed  # [s] between candidates: 0.1 m of path
        taus = t + spacing * jnp.asarray(PROJECTION_CANDIDATES, jnp.result_type(t))
        cx, cy = jax.vmap(self.position)(taus)
        tau = taus[jnp.argmin((cx - x) ** 2 + (cy - y) ** 2)]

        def velocity(tau: Any) -> Any:
            return jax.jvp(self.position, (tau,), (one,))[1]

        for _ in range(iterations):
            (cx, cy), (vx, vy) = jax.jvp(self.position, (tau,), (one,))
            _, (ax, ay) = jax.jvp(velocity, (tau,), (one,))
            rx, ry = x - cx, y - cy
            v2 = vx * vx + vy * vy
            den = jnp.maximum(v2 - (rx * ax + ry * ay), 0.25 * v2)
            tau = tau + jnp.clip((rx * vx + ry * vy) / den, -spacing, spacing)
        (cx, cy), (vx, vy) = jax.jvp(self.position, (tau,), (one,))
        return ((y - cy) * vx - (x - cx) * vy) / jnp.sqrt(vx * vx + vy * vy)

    def validate(self) -> None:
        if not (self.duct_width >= 0 and math.isfinite(self.duct_width)):
            raise ValueError(f"duct_width: must be a finite number >= 0, got {self.duct_width!r}")
        if self.duct_width > 2 * self.radius:
            raise ValueError(
                f"duct_width: {self.duct_width!r} m is wider than twice the corners' radius "
                f"({2 * self.radius!r} m): the inner wall would fold over itself"
            )
        n = len(self.segments)
        if n < 1:
            raise ValueError("segments: must list at least one segment length")
        _positive(radius=self.radius, speed=self.speed)
        if len(self.turns) != n - 1:
            raise ValueError(
                f"turns: needs one entry per inner vertex ({n - 1} for {n} segments), "
                f"got {len(self.turns)}"
            )
        for tr in self.turns:
            _turn_sign("turns", tr)
        cut = CORNER_CUTBACK * self.radius
        for i, seg in enumerate(self.segments):
            need = ((i > 0) + (i < n - 1)) * cut
            if not seg > 0 or seg < need:
                raise ValueError(
                    f"segments: segment {i + 1} ({seg!r} m) is shorter than its corners' "
                    f"cut-back ({need:.4g} m = {need / cut:g} x {CORNER_CUTBACK:.4f} x radius)"
                )


@_pytree
class PivotTurn:
    """Drive in, stop, turn on the spot, drive out: the v_ref = 0 case of the paper.

    Timeline (a = approach, r = ramp_time, T = turn_time):

        [0, a)               straight along +X at v_r
        [a, a + r)           brake: v_ref = v_r (1 - smoothstep)
        [a + r, a + r + T)   pivot: v_ref = 0, phi_r = angle smoothstep(...), omega_r != 0
        [a + r + T, +r)      accelerate along the new heading: v_ref = v_r smoothstep
        after                straight on at v_r

    Every profile is a quintic smoothstep, so phi_r, omega_r and v_ref are C^2 and their
    derivatives continuous. With v_ref = 0 the heading cannot come from the velocity, so this
    path overrides ``sample`` and supplies phi_r and omega_r itself (docs/model.md §3).

    What the controllers do here (measured in ``docs/paths.md``): with v_ref = 0 the
    backstepping law reduces to v_c1 = k1 e_x and v_c2 = omega_r (the k2 v_ref e_y and
    k3 v_ref sin e_phi terms vanish), so neither e_y nor e_phi is fed back while the robot
    pivots. Yaw-rate errors from the unmodelled CM shift and the disturbance integrate into
    e_phi (about 0.07 rad after the default turn), which is only removed once v_ref > 0, via
    k2 v_ref e_y (and k3, if > 0). The I-PD has no v_ref factor: it keeps integrating e_y into
    the angular channel while the robot stands, so it ends the turn with a heading error of
    the other sign and keeps turning after omega_r is back to 0 (wind-up; worse the longer
    the stop). Advice: k3 > 0, short stops with the I-PD, or a small-radius duct_route turn.

    Keys: ``speed`` v_r [m/s] (> 0); ``approach`` a [s] (>= 0); ``ramp_time`` r [s] (> 0);
    ``turn_time`` T [s] (> 0); ``angle`` [rad] (!= 0, + = left).
    """

    speed: Any = 0.1  # v_r [m/s]
    approach: Any = 10.0  # a [s]
    ramp_time: Any = 5.0  # r [s]
    turn_time: Any = 10.0  # T [s]
    angle: Any = 0.5 * np.pi  # [rad], + = counter-clockwise

    def _profiles(self, t: Any) -> Any:
        """(phi_r, d_in, d_out): heading [rad] and distances [m] before and after the pivot."""
        a, r = self.approach, self.ramp_time
        t_turn = a + r
        t_out = t_turn + self.turn_time
        # d_in: cruise, then brake; int_0^x v_r (1 - smoothstep) = v_r r (x - S(x)), which
        # stays at v_r r / 2 for x >= 1 because S continues linearly.
        x_in = jnp.maximum((t - a) / r, 0.0)
        d_in = self.speed * (jnp.minimum(t, a) + r * (x_in - _smoothstep_integral(x_in)))
        d_out = self.speed * r * _smoothstep_integral((t - t_out) / r)
        phi = self.angle * smoothstep((t - t_turn) / self.turn_time)
        return jnp.stack([phi, d_in, d_out])

    def position(self, t: Any) -> tuple[Any, Any]:
        _, d_in, d_out = self._profiles(t)
        return d_in + d_out * jnp.cos(self.angle), d_out * jnp.sin(self.angle)

    def sample(self, t: Any) -> RefSample:
        prof, d1, d2, _ = _derivatives(self._profiles, t)
        (phi, d_in, d_out), (omega, v_in, v_out), (domega, a_in, a_out) = prof, d1, d2
        return RefSample(
            X=d_in + d_out * jnp.cos(self.angle),
            Y=d_out * jnp.sin(self.angle),
            phi=phi,
            v=v_in + v_out,
            omega=omega,
            dv=a_in + a_out,
            domega=domega,
        )

    def validate(self) -> None:
        _positive(speed=self.speed, ramp_time=self.ramp_time, turn_time=self.turn_time)
        if not self.approach >= 0:
            raise ValueError(f"approach: must be >= 0, got {self.approach!r}")
        if self.angle == 0:
            raise ValueError('angle: must be != 0 (use kind = "line" for no turn)')


#: ``[reference] kind`` -> path class. The other keys of ``[reference]`` are its fields.
PATHS: dict[str, type] = {
    "paper_sine": PaperSine,
    "line": Line,
    "circle": Circle,
    "figure_eight": FigureEight,
    "duct_route": DuctRoute,
    "pivot_turn": PivotTurn,
}

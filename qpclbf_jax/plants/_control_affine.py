r"""A generic control-affine plant $\dot x = f(x) + g(x)u$, with optional linearly parametrised uncertainty.

$$f(x) = f_0(x) + Y(x)\,\theta_f,\qquad g(x) = g_0(x) + \sum_i \theta_{g,i}\,G_i(x),\qquad \theta = [\theta_f;\ \theta_g]$$

Every controller of the generic layer (`qpclbf_jax.controllers.QPController`) reads a plant through
`f`, `g` and, for the adaptive layers, `uncertainty_regressor` $F(x, u) = \partial\dot x/\partial\theta$. The
thesis's own plant classes keep their classes; `control_affine_view` maps any of them into this form
without rewriting them, and `euler_lagrange` builds one from a Lagrangian.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from .._linalg import matvec
from .._interfaces import AbstractPlant
from .._misc import as_float


def _shape(fn_name, fn, *args):
    try:
        return eqx.filter_eval_shape(fn, *args)
    except Exception as err:  # re-raised with the field named, the original chained
        raise ValueError(f"ControlAffinePlant.{fn_name} failed on a dummy state: {err}") from err


class ControlAffinePlant(AbstractPlant):
    r"""$\dot x = f_0(x) + Y(x)\theta_f + (g_0(x) + \sum_i\theta_{g,i}G_i(x))\,u + D(x)\,d$.

    The functions take `(x, params)`; `params` (any PyTree of arrays) and `theta` are traced leaves,
    so a batch of plants is a `jax.vmap` over them and gradients with respect to them exist. The
    functions themselves are static. Shapes are checked at construction by `eqx.filter_eval_shape`
    on a dummy state (nothing is computed); a wrong shape raises `ValueError` naming the field.

    Attributes:
        drift: $f_0(x, p)$, `(n,) -> (n,)`.
        input_matrix: $g_0(x, p)$, `(n,) -> (n, m)`.
        params: The parameters `p` passed to every function (traced).
        regressor: $Y(x, p)$, `(n,) -> (n, p_f)`, or `None` (no drift uncertainty).
        input_regressors: $[G_1, \dots, G_{p_g}](x, p)$ stacked, `(n,) -> (p_g, n, m)`, or `None`.
        theta: $\theta = [\theta_f; \theta_g]$, shape `(p_f + p_g,)` (the true values for a plant,
            the estimate for a model); empty without uncertainty.
        disturbance_matrix: $D(x, p)$, `(n,) -> (n, k)`; `None` means matched, $D = g_0$ ($k = m$).
        state_dim: $n$ (static).
        input_dim: $m$ (static).
        disturbance_dim: $k$ (static).
    """

    drift: Callable
    input_matrix: Callable
    state_dim: int = eqx.field(static=True)
    input_dim: int = eqx.field(static=True)
    params: PyTree = None
    regressor: Callable | None = None
    input_regressors: Callable | None = None
    theta: Float[Array, " p"] = eqx.field(converter=as_float, default=())
    disturbance_matrix: Callable | None = None
    disturbance_dim: int = eqx.field(static=True, default=-1, kw_only=True)

    def __post_init__(self):
        if self.disturbance_dim == -1:  # matched by default
            self.disturbance_dim = self.disturbance_dim_default()

    def disturbance_dim_default(self) -> int:
        """$k = m$ for a matched disturbance, else the column count of `disturbance_matrix`."""
        if self.disturbance_matrix is None:
            return self.input_dim
        return _shape("disturbance_matrix", self.disturbance_matrix, jnp.zeros((self.state_dim,)), self.params).shape[-1]

    def __check_init__(self):
        n, m = self.state_dim, self.input_dim
        for name, value in (("state_dim", n), ("input_dim", m)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ControlAffinePlant.{name} must be an int >= 1, got {value!r}.")
        x = jnp.zeros((n,))
        checks = [("drift", self.drift, (n,)), ("input_matrix", self.input_matrix, (n, m))]
        p_f = p_g = 0
        if self.regressor is not None:
            shape = _shape("regressor", self.regressor, x, self.params).shape
            if len(shape) != 2 or shape[0] != n:
                raise ValueError(f"ControlAffinePlant.regressor must return shape ({n}, p_f), got {shape}.")
            p_f = shape[1]
        if self.input_regressors is not None:
            shape = _shape("input_regressors", self.input_regressors, x, self.params).shape
            if len(shape) != 3 or shape[1:] != (n, m):
                raise ValueError(f"ControlAffinePlant.input_regressors must return shape (p_g, {n}, {m}), got {shape}.")
            p_g = shape[0]
        if self.disturbance_matrix is not None:
            checks.append(("disturbance_matrix", self.disturbance_matrix, (n, self.disturbance_dim)))
        for name, fn, expected in checks:
            shape = _shape(name, fn, x, self.params).shape
            if shape != expected:
                raise ValueError(f"ControlAffinePlant.{name} must return shape {expected} for n = {n}, m = {m}, got {shape}.")
        if jnp.shape(self.theta) != (p_f + p_g,):
            raise ValueError(
                f"ControlAffinePlant.theta must have shape ({p_f + p_g},) = (p_f + p_g,) for the regressors given, "
                f"got {jnp.shape(self.theta)}."
            )

    # ------------------------------------------------------------------ the uncertain parts
    @property
    def num_drift_parameters(self) -> int:
        """$p_f$, the length of $\\theta_f$."""
        if self.regressor is None:
            return 0
        return jax.eval_shape(self.regressor, jnp.zeros((self.state_dim,)), self.params).shape[1]

    def nominal_drift(self, x: Float[Array, " n"]) -> Float[Array, " n"]:
        r"""$f_0(x)$."""
        return jnp.asarray(self.drift(x, self.params), x.dtype)

    def nominal_input_matrix(self, x: Float[Array, " n"]) -> Float[Array, "n m"]:
        r"""$g_0(x)$."""
        return jnp.asarray(self.input_matrix(x, self.params), x.dtype)

    def f(self, x: Float[Array, " n"]) -> Float[Array, " n"]:
        r"""$f(x) = f_0(x) + Y(x)\theta_f$."""
        out = self.nominal_drift(x)
        if self.regressor is not None:
            p_f = self.num_drift_parameters
            out = out + matvec(self.regressor(x, self.params), self.theta[:p_f].astype(x.dtype))
        return out

    def g(self, x: Float[Array, " n"]) -> Float[Array, "n m"]:
        r"""$g(x) = g_0(x) + \sum_i\theta_{g,i}G_i(x)$."""
        out = self.nominal_input_matrix(x)
        if self.input_regressors is not None:
            theta_g = self.theta[self.num_drift_parameters:].astype(x.dtype)
            out = out + jnp.tensordot(theta_g, self.input_regressors(x, self.params), axes=1)
        return out

    def uncertainty_regressor(self, x: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, "n p"]:
        r"""$F(x, u) = \partial\dot x/\partial\theta = [Y(x),\ G_1(x)u, \dots, G_{p_g}(x)u]$, so $\dot x = f_0 + g_0u + F\theta$."""
        blocks = [jnp.zeros((self.state_dim, 0), x.dtype)]
        if self.regressor is not None:
            blocks.append(jnp.asarray(self.regressor(x, self.params), x.dtype))
        if self.input_regressors is not None:
            blocks.append(jnp.einsum("inm,m->ni", self.input_regressors(x, self.params), u))
        return jnp.concatenate(blocks, axis=1)

    def with_theta(self, theta: Float[Array, " p"]) -> "ControlAffinePlant":
        r"""The same plant with $\theta$ replaced (a model built from an estimate $\hat\theta$)."""
        return eqx.tree_at(lambda p: p.theta, self, jnp.asarray(theta))

    def vector_field(self, t, x, u, d):
        r"""$\dot x = f(x) + g(x)u + D(x)d$."""
        del t
        if self.disturbance_matrix is None:
            D = self.nominal_input_matrix(x)  # matched: d enters like u through the nominal g_0
        else:
            D = jnp.asarray(self.disturbance_matrix(x, self.params), x.dtype)
        return self.f(x) + matvec(self.g(x), u.astype(x.dtype)) + matvec(D, d.astype(x.dtype))


# ---------------------------------------------------------------------- views of existing plants
def _second_order_view(plant, uncertain: bool) -> ControlAffinePlant:
    # (2.5): x1' = x2, x2' = f(x) + b u + d, with f(x) = theta^T Phi(x) when `uncertain`.
    if uncertain:
        r = jax.eval_shape(plant.regressor, jnp.zeros((2,))).shape[0]
        return ControlAffinePlant(
            drift=lambda x, p: jnp.stack([x[1], jnp.zeros_like(x[1])]),
            input_matrix=lambda x, p: jnp.stack([jnp.zeros_like(x[0]), p.input_gain(x) + jnp.zeros_like(x[0])])[:, None],
            regressor=lambda x, p: jnp.concatenate([jnp.zeros((1, r), x.dtype), p.regressor(x)[None, :]]),
            params=plant, theta=plant.theta, state_dim=2, input_dim=1,
        )
    return ControlAffinePlant(
        drift=lambda x, p: jnp.stack([x[1], p.drift(x)]),
        input_matrix=lambda x, p: jnp.stack([jnp.zeros_like(x[0]), p.input_gain(x) + jnp.zeros_like(x[0])])[:, None],
        params=plant, state_dim=2, input_dim=1,
    )


def _isolated_view(plant, uncertain: bool) -> ControlAffinePlant:
    # (5.1): chain X' = [X_2..X_n, a^T phi(X) + b phi_g(X) u + d]; theta = [a; b] when `uncertain`.
    n = plant.order

    def chain(x):
        return jnp.concatenate([x[1:], jnp.zeros((1,), x.dtype)])

    def last(x, value):
        return jnp.zeros((n,), x.dtype).at[-1].set(value)

    if uncertain:
        return ControlAffinePlant(
            drift=lambda x, p: chain(x),
            input_matrix=lambda x, p: jnp.zeros((n, 1), x.dtype),
            regressor=lambda x, p: jnp.zeros((n, p.regressor(x).shape[0]), x.dtype).at[-1].set(p.regressor(x)),
            input_regressors=lambda x, p: last(x, p.gain_function(x))[None, :, None],
            params=plant, theta=jnp.concatenate([plant.a, plant.b[None]]), state_dim=n, input_dim=1,
            disturbance_matrix=lambda x, p: last(x, 1.0)[:, None],
        )
    return ControlAffinePlant(
        drift=lambda x, p: chain(x) + last(x, jnp.dot(p.a, p.regressor(x))),
        input_matrix=lambda x, p: last(x, p.b * p.gain_function(x))[:, None],
        params=plant, state_dim=n, input_dim=1, disturbance_matrix=lambda x, p: last(x, 1.0)[:, None],
    )


def _vector_field_view(plant) -> ControlAffinePlant:
    # Any time-invariant control-affine AbstractPlant: f(x) = F(0, x, 0, 0), g(x) = dF/du (exact: F is affine in u).
    n, m, k = plant.state_dim, plant.input_dim, plant.disturbance_dim

    def field(x, u, d, p):
        return p.vector_field(jnp.zeros((), x.dtype), x, u, d)

    return ControlAffinePlant(
        drift=lambda x, p: field(x, jnp.zeros((m,), x.dtype), jnp.zeros((k,), x.dtype), p),
        input_matrix=lambda x, p: jax.jacfwd(lambda u: field(x, u, jnp.zeros((k,), x.dtype), p))(jnp.zeros((m,), x.dtype)),
        disturbance_matrix=lambda x, p: jax.jacfwd(lambda d: field(x, jnp.zeros((m,), x.dtype), d, p))(jnp.zeros((k,), x.dtype)),
        params=plant, state_dim=n, input_dim=m, disturbance_dim=k,
    )


def control_affine_view(plant: AbstractPlant, uncertain: bool = False) -> ControlAffinePlant:
    r"""The plant as a `ControlAffinePlant`, without rewriting its class (its fields become `params`).

    - Chapter 2's class (2.5) (`AbstractSecondOrderPlant`): with `uncertain=True` the drift is
      $Y(x)\theta$ with $Y = [0;\ \Phi(x)^T]$ and $\theta$ the plant's `theta` (pendulum).
    - Chapter 5's isolated class (5.1): with `uncertain=True`, $\theta = [a; b]$, $Y = e_n\varphi(X)^T$
      and $G_1 = e_n\phi(X)$ (the physical, linear parametrisation; FCL estimates $\Theta = [1/b; a/b]$).
    - Any other plant (Euler–Lagrange, series-elastic chains, ...): $f(x) = F(0, x, 0, 0)$ and
      $g(x) = \partial F/\partial u$ by `jax.jacfwd` (exact, since every plant of the library is affine
      in $u$; the plant must not depend on time).

    Args:
        plant: Any `AbstractPlant` of the library.
        uncertain: Expose the linear parametrisation (classes (2.5) and (5.1) only).

    Returns:
        A `ControlAffinePlant` whose `vector_field` equals the plant's.

    Raises:
        ValueError: `uncertain=True` for a class without a known linear parametrisation.
    """
    from ._base import AbstractSecondOrderPlant
    from ._mass_damper import AbstractIsolatedPlant

    if isinstance(plant, ControlAffinePlant):
        return plant
    if isinstance(plant, AbstractSecondOrderPlant):
        if uncertain and not hasattr(plant, "theta"):
            raise ValueError(f"control_affine_view: {type(plant).__name__} has no `theta` for uncertain=True.")
        return _second_order_view(plant, uncertain)
    if isinstance(plant, AbstractIsolatedPlant):
        return _isolated_view(plant, uncertain)
    if uncertain:
        raise ValueError(
            f"control_affine_view: uncertain=True needs a class with a known linear parametrisation "
            f"(AbstractSecondOrderPlant, AbstractIsolatedPlant), got {type(plant).__name__}; "
            f"build a ControlAffinePlant with `regressor` instead."
        )
    return _vector_field_view(plant)


def euler_lagrange(
    lagrangian: Callable,
    input_matrix: Callable,
    num_dof: int,
    num_inputs: int,
    params: PyTree = None,
    dissipation: Callable | None = None,
    **kwargs,
) -> ControlAffinePlant:
    r"""A `ControlAffinePlant` from a Lagrangian $\mathcal L(q, \dot q, p)$: $x = [q; \dot q]$.

    $M(q) = \partial^2\mathcal L/\partial\dot q^2$ and the Euler–Lagrange equations
    $M\ddot q = \partial\mathcal L/\partial q - (\partial^2\mathcal L/\partial\dot q\,\partial q)\dot q - D(q,\dot q) + B(q)u$
    give $f = [\dot q;\ M^{-1}(\ldots)]$, $g = [0;\ M^{-1}B]$, all by autodiff.

    Args:
        lagrangian: $\mathcal L(q, \dot q, p)$, scalar.
        input_matrix: $B(q, p)$, shape `(num_dof, num_inputs)`.
        num_dof: Number of generalised coordinates (static).
        num_inputs: Number of inputs (static).
        params: Parameters passed to every function (traced).
        dissipation: Optional non-conservative force $D(q, \dot q, p)$ (e.g. friction), `(num_dof,)`.
        **kwargs: Passed on to `ControlAffinePlant` (`regressor`, `theta`, ...).

    Returns:
        The plant, with `state_dim = 2 num_dof`.
    """
    n = int(num_dof)

    def mass(q, p):
        return jax.hessian(lagrangian, argnums=1)(q, jnp.zeros_like(q), p)

    def drift(x, p):
        q, qd = x[:n], x[n:]
        dL_dq = jax.grad(lagrangian, argnums=0)(q, qd, p)
        # d/dt dL/dqdot = M qddot + (d^2 L / dqdot dq) qdot
        mixed = jax.jacfwd(jax.grad(lagrangian, argnums=1), argnums=0)(q, qd, p)
        rhs = dL_dq - mixed @ qd
        if dissipation is not None:
            rhs = rhs - dissipation(q, qd, p)
        return jnp.concatenate([qd, jnp.linalg.solve(mass(q, p), rhs)])

    def g(x, p):
        q = x[:n]
        B = jnp.asarray(input_matrix(q, p), x.dtype)
        return jnp.concatenate([jnp.zeros((n, B.shape[1]), x.dtype), jnp.linalg.solve(mass(q, p), B)])

    return ControlAffinePlant(drift=drift, input_matrix=g, params=params, state_dim=2 * n, input_dim=int(num_inputs), **kwargs)

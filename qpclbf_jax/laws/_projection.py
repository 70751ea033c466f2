r"""The projection operator of Definition 16 (4.7), shared by Chapters 3 and 4.

$$\mathrm{Proj}(\mathcal X, \mathcal Y) = \begin{cases}
\mathcal Y - \dfrac{\nabla g\,\nabla g^T}{\lVert\nabla g\rVert^2}\,\mathcal Y\,g(\mathcal X) & g(\mathcal X) > 0 \wedge \mathcal Y^T\nabla g > 0\\
\mathcal Y & \text{otherwise}\end{cases},\qquad
g(\mathcal X) = \frac{\mathcal X^T\mathcal X - \mathcal X_{max}^2}{\nu\,\mathcal X_{max}^2}.$$

Used as $\dot{\mathcal X} = \mathrm{Proj}(\mathcal X, \mathcal Y)$ it keeps
$\lVert\mathcal X\rVert \le \mathcal X_{max}\sqrt{1+\nu}$ (property (i), given $\lVert\mathcal X(0)\rVert \le
\mathcal X_{max}$) and satisfies $-\tilde{\mathcal X}^T(\mathcal Y - \mathrm{Proj}(\mathcal X,\mathcal Y)) \le 0$
(property (ii)). The scalar case is $\mathrm{Proj}(k, y) = y(1 - g(k))$ if $g(k) > 0$ and $yk > 0$.

References:
    Lavretsky & Wise, *Robust and Adaptive Control*, Springer 2013, §11.4 (the same operator).
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_inexact


def projection_function(parameter: Float[ArrayLike, " *p"], bound: Float[ArrayLike, ""], tolerance: Float[ArrayLike, ""]):
    r"""$g(\mathcal X) = (\mathcal X^T\mathcal X - \mathcal X_{max}^2)/(\nu\mathcal X_{max}^2)$ and its gradient."""
    x = as_inexact(parameter)
    scale = tolerance * bound**2
    g = (jnp.sum(x * x) - bound**2) / scale
    return g, 2.0 * x / scale


def projection(
    parameter: Float[ArrayLike, " *p"],
    update: Float[ArrayLike, " *p"],
    bound: Float[ArrayLike, ""],
    tolerance: Float[ArrayLike, ""],
) -> Float[Array, " *p"]:
    r"""$\mathrm{Proj}(\mathcal X, \mathcal Y)$ of (4.7), for a scalar or vector parameter.

    Args:
        parameter: $\mathcal X$, the adapted quantity (e.g. a robust gain $K_r$).
        update: $\mathcal Y$, the unprojected rate.
        bound: $\mathcal X_{max} > 0$.
        tolerance: $\nu > 0$; the invariant ball has radius $\mathcal X_{max}\sqrt{1+\nu}$.

    Returns:
        The projected rate, the same shape as `update`.
    """
    x, y = as_inexact(parameter), as_inexact(update)
    g, grad_g = projection_function(x, bound, tolerance)
    outward = jnp.sum(y * grad_g)
    active = (g > 0) & (outward > 0)
    # Double where: ‖∇g‖ = 0 only at X = 0, where g < 0, but its branch must not produce NaN gradients.
    norm2 = jnp.where(active, jnp.sum(grad_g * grad_g), 1.0)
    projected = y - grad_g * (outward / norm2) * g
    return jnp.where(active, projected, y)

r"""The fixed-capacity history stack of concurrent learning (Remark 5, Remark 9, (5.37)).

Every CL-type law of the library (CL (2.41), NN-CL (2.61), CL on $[P, \Delta B]$ (3.39), RBF-CL
(4.47), FCL (5.35)) records data points $(\Phi_i, y_i)$ — a regressor matrix $\Phi_i \in
\mathbb R^{q\times r}$ and a target $y_i \in \mathbb R^q$ ($q = 1$ for scalar outputs) — on this one
stack. Shapes are static: `capacity` slots with a validity mask.

Recording (spec Ch.2 §4.3, Chowdhary & Johnson's singular-value-maximising rule):

1. reject a candidate with $\lVert\Phi_c\rVert \le 10^{-9}$ (guard, spec §8 #30);
2. novelty test (5.37): reject unless $\lVert\Phi_c - \Phi_{last}\rVert^2 / \lVert\Phi_c\rVert \ge \varepsilon$
   ($\Phi_{last}$ = the last point stored; Frobenius norms);
3. while not full, append;
4. when full, try the candidate in place of each stored point and keep the replacement that
   maximises $\sigma_{min}$; replace only if that beats the current $\sigma_{min}$ (so a
   replacement never lowers $\sigma_{min}$).

Here $\sigma_{min} = \sqrt{\lambda_{min}(\sum_i \Phi_i^T\Phi_i)}$ over the valid points (for $q = 1$
the smallest singular value of $Z = [\Phi_1^T, \ldots, \Phi_m^T] \in \mathbb R^{r\times m}$, 0 until
$r$ independent points are stored). Recording decisions are discrete, so they carry no gradient
(`stop_gradient`); the stored values do.

Optional consistency gate (opt-in per controller, `PredictionErrorGate`): the novelty test above admits a point
*because* it differs from the last one, so a point taken while an unmodelled disturbance acts (a push adds
$Bd_a$ to the target of Ch.3 (3.40)) is the likeliest to be stored, and it then biases every later CL step.
The gate rejects a candidate whose prediction error against the current estimate,
$\lVert\Phi_c\hat\theta - y_c\rVert$, exceeds `factor` times a running RMS of the earlier candidates' errors.
The running scale is a mean square of the *admitted* candidates' errors; a rejected candidate only inflates it by
the factor $1 + \lambda$, so a disturbance lasting $n$ candidates raises the limit by $(1+\lambda)^{n/2}$ (a 1 s push
at one candidate per 60 ms: ×1.5), while a lasting rise of the error level is admitted again after
$\log(\text{rise}^2/\kappa^2)/\log(1+\lambda)$ candidates, so the gate cannot lock the stack out for good. It is causal
(no push times) and costs one residual per candidate.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._linalg import matmul, matvec, min_last

_NORM_GUARD = 1e-9


def _rows(regressors):
    # The stored rows of all points, (m q, r): every sum over the stack below is a product with this matrix, which
    # `_linalg` unrolls for the few-slot stacks of Chapter 2 (under vmap an XLA dot is a kernel of its own per step).
    return jnp.reshape(regressors, (-1, regressors.shape[-1]))


def _information(regressors, mask):
    # H = Σ_i mask_i Φ_iᵀ Φ_i  (r × r)
    weighted = regressors * mask[:, None, None].astype(regressors.dtype)
    return matmul(_rows(weighted).T, _rows(regressors))


def min_eigenvalue(H: Float[Array, "r r"], sweeps: int | None = None) -> Float[Array, ""]:
    r"""Smallest eigenvalue of a small symmetric matrix, in straight-line elementwise code.

    `jnp.linalg.eigvalsh` is a LAPACK call on CPU whose per-call overhead dominates a closed
    loop that evaluates it `capacity + 1` times per sample; here r = 1, 2 use the closed form
    and larger r a fixed number of cyclic Jacobi sweeps (quadratically convergent), which XLA
    fuses and vmaps. The default `sweeps = min(r + 1, 8)` reaches round-off: on 3,000 random
    information matrices $Z^TZ$ with column scales over six decades, per r = 3..6 the largest
    error was below 5e-16 of $\lambda_{max}$ with r + 1 sweeps (and 2e-10 to 5e-5 with one fewer for r >= 4).
    """
    r = H.shape[0]
    if r == 1:
        return H[0, 0]
    if r == 2:
        a, b, c = H[0, 0], H[0, 1], H[1, 1]
        return 0.5 * (a + c) - jnp.sqrt(0.25 * (a - c) ** 2 + b**2)
    if r > 8:
        # The unrolled sweeps have r(r-1)/2 rotations each: for the RBF features of Chapter 4 (r = 26) that is
        # thousands of straight-line ops per call, and XLA's compile time explodes; LAPACK is the cheaper trade there.
        return jnp.linalg.eigvalsh(0.5 * (H + H.T))[0]
    sweeps = min(r + 1, 8) if sweeps is None else sweeps
    pairs = [(p, q) for p in range(r - 1) for q in range(p + 1, r)]

    def sweep(_, A):
        for p, q in pairs:  # static: one cyclic Jacobi sweep
            app, aqq, apq = A[p, p], A[q, q], A[p, q]
            small = jnp.abs(apq) < 1e-300
            theta = (aqq - app) / jnp.where(small, 1.0, 2.0 * apq)
            t = jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta**2 + 1.0))
            t = jnp.where(small, 0.0, jnp.where(theta == 0, 1.0, t))
            c = 1.0 / jnp.sqrt(t**2 + 1.0)
            sn = t * c
            # A <- Jᵀ A J with the rotation J in the (p, q) plane: only rows/columns p, q change.
            row_p, row_q = A[p], A[q]
            A = A.at[p].set(c * row_p - sn * row_q).at[q].set(sn * row_p + c * row_q)
            col_p, col_q = A[:, p], A[:, q]
            A = A.at[:, p].set(c * col_p - sn * col_q).at[:, q].set(sn * col_p + c * col_q)
        return A

    # unroll=True: straight-line sweeps fuse; a rolled loop costs a dozen kernels per rotation per sweep.
    A = jax.lax.fori_loop(0, sweeps, sweep, 0.5 * (H + H.T), unroll=True)
    return min_last(jnp.diagonal(A), jnp.inf)


def _sigma_min(regressors, mask):
    H = jax.lax.stop_gradient(_information(regressors, mask))
    return jnp.sqrt(jnp.maximum(min_eigenvalue(H), 0.0))


class PredictionErrorGate(eqx.Module):
    r"""Running scale of CL prediction errors, and the test that keeps inconsistent candidates out (module docstring).

    Attributes:
        scale_sq: Running mean square $s^2$ of the admitted candidates' errors (inflated by rejections).
        initialised: Whether a candidate was tested yet (the first one sets the scale and is admitted).
    """

    scale_sq: Float[Array, ""]
    initialised: Bool[Array, ""]

    @classmethod
    def empty(cls, dtype=float) -> "PredictionErrorGate":
        """A gate that has seen no candidate."""
        return cls(scale_sq=jnp.zeros((), dtype), initialised=jnp.asarray(False))

    def test(self, residual: Float[Array, " q"], factor: Float[Array, ""], rate: Float[Array, ""],
             enabled: Bool[Array, ""] = True) -> tuple["PredictionErrorGate", Bool[Array, ""]]:
        r"""Test one candidate's prediction error $r = \Phi_c\hat\theta - y_c$; returns the new gate and whether it passed.

        Passes when $\lVert r\rVert \le \kappa s$ ($\kappa$ = `factor`), or for the first candidate. The scale then
        moves by $s^2 \leftarrow (1-\lambda)s^2 + \lambda\lVert r\rVert^2$ if it passed and $s^2 \leftarrow (1+\lambda)s^2$ if not
        ($\lambda$ = `rate`); a disabled call changes nothing and returns False.
        """
        r2 = jax.lax.stop_gradient(jnp.sum(jnp.square(residual))).astype(self.scale_sq.dtype)
        limit = factor**2 * jnp.maximum(self.scale_sq, jnp.finfo(self.scale_sq.dtype).tiny)
        passed = ~self.initialised | (r2 <= limit)
        updated = jnp.where(passed, (1.0 - rate) * self.scale_sq + rate * r2, (1.0 + rate) * self.scale_sq)
        updated = jnp.where(self.initialised, updated, r2)
        enabled = jnp.asarray(enabled)
        new = PredictionErrorGate(scale_sq=jnp.where(enabled, updated, self.scale_sq),
                                  initialised=self.initialised | enabled)
        return new, enabled & passed


class HistoryStack(eqx.Module):
    r"""Recorded data points of concurrent learning, with a validity mask.

    Attributes:
        regressors: $\Phi_i$, shape `(capacity, q, r)`.
        targets: $y_i$, shape `(capacity, q)`.
        mask: Which slots hold a point.
        last: The regressor of the last point stored (reference of the novelty test).
        has_last: Whether anything was stored yet.
    """

    regressors: Float[Array, "m q r"]
    targets: Float[Array, "m q"]
    mask: Bool[Array, " m"]
    last: Float[Array, "q r"]
    has_last: Bool[Array, ""]

    @classmethod
    def empty(cls, capacity: int, regressor_shape: tuple[int, int], dtype=float) -> "HistoryStack":
        """An empty stack of `capacity` slots for regressors of shape `(q, r)`.

        Raises:
            ValueError: For a non-positive capacity or a malformed regressor shape.
        """
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"HistoryStack.capacity must be an int >= 1, got {capacity!r}.")
        if len(regressor_shape) != 2 or min(regressor_shape) < 1:
            raise ValueError(f"HistoryStack regressor_shape must be (q, r) with q, r >= 1, got {regressor_shape!r}.")
        q, r = regressor_shape
        return cls(
            regressors=jnp.zeros((capacity, q, r), dtype),
            targets=jnp.zeros((capacity, q), dtype),
            mask=jnp.zeros((capacity,), bool),
            last=jnp.zeros((q, r), dtype),
            has_last=jnp.asarray(False),
        )

    @property
    def capacity(self) -> int:
        """Number of slots."""
        return self.mask.shape[0]

    @property
    def count(self) -> Int[Array, ""]:
        """Number of stored points."""
        return jnp.sum(self.mask.astype(jnp.int32))

    def information(self) -> Float[Array, "r r"]:
        r"""$H = \sum_i \Phi_i^T\Phi_i$ over the stored points ($ZZ^T$ of Theorem 1)."""
        return _information(self.regressors, self.mask)

    def sigma_min(self) -> Float[Array, ""]:
        r"""$\sqrt{\lambda_{min}(H)}$: 0 until the stored regressors span $\mathbb R^r$."""
        return _sigma_min(self.regressors, self.mask)

    def rank(self, rtol: float = 1e-8) -> Int[Array, ""]:
        """Numerical rank of $H$ (rank $Z$ of Theorem 1)."""
        lam = jnp.linalg.eigvalsh(jax.lax.stop_gradient(self.information()))
        return jnp.sum((lam > rtol * jnp.maximum(lam[-1], 1e-300)).astype(jnp.int32))

    def normal_equations(self) -> tuple[Float[Array, "r r"], Float[Array, " r"]]:
        r"""$(H, b) = (\sum_i \Phi_i^T\Phi_i,\ \sum_i \Phi_i^Ty_i)$ over the stored points.

        $\sum_i \Phi_i^T(\Phi_i\hat\theta - y_i) = H\hat\theta - b$ for any estimate, so a law evaluated at
        every RK4 stage with the stack held costs $O(r^2)$ per stage instead of $O(mqr)$.
        """
        weight = self.mask[:, None].astype(self.targets.dtype)
        return self.information(), matvec(_rows(self.regressors).T, jnp.ravel(self.targets * weight))

    def history_term(self, parameters: Float[Array, " r"]) -> Float[Array, " r"]:
        r"""$\sum_i \Phi_i^T\hat\varepsilon_i = H\hat\theta - b$, with the *current* estimate."""
        H, b = self.normal_equations()
        # A matrix-vector product at every solver stage: left to XLA's dot. Unrolled (`_linalg.matvec`) it made the
        # vmapped QP-ARCLF Monte Carlo member 1.29x slower (CPU time, interleaved, one pinned core), where the
        # once-per-sample sums over the stack above, unrolled, cost nothing.
        return H @ parameters - b

    def residuals(self, parameters: Float[Array, " r"]) -> Float[Array, "m q"]:
        r"""$\Phi_i\hat\theta - y_i$ for every slot (zero in empty slots), with the *current* estimate."""
        predicted = jnp.reshape(matvec(_rows(self.regressors), parameters), self.targets.shape)
        return jnp.where(self.mask[:, None], predicted - self.targets, 0.0)

    def is_novel(self, regressor: Float[Array, "q r"], threshold: Float[Array, ""]) -> Bool[Array, ""]:
        r"""Steps 1–2 of recording (module docstring): $\lVert\Phi_c\rVert > 10^{-9}$ and the novelty test (5.37).

        `regressor` of shape `(q, r)` (a vector `(r,)` is read as `(1, r)`). Carries no gradient.
        """
        regressor = jax.lax.stop_gradient(jnp.reshape(regressor, self.last.shape).astype(self.regressors.dtype))
        flat, change = jnp.ravel(regressor), jnp.ravel(regressor - jax.lax.stop_gradient(self.last))
        norm = jnp.sqrt(jnp.sum(flat * flat))
        novelty = jnp.sum(change * change) / jnp.maximum(norm, _NORM_GUARD)
        return (norm > _NORM_GUARD) & (~self.has_last | (novelty >= threshold))

    def record(
        self,
        regressor: Float[Array, "q r"],
        target: Float[Array, " q"],
        threshold: Float[Array, ""],
        enabled: Bool[Array, ""] = True,
    ) -> tuple["HistoryStack", Bool[Array, ""]]:
        r"""Offer a candidate point; returns the new stack and whether it was stored.

        Args:
            regressor: $\Phi_c$, shape `(q, r)` (a vector `(r,)` is read as `(1, r)`).
            target: $y_c$, shape `(q,)` (a scalar is read as `(1,)`).
            threshold: $\varepsilon$ of the novelty test.
            enabled: If False the candidate is ignored (e.g. no smoothed target yet).
        """
        regressor = jnp.reshape(regressor, self.last.shape).astype(self.regressors.dtype)
        target = jnp.reshape(target, (self.targets.shape[1],)).astype(self.targets.dtype)
        reg_sg = jax.lax.stop_gradient(regressor)
        candidate_ok = jnp.asarray(enabled) & self.is_novel(reg_sg, threshold)

        full = jnp.all(self.mask)
        slots = jnp.arange(self.capacity)
        first_free = jnp.argmin(self.mask)  # index of the first False slot (when not full)
        # When full: σ_min with the candidate in slot j, for every j. The information matrix of
        # that trial is a rank-q update of the current one, H - Φ_jᵀΦ_j + Φ_cᵀΦ_c, which costs
        # O(m r²) instead of rebuilding m stacks (O(m² r²)); only its value when full is used.
        H = jax.lax.stop_gradient(self.information())
        stored = jax.lax.stop_gradient(self.regressors) * self.mask[:, None, None].astype(self.regressors.dtype)
        removed = jnp.sum(stored[:, :, :, None] * stored[:, :, None, :], axis=1)  # (m, r, r): Φ_jᵀΦ_j
        added = jnp.sum(reg_sg[:, :, None] * reg_sg[:, None, :], axis=0)  # Φ_cᵀΦ_c
        trial_information = H[None] - removed + self.mask[:, None, None] * added[None]
        trial = jnp.sqrt(jnp.maximum(jax.vmap(min_eigenvalue)(trial_information), 0.0))
        best = jnp.argmax(trial)
        improves = trial[best] > jnp.sqrt(jnp.maximum(min_eigenvalue(H), 0.0))
        slot = jnp.where(full, best, first_free)
        accepted = candidate_ok & (~full | improves)
        # One-hot selects rather than `buffer.at[slot].set`: under vmap a dynamic-index scatter
        # is a separate, unfused kernel per buffer on CPU; the select fuses with its neighbours.
        write = accepted & (slots == slot)

        def put(buffer, value):
            return jnp.where(jnp.reshape(write, (-1,) + (1,) * (buffer.ndim - 1)), value, buffer)

        new = HistoryStack(
            regressors=put(self.regressors, regressor[None]),
            targets=put(self.targets, target[None]),
            mask=self.mask | write,
            last=jnp.where(accepted, regressor, self.last),
            has_last=self.has_last | accepted,
        )
        return new, accepted

r"""The thesis's controllers as presets of the generic `QPController`.

Each preset builds the same QP as its specialised class, written on $u$ instead of the virtual
input $v$: the chain's CLF (`TrackingCLF` with the thesis's own `RESCLF` / `QuadraticCLF`), the
feedforward $u_{ref}$ at which $v = 0$ (`ChainFeedforward`), the weight $R = g_k^2$ that makes
$(u - u_{ref})^2R = v^2$ (`ChainInputWeight`), and the input bounds. The inner (adaptive) layers wrap
the specialised classes' own data-recording and update-law methods, so the two paths share one
implementation of every target, regressor and law; tests pin the presets to the specialised
classes to 1e-10.

- `qp_clf`: QP-CLF (2.40) (spec Ch.2 §6).
- `qp_arclf`: QP-ARCLF (2.40)–(2.42): `ARCLFLayer` wraps `QPARCLF._record` (difference or smoother
  targets, whatever pairing that class uses) and `QPARCLF.rate` (the CL law (2.41)).
- `fcl_qp_clbf`: the exponential QP-CLBF (5.39) with FCL (5.35): `FCLLayer` wraps `FCLQPCLBF.rate`
  (filters and law) and its law's `record`; the exponential ZCBF rows are generic `Barrier`s.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ..certificates import RESCLF, QuadraticCLF
from ..certificates._barriers import Barrier, TrackingCLF
from ..laws._filtered_cl import FilteredConcurrentLearning
from ..plants._base import AbstractSecondOrderPlant
from ..plants._control_affine import ControlAffinePlant, control_affine_view
from ..plants._mass_damper import AbstractIsolatedPlant
from ..sim._signals import AbstractReference
from ._fcl_qp_clbf import FCLQPCLBF, estimates_from_theta
from ._qp_arclf import QPARCLF
from ._qp_controller import AbstractLayer, ChainFeedforward, ChainInputWeight, QPController


def _chain2_model(model: AbstractSecondOrderPlant, b0, adaptive: bool, theta0=None) -> ControlAffinePlant:
    # Chapter 2's controller model: x1' = x2, x2' = v_ad(x) + b0 u, v_ad = f_nom(x) or theta^T Phi(x).
    b0 = jnp.asarray(b0, float)
    g = lambda x, p: jnp.stack([jnp.zeros_like(x[0]), p[1] + jnp.zeros_like(x[0])])[:, None]
    if not adaptive:
        return ControlAffinePlant(drift=lambda x, p: jnp.stack([x[1], p[0].drift(x)]), input_matrix=g,
                                  params=(model, b0), state_dim=2, input_dim=1)
    r = jax.eval_shape(model.regressor, jnp.zeros((2,))).shape[0]
    return ControlAffinePlant(
        drift=lambda x, p: jnp.stack([x[1], jnp.zeros_like(x[1])]), input_matrix=g,
        regressor=lambda x, p: jnp.concatenate([jnp.zeros((1, r), x.dtype), p[0].regressor(x)[None, :]]),
        params=(model, b0), theta=theta0, state_dim=2, input_dim=1,
    )


def qp_clf(reference: AbstractReference, model: AbstractSecondOrderPlant, clf: RESCLF, robust_gain, slack_weight,
           u_max, b0=1.0) -> QPController:
    r"""QP-CLF (2.40) through the generic path; same arguments as `QPCLF`.

    $K_r\lVert L_GV\rVert$ on $v$ is $(K_r/\lvert b_0\rvert)\lVert L_gV\rVert$ on $u$.
    """
    from ._siso_clf_baselines import QPCLF

    QPCLF(reference=reference, model=model, clf=clf, robust_gain=robust_gain, slack_weight=slack_weight, u_max=u_max, b0=b0)  # validates
    return QPController(
        model=_chain2_model(model, b0, adaptive=False),
        clfs=(TrackingCLF(clf, reference, robust_gain=jnp.asarray(robust_gain, float) / jnp.abs(jnp.asarray(b0, float))),),
        nominal=ChainFeedforward(reference, 2), input_weight=ChainInputWeight(2),
        slack_weights=slack_weight, u_max=u_max,
    )


class ARCLFLayer(AbstractLayer):
    r"""QP-ARCLF's CL inner layer (2.41)–(2.42) as a layer: `QPARCLF`'s own recording and law.

    Continuous state $\hat\theta$; discrete state `CLDiscreteState`. The model the rows see is the
    controller model with $\theta = \hat\theta$ ($v_{ad} = \hat\theta^T\Phi$).

    Attributes:
        inner: The `QPARCLF` whose inner-layer settings (gains, stack, targets) are used.
    """

    inner: QPARCLF

    def init(self, t0, x0, model):
        """`QPARCLF.init`."""
        return self.inner.init(t0, x0)

    def adapt_model(self, model, continuous):
        r"""$\theta = \hat\theta$."""
        return model.with_theta(continuous)

    def before_solve(self, t, x, continuous, discrete, model, controller):
        """`QPARCLF._record`: commit the point whose acceleration became known."""
        discrete, stack, smoothing = self.inner._record(discrete, t, x)
        return discrete, (stack, smoothing)

    def after_solve(self, t, x, u, continuous, discrete, scratch, model, controller):
        """The pending sample (and the smoother's fixed point): `QPARCLF._keep_sample`."""
        stack, smoothing = scratch
        return self.inner._keep_sample(discrete, stack, smoothing, t, x, self.inner.model.regressor(x), u[0])

    def rate(self, t, x, u, continuous, discrete, model, controller):
        """`QPARCLF.rate` (2.41)."""
        return self.inner.rate(t, x, u, continuous, discrete)


def qp_arclf(reference: AbstractReference, model: AbstractSecondOrderPlant, clf: RESCLF, robust_gain, slack_weight,
             u_max, eta_a, eta_b, theta0, b0=1.0, **options) -> QPController:
    """QP-ARCLF (§2.3.2) through the generic path; same arguments as `QPARCLF` (`options`: its keywords)."""
    inner = QPARCLF(reference=reference, model=model, clf=clf, robust_gain=robust_gain, slack_weight=slack_weight,
                    u_max=u_max, eta_a=eta_a, eta_b=eta_b, theta0=theta0, b0=b0, **options)
    return QPController(
        model=_chain2_model(model, b0, adaptive=True, theta0=inner.theta0),
        clfs=(TrackingCLF(clf, reference, robust_gain=inner.robust_gain / jnp.abs(inner.b0)),),
        nominal=ChainFeedforward(reference, 2), input_weight=ChainInputWeight(2),
        slack_weights=slack_weight, u_max=u_max, layers=(ARCLFLayer(inner),),
    )


class FCLLayer(AbstractLayer):
    r"""Chapter 5's FCL inner layer (5.32)–(5.37) as a layer: `FCLQPCLBF`'s own filters, law and recording.

    Continuous state `FCLState` ($\hat\Theta$ and the filters); discrete state the stack. The model
    the rows see is the physical one with $(\hat a, \hat b) = (\hat\Theta_{2:}/\hat\Theta_1, 1/\hat\Theta_1)$.

    Attributes:
        inner: The `FCLQPCLBF` whose inner-layer settings are used.
    """

    inner: FCLQPCLBF

    def init(self, t0, x0, model):
        """`FCLQPCLBF.init`."""
        return self.inner.init(t0, x0)

    def adapt_model(self, model, continuous):
        r"""$\theta = [\hat a;\ \hat b]$ from $\hat\Theta$."""
        a, b = estimates_from_theta(continuous.theta_hat)
        return model.with_theta(jnp.concatenate([a, b[None]]))

    def after_solve(self, t, x, u, continuous, discrete, scratch, model, controller):
        """The recording policy (5.37) on $(Y_f, z)$ at the sample, as `FCLQPCLBF.sample` applies it."""
        inner = self.inner
        Y_f = inner.law.filtered_regressor(x, continuous.filters)
        period = inner.record_period
        phase = t / jnp.where(period > 0, period, 1.0)
        due = (period <= 0) | (jnp.abs(phase - jnp.round(phase)) < 1e-6)
        return jax.lax.cond(due, lambda s: inner.law.record(s, Y_f, continuous.filters.z)[0], lambda s: s, discrete)

    def rate(self, t, x, u, continuous, discrete, model, controller):
        """`FCLQPCLBF.rate`: (5.35) and the filter ODEs."""
        return self.inner.rate(t, x, u, continuous, discrete)


def fcl_qp_clbf(reference: AbstractReference, model: AbstractIsolatedPlant, clf: QuadraticCLF,
                law: FilteredConcurrentLearning, theta0, **options) -> QPController:
    r"""FCL exponential QP-CLBF (5.39) through the generic path; same arguments as `FCLQPCLBF`.

    The eZCBF rows for $\underline x \le X_1 \le \bar x$ become two exponential `Barrier`s of relative
    degree $n$ on the certainty-equivalent model (their $h^{(n)} = x_d^{(n)} + v$ is (5.24)).

    Raises:
        ValueError: For `measurement_noise` (pass noise to `simulate` on this path).
    """
    inner = FCLQPCLBF(reference=reference, model=model, clf=clf, law=law, theta0=theta0, **options)
    if inner.measurement_noise is not None:
        raise ValueError("fcl_qp_clbf: measurement_noise is not supported on the generic path; pass it to `simulate`.")
    n = model.order
    a, b = estimates_from_theta(inner.theta0)
    cmodel = control_affine_view(model, uncertain=True).with_theta(jnp.concatenate([a, b[None]]))
    barriers = ()
    if inner.enforce_barriers:
        barriers = (
            Barrier(lambda x, p: p - x[0], inner.barrier_gains, relative_degree=n, params=inner.barrier_upper, form="exponential"),
            Barrier(lambda x, p: x[0] - p, inner.barrier_gains, relative_degree=n, params=inner.barrier_lower, form="exponential"),
        )
    return QPController(
        model=cmodel, clfs=(TrackingCLF(clf, reference, error_sign="state_minus_reference"),), barriers=barriers,
        nominal=ChainFeedforward(reference, n), input_weight=ChainInputWeight(n),
        slack_weights=inner.slack_weight, u_max=inner.u_max, layers=(FCLLayer(inner),),
    )

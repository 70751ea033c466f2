r"""The ultimate bounds of the thesis's Lyapunov theorems, as formulas of their constants.

Each function is one inequality of a proof, solved for the radius (or the rate) it guarantees, so that a
run can be checked against what the theorem *proves* and not only against another controller:

- Theorem 1 (QP-ARCLF, (2.51)): with $V = \tfrac12\tilde\theta^T\eta^{-1}\tilde\theta + \tfrac12\xi^TP_\gamma\xi$ (2.43),
  $\dot V \le -\lambda_{\min}(H)\lVert\tilde\theta\rVert^2 - \tfrac{\alpha_3}{2\gamma}\lambda_{\min}(P_\gamma)\lVert\xi\rVert^2
  + \lVert P_\gamma G\rVert\,(\bar\varepsilon_b + \bar\varepsilon_u - K_r)\,\lVert\xi\rVert$:
  `arclf_decay_rate` (the exponential case $K_r \ge \bar\varepsilon_b + \bar\varepsilon_u$) and `arclf_ultimate_radii`
  (the UUB case $K_r < \bar\varepsilon_b + \bar\varepsilon_u$).
- Theorem 2 (QP-ARCLBF, (2.80)–(2.82)): `arclbf_c1`, `arclbf_c2`, `arclbf_xi_radius`.
- Theorem 3 (QP-IRCLF, (3.52)–(3.54)): `irclf_constant`, `irclf_ultimate_radii`.

Pure `jnp` arithmetic: jittable, vmappable, differentiable in every constant.
"""

import jax.numpy as jnp


def arclf_decay_rate(lam_min_H, eta, alpha3, gamma, lam_min_P_gamma, lam_max_P_gamma):
    r"""The exponential rate $c$ of $\dot V \le -cV$ that (2.51) gives when $K_r \ge \bar\varepsilon_b + \bar\varepsilon_u$.

    $\lambda_{\min}(H)\lVert\tilde\theta\rVert^2 = 2\eta\lambda_{\min}(H)\cdot\tfrac12\tilde\theta^T\eta^{-1}\tilde\theta$ and
    $\tfrac{\alpha_3}{2\gamma}\lambda_{\min}(P_\gamma)\lVert\xi\rVert^2 \ge \tfrac{\alpha_3}{\gamma}
    \tfrac{\lambda_{\min}(P_\gamma)}{\lambda_{\max}(P_\gamma)}\cdot\tfrac12\xi^TP_\gamma\xi$, so
    $c = \min\big(2\eta\lambda_{\min}(H),\ \tfrac{\alpha_3}{\gamma}\lambda_{\min}(P_\gamma)/\lambda_{\max}(P_\gamma)\big)$
    ($\eta = \eta_a = \eta_b$, the theorem's hypothesis). $V$ does not depend on the stack, so with $H(t)$ changing
    at recording instants $V(t) \le V(t_0)\exp(-\int_{t_0}^t c)$ still follows (Grönwall).
    """
    return jnp.minimum(2.0 * eta * lam_min_H, alpha3 / gamma * lam_min_P_gamma / lam_max_P_gamma)


def arclf_ultimate_radii(lam_min_H, alpha3, gamma, lam_min_P_gamma, norm_P_gamma_G, excess):
    r"""$(B_\xi, B_{\tilde\theta})$ outside which (2.51) makes $\dot V < 0$; `excess` $= \bar\varepsilon_b + \bar\varepsilon_u - K_r$.

    With $a = \tfrac{\alpha_3}{2\gamma}\lambda_{\min}(P_\gamma)$ and $k = \lVert P_\gamma G\rVert\max(\text{excess}, 0)$,
    $\dot V \ge 0$ needs $a\lVert\xi\rVert^2 - k\lVert\xi\rVert + \lambda_{\min}(H)\lVert\tilde\theta\rVert^2 \le 0$, hence
    $\lVert\xi\rVert \le k/a$ and $\lVert\tilde\theta\rVert \le k/(2\sqrt{a\lambda_{\min}(H)})$ (the balls of Remark 6, (2.53),
    which the thesis leaves implicit). Both are 0 in the exponential case (`excess` $\le 0$).
    """
    a = alpha3 / (2.0 * gamma) * lam_min_P_gamma
    k = norm_P_gamma_G * jnp.maximum(excess, 0.0)
    return k / a, k / (2.0 * jnp.sqrt(a * lam_min_H))


def arclbf_c1(eta_e, weight_bound, weight_error_norm, alpha5, norm_P_gamma_B):
    r"""$C_1 = \eta_e\bar W^*\lVert\tilde W\rVert - \eta_e\lVert\tilde W\rVert^2 - \alpha_5\lVert P_\gamma B\rVert$ (2.82)."""
    return eta_e * weight_bound * weight_error_norm - eta_e * weight_error_norm**2 - alpha5 * norm_P_gamma_B


def arclbf_c2(eps_e_bounds, q2, eps_s_bounds):
    r"""$C_2 = \sum_i \bar\varepsilon_{ei}(Q_2 + \bar\varepsilon_{si}) - \sum_i \bar\varepsilon_{ei}^2$ (2.82), over the stored points."""
    eps_e = jnp.asarray(eps_e_bounds)
    return jnp.sum(eps_e * (q2 + jnp.asarray(eps_s_bounds))) - jnp.sum(eps_e**2)


def arclbf_xi_radius(alpha3, gamma, lam_min_P_gamma, c1, c2):
    r"""$B_\xi = \big(C_1 + \sqrt{C_1^2 + 2\tfrac{\alpha_3}{\gamma}\lambda_{\min}(P_\gamma)C_2}\big)\big/\big(\tfrac{\alpha_3}{\gamma}\lambda_{\min}(P_\gamma)\big)$ (2.81).

    The larger root of $a\lVert\xi\rVert^2 - C_1\lVert\xi\rVert - C_2 = 0$, $a = \tfrac{\alpha_3}{2\gamma}\lambda_{\min}(P_\gamma)$,
    i.e. (2.80) $\dot V \le -a\lVert\xi\rVert^2 + C_1\lVert\xi\rVert + C_2 < 0$ beyond it. Where the quadratic has no
    positive root ($\dot V < 0$ for every $\xi \ne 0$) the radius is 0.
    """
    two_a = alpha3 / gamma * lam_min_P_gamma
    disc = c1**2 + 2.0 * two_a * c2
    root = (c1 + jnp.sqrt(jnp.maximum(disc, 0.0))) / two_a
    return jnp.where(disc >= 0.0, jnp.maximum(root, 0.0), 0.0)


def irclf_constant(eps_b, upsilon_rate_bound, eta_inverse_norm):
    r"""$\mathcal C = 2(\varepsilon_b + \bar{\dot\Upsilon}\bar\eta)$ of (3.52); $\varepsilon_b \ge \lVert\sum_i\hat\Psi_i^T\varepsilon_{\Psi i}\rVert$, $\bar\eta \ge \lVert\eta^{-1}\rVert$."""
    return 2.0 * (eps_b + upsilon_rate_bound * eta_inverse_norm)


def irclf_ultimate_radii(c, alpha_q, lam_min_P, lam_min_H1):
    r"""The extents of the set $\Omega$ of (3.53)–(3.54): $(\max B_\zeta,\ \max B_{\tilde\Upsilon})$.

    (3.52) makes $\dot W < 0$ unless $\alpha_Q\lambda_{\min}(P)\lVert\zeta\rVert^2 + \lambda_{\min}(H_1)\lVert\tilde\Upsilon\rVert^2
    \le \mathcal C\lVert\tilde\Upsilon\rVert$. The thesis's $B_\zeta(\lVert\tilde\Upsilon\rVert)$ of (3.54) is largest at
    $\lVert\tilde\Upsilon\rVert = \mathcal C/(2\lambda_{\min}(H_1))$, giving $\mathcal C/(2\sqrt{\alpha_Q\lambda_{\min}(P)\lambda_{\min}(H_1)})$,
    and $B_{\tilde\Upsilon}(\lVert\zeta\rVert)$ at $\zeta = 0$, giving $\mathcal C/\lambda_{\min}(H_1)$. Both scale with
    $\mathcal C$ (Remark 18) and $B_\zeta$ decreases as $\alpha_Q$ grows (Remark 19).
    """
    return c / (2.0 * jnp.sqrt(alpha_q * lam_min_P * lam_min_H1)), c / lam_min_H1

"""Chapter 3 ablations behind the chapter notes (issue #17): recording rule, U loop, Υ̂ bias, K_r drift.

One vmapped closed-loop call per controller setting; members vary the noise seed, the push magnitude (× the
scenario's ±30 N·m), the noise level (× the scenario's σ) and the model uncertainty Δ (nominal = true / (1 + Δ)).

    python benchmarks/ablate_ch3.py --scenario ch3-c2-foot-leg-push --set recording=prediction_error \
        --members "seed=0,1,2 push=0,0.8,1,1.2" --out c2_new.json

Per member it prints falls?, min spring force (t > 0.5 s), RMSEt, RMSEξ (true / known), Υ̂(t_end), K_r at t_mid and
t_end, the stack's fill and the largest stored-point error against the true Υ, and two offline least-squares fits
over the saved 10 ms samples (the model is exact in Υ): with the true accelerations and with the controller's
KF accelerations in Ψ and T, which separates an errors-in-variables bias from everything else.
"""

import argparse
import itertools
import json
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from qpclbf_jax._compile import filter_jit  # noqa: E402
from qpclbf_jax.experiments._build import build_controller, build_plant, build_reference  # noqa: E402
from qpclbf_jax.experiments._ch3 import _KIND, measurement_noise, run_metrics  # noqa: E402
from qpclbf_jax.experiments._schema import load_scenario  # noqa: E402
from qpclbf_jax.sim import RectangularPush, SumDisturbance, simulate  # noqa: E402


def _parse_value(text):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if text.startswith("["):
        return json.loads(text)
    return text


def _least_squares(Psi, T, mask):
    H = jnp.einsum("sap,saq,s->pq", Psi, Psi, mask)
    b = jnp.einsum("sap,sa,s->p", Psi, T, mask)
    return jnp.linalg.solve(H, b)


def member_outcome(plant, controller, model0, x0, kind, t_final, dt, save_every, push_start, push_duration, push_size,
                   noise_std, seed, push_scale, noise_scale, delta):
    n, l = plant.num_dof, plant.num_passive
    model = model0.scaled(1.0 / (1.0 + delta))
    ctrl = eqx.tree_at(lambda c: c.model, controller, model)
    mag = jnp.zeros((n,)).at[l].set(push_size * push_scale)
    dist = SumDisturbance((RectangularPush(mag, push_start[0], push_duration), RectangularPush(-mag, push_start[1], push_duration)))
    noise = measurement_noise(plant, noise_std[0], noise_std[1], dt, 0)
    noise = eqx.tree_at(lambda z: (z.key, z.std), noise, (jax.random.PRNGKey(seed), noise.std * noise_scale))
    traj = simulate(plant, ctrl, x0, t_final=t_final, dt=dt, disturbance=dist, measurement_noise=noise, save_every=save_every)
    out = run_metrics(plant, model, traj, kind)
    ds, diag, ts = traj.discrete_states, traj.diagnostics, traj.ts
    b0 = model.control_map(jnp.zeros((n,)))
    upsilon = plant.augmented_parameters(b0)
    mid = jnp.argmin(jnp.abs(ts - 0.5 * t_final))
    out.update(Kr_mid=ds.robust_gain[mid], Kr_end=traj.final_controller_state[1].robust_gain)
    # y = ‖ζᵀPE‖, the K_r law's input, averaged over the second half (K_r(end) − K_r(mid) ≈ K_r0 ∫ y(1 − g) dt).
    zeta = jnp.concatenate([diag.tracking_error, diag.tracking_error_rate], axis=-1)
    na = model.num_active
    y = jnp.linalg.norm((zeta @ ctrl.clf.P.T)[:, na:], axis=-1)
    late = ts >= 0.5 * t_final
    out["y_mean_late"] = jnp.sum(jnp.where(late, y, 0.0)) / jnp.sum(late)
    final = traj.final_controller_state[1]
    out["estimate_final"] = final.estimate
    out["true_upsilon"] = upsilon
    stack = final.stack
    out["stack_count"] = stack.count
    out["stack_sigma_min"] = stack.sigma_min()
    if kind == "augmented":
        stored_err = jnp.abs(jnp.einsum("mqr,r->mq", stack.regressors, upsilon) - stack.targets)[:, 0]
        out["stack_err_max"] = jnp.max(jnp.where(stack.mask, stored_err, 0.0))
        out["stack_err_median"] = jnp.nanmedian(jnp.where(stack.mask, stored_err, jnp.nan))
        H, bs = stack.normal_equations()
        out["stack_fit"] = jnp.linalg.solve(H, bs)
        # Offline fits over the saved samples (t > 5 s, away from the pushes by 1 s).
        xs, us = traj.xs, traj.us
        away = (ts > 5.0) & (jnp.abs(ts - push_start[0]) > 1.0) & (jnp.abs(ts - push_start[1]) > 1.0)
        mask = away.astype(xs.dtype)

        def rows(qdd_fn):
            def one(x, u, qhat):
                q, qd = x[:n], x[n:]
                qdd = qdd_fn(q, qd, u, qhat)
                return model.augmented_regressor(q, qd, qdd, u), qdd[l:] - b0 * u
            return jax.vmap(one)(xs, us, ds.acceleration)

        Pt, Tt = rows(lambda q, qd, u, qhat: plant.accelerations(q, qd, u, jnp.zeros((n,))))
        Pk, Tk = rows(lambda q, qd, u, qhat: qhat)
        out["offline_fit_true_acc"] = _least_squares(Pt, Tt, mask)
        out["offline_fit_kf_acc"] = _least_squares(Pk, Tk, mask)
        # KF acceleration in the regressor only, true acceleration in the target, and the reverse.
        out["offline_fit_kf_in_regressor"] = _least_squares(Pk, Tt, mask)
        out["offline_fit_kf_in_target"] = _least_squares(Pt, Tk, mask)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="ch3-c2-foot-leg-push")
    ap.add_argument("--variant", type=int, default=0, help="index of the scenario's variant to run")
    ap.add_argument("--set", nargs="*", default=[], help="controller field overrides, field=value")
    ap.add_argument("--members", default="seed=0", help="'seed=.. push=.. noise=.. delta=..' (comma lists; product)")
    ap.add_argument("--t-final", type=float, default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    sc = load_scenario(args.scenario)
    variant = dict(sc.variants[args.variant])
    for item in args.set:
        k, v = item.split("=", 1)
        variant[k] = _parse_value(v)
    plant, model = build_plant(sc.plant), build_plant(sc.model)
    reference = build_reference(sc.reference)
    sim = sc.simulation
    dt, t_final = sim["dt"], args.t_final or sim["t_final"]
    controller = build_controller(variant, model, reference, dt)
    pushes = [d for d in sc.disturbances if d["type"] == "push"]
    # A condition without pushes (C1, C3) uses its pushed sibling's size (30 N m foot-leg, 20 N crane); push members default to 0 there.
    push_size = float(max(abs(np.asarray(pushes[0]["magnitude"])))) if pushes else 30.0 if plant.num_dof == 3 else 20.0
    push_duration = pushes[0]["duration"] if pushes else 0.1
    push_start = tuple(d["start"] for d in pushes) if pushes else (30.0, 60.0)
    axes = {"seed": [0], "push": [1.0 if pushes else 0.0], "noise": [1.0], "delta": [0.0]}
    for part in args.members.split():
        k, v = part.split("=")
        axes[k] = [float(x) for x in v.split(",")]
    combos = list(itertools.product(axes["seed"], axes["push"], axes["noise"], axes["delta"]))
    cols = [jnp.asarray([c[i] for c in combos]) for i in range(4)]
    exp = sc.experiment
    noise_std = (exp.get("noise_position_std", 1e-4), exp.get("noise_velocity_std", 1e-3))
    kind = _KIND[variant["type"]]
    x0 = jnp.asarray(sim["x0"])
    # Δ is relative to the scenario's model: the member's model is model.scaled(1/(1+Δ)) (Δ = 0: the scenario's).
    fn = filter_jit(lambda s, p, z, d: jax.vmap(lambda a, b, c, e: member_outcome(
        plant, controller, model, x0, kind, t_final, dt, sim["save_every"], push_start, push_duration, push_size, noise_std,
        a.astype(jnp.uint32), b, c, e))(s, p, z, d))
    start = time.perf_counter()
    out = jax.tree_util.tree_map(np.asarray, fn(*cols))
    elapsed = time.perf_counter() - start
    rows = []
    for i, (seed, push, noise, delta) in enumerate(combos):
        r = {k: np.asarray(v[i]).tolist() for k, v in out.items()}
        r.update(seed=int(seed), push=push, noise=noise, delta=delta)
        rows.append(r)
        fmin = min(r.get("Fsr_min_late", np.inf), r.get("Fsl_min_late", np.inf))
        print(f"seed {int(seed)} push x{push:g} noise x{noise:g} delta {delta:g}: "
              + (f"falls {bool(r['fell'])} Fmin {fmin:.1f} N, " if "fell" in r else f"theta_max {r['theta_max']:.3f}, ")
              + f"RMSEt {r['RMSEt']:.4f} umax {r['umax']:.1f} RMSu {r['RMSu']:.2f} RMSExi {r['RMSExi']:.4f} "
              f"known {r['RMSExi_known']:.4f} | Kr mid {r['Kr_mid']:.3f} end {r['Kr_end']:.3f} y_late {r['y_mean_late']:.4f} | "
              f"est {np.round(r['estimate_final'], 4).tolist()} true {np.round(r['true_upsilon'], 4).tolist()} | "
              f"stack {r['stack_count']} sig {r['stack_sigma_min']:.3g}"
              + (f" err max {r['stack_err_max']:.3g} med {r['stack_err_median']:.3g} | fit stack {np.round(r['stack_fit'], 4).tolist()}"
                 f" offline true-acc {np.round(r['offline_fit_true_acc'], 4).tolist()} kf-acc {np.round(r['offline_fit_kf_acc'], 4).tolist()}"
                 f" kf-in-Psi {np.round(r['offline_fit_kf_in_regressor'], 4).tolist()} kf-in-T {np.round(r['offline_fit_kf_in_target'], 4).tolist()}"
                 if "stack_err_max" in r else ""), flush=True)
    print(f"{len(combos)} members, {elapsed:.0f} s", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"scenario": args.scenario, "variant": variant["label"], "set": args.set, "members": args.members,
                       "t_final": t_final, "rows": rows}, f, default=str)


if __name__ == "__main__":
    main()

"""Benchmark: the Chapter 3 uncertainty × push sweep of the foot-leg in one vmapped call, vs a NumPy per-step loop.

Prints compile and run time, sim-steps/s of the vmapped QP-IRCLF sweep (default 11 × 10 = 110 members, 100 s at
1 kHz), and the ratio to a NumPy per-step implementation of the same QP-IRCLF step (closed-form QP (spec §4.6),
the same KF/smoother, CL and K_r laws), timed here on a subset of members and a shorter horizon, extrapolated
linearly in members × steps.

    python benchmarks/bench_ch3_sweep.py [--members-unc 11] [--members-push 10] [--t-final 100] [--numpy-seconds 2]
    python benchmarks/bench_ch3_sweep.py --quick   # smoke run: 2 x 2 members, 0.5 s, NumPy 0.2 s (not a benchmark)
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

# Expose every CPU core as a JAX device so the sharded row can use them (set before importing jax).
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import add_worker_arguments, pin_to_core, run_on_one_core  # noqa: E402  (benchmarks/, the script's folder)

from qpclbf_jax.experiments import load_scenario  # noqa: E402
from qpclbf_jax.experiments._build import build_controller, build_plant, build_reference  # noqa: E402
from qpclbf_jax.experiments._ch3 import sweep_member, sweep_members  # noqa: E402
from qpclbf_jax.sweep import sharded_map  # noqa: E402


# ------------------------------------------------------------------------------------------- NumPy reference
def numpy_qp_irclf(t_final, dt=1e-3, delta=0.4, push=30.0):
    """One QP-IRCLF run of the foot-leg, one Python iteration per sample (NumPy only)."""
    mf, ml, lc, de, k, Il, If, cg, g = 2.0, 36.0, 0.5, 0.2, 5850.0, 3.0, 3.0, 400.0, 9.81
    s = 1 / (1 + delta)
    Iln, mln, lcn = Il * s, ml * s, lc * s
    b0 = 1 / (Iln + mln * lcn**2)
    theta_nom = np.array([1.0, mln * lcn / (Iln + mln * lcn**2)])

    def accel(x, u, d):
        y, th, al, yd, thd, ald = x
        phi = th + al
        sphi, cphi = np.sin(phi), np.cos(phi)
        a = ml * lc**2 + Il
        M = np.array([[mf + ml, -ml * lc * sphi, -ml * lc * sphi], [-ml * lc * sphi, a + If, a], [-ml * lc * sphi, a, a]])
        J = np.array([[1, -de * np.cos(th), 0], [1, de * np.cos(th), 0]])
        qd = x[3:]
        cq = np.array([-ml * lc * cphi * (thd + ald) ** 2, 0, 0])
        G = np.array([g * (mf + ml) + 2 * k * y, k * de**2 * np.sin(2 * th) - g * ml * lc * sphi, -g * ml * lc * sphi])
        G = G + cg * J.T @ (J @ qd)
        return np.linalg.solve(M, np.array([0, 0, u]) + d - cq - G)

    def f(x, u, d):
        return np.concatenate([x[3:], accel(x, u, d)])

    P = np.array([[np.sqrt(3), 1.0], [1.0, np.sqrt(3)]])
    Ad = np.array([[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]])
    Qd = 100.0 * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2], [dt**3 / 6, dt**2 / 2, dt]])
    A6 = np.zeros((6, 6)); A6[:3, :3] = Ad; A6[3:, 3:] = np.eye(3)
    Q6 = np.zeros((6, 6)); Q6[:3, :3] = Qd
    H = np.zeros((2, 6)); H[0, 0] = H[1, 1] = 1
    R = np.diag([1e-8, 1e-6])
    x = np.array([0, 0, -0.0785, 0, 0, 0.0])
    mean = np.zeros((3, 6)); mean[:, 0] = mean[:, 3] = x[:3]
    cov = np.zeros((3, 6, 6)); cov[:, :3, :3] = cov[:, 3:, 3:] = np.diag([1e-8, 1e-6, 1.0])
    active, age = False, 0
    est = np.concatenate([theta_nom, [0.0]]); Kr = 1.0; u_prev = 0.0; pend_u = 0.0
    regs, tars, last = [], [], None
    eta = np.array([1.0, 1.0, 0.01])
    rng = np.random.default_rng(0)
    for step in range(round(t_final / dt)):
        t = step * dt
        xm = x + rng.normal(size=6) * np.array([1e-4] * 3 + [1e-3] * 3)
        start = step % 10 == 0 and not active
        mean = mean @ A6.T
        cov = np.einsum("ij,njk,lk->nil", A6, cov, A6) + Q6
        if start:
            mean[:, 3:] = mean[:, :3]; cov[:, 3:, 3:] = cov[:, :3, :3]; cov[:, :3, 3:] = cov[:, :3, :3]; cov[:, 3:, :3] = cov[:, :3, :3]
            active, age = True, 0
        elif active:
            age += 1
        for j in range(3):
            S = H @ cov[j] @ H.T + R
            K = cov[j] @ H.T @ np.linalg.inv(S)
            mean[j] = mean[j] + K @ (np.array([xm[j], xm[3 + j]]) - H @ mean[j])
            IKH = np.eye(6) - K @ H
            cov[j] = IKH @ cov[j] @ IKH.T + K @ R @ K.T
        qdd = mean[:, 2]
        if active and age >= 50:
            sm = mean[:, 3:]
            psi = np.array([-sm[1, 2], np.sin(sm[1, 0] + sm[2, 0]) * (g + sm[0, 2]), pend_u])
            T = sm[2, 2] - b0 * pend_u
            if last is None or np.linalg.norm(psi - last) >= 0.1 * np.linalg.norm(psi):
                if len(regs) < 31:
                    regs.append(psi); tars.append(T); last = psi
            active = False
        ref = 0.175 * np.sin(0.5 * t); refd = 0.0875 * np.cos(0.5 * t); refdd = -0.04375 * np.sin(0.5 * t)
        zeta = np.array([ref - x[2] if False else ref - xm[2], refd - xm[5]])
        psi_hat = np.array([-qdd[1], np.sin(xm[1] + xm[2]) * (g + qdd[0]), u_prev])
        v_ad = psi_hat @ est
        zPE = (P @ zeta)[1]
        V = zeta @ P @ zeta
        psi0 = 2 * (P @ zeta) @ np.array([zeta[1], 0.0]) + V + Kr * abs(zPE)
        psi1 = 2 * zPE
        a_up, b_lo = refdd - v_ad + b0 * 150, refdd - v_ad - b0 * 150
        best, bestJ = 0.0, np.inf
        for sr in (0, 1):
            for sh, sl in ((0, 0), (1, 0), (0, 1)):
                v = (-sr * 10 * psi0 * psi1 + sh * a_up + sl * b_lo) / (1 + sr * 10 * psi1**2 + sh + sl)
                Jv = v**2 + 10 * max(psi0 + psi1 * v, 0) ** 2 + max(v - a_up, 0) ** 2 + max(b_lo - v, 0) ** 2
                if Jv < bestJ:
                    best, bestJ = v, Jv
        u = float(np.clip((refdd - best - v_ad) / b0, -150, 150))
        if start:
            pend_u = u
        g_k = (Kr**2 - 9) / 0.9
        Kr += dt * (abs(zPE) * (1 - g_k) if g_k > 0 and abs(zPE) * Kr > 0 else abs(zPE))
        if regs:
            Z = np.array(regs); Hs = Z.T @ Z; bs = Z.T @ np.array(tars)
        else:
            Hs, bs = np.zeros((3, 3)), np.zeros(3)
        est = np.linalg.solve(np.eye(3) + dt * eta[:, None] * Hs, est + dt * (-eta * psi_hat * zPE + eta * bs))
        u_prev = u
        d = np.array([0, 0, push if 30 <= t < 30.1 else (-push if 60 <= t < 60.1 else 0.0)])
        k1 = f(x, u, d); k2 = f(x + dt / 2 * k1, u, d); k3 = f(x + dt / 2 * k2, u, d); k4 = f(x + dt * k3, u, d)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def plant_only_ns_per_member_step(plant, x0, members, t_final=10.0):
    """The foot-leg under the library's RK4 with a PD law in place of QP-IRCLF (no filter, learning or QP).

    A lower bound on the cost of one member-step of the sweep: against the NumPy QP-IRCLF loop, no controller could
    take the ratio above (NumPy time per step) / (this).
    """
    from qpclbf_jax import jit
    from qpclbf_jax.controllers import AbstractController, Diagnostics
    from qpclbf_jax.sim import simulate

    class PD(AbstractController):
        gain: jax.Array

        def init(self, t0, x0):
            return (), ()

        def sample(self, t, x, continuous, discrete):
            u = jnp.clip(-self.gain * (x[2] - 0.175 * jnp.sin(0.5 * t)) - 20.0 * x[5], -150.0, 150.0)
            z = jnp.zeros((1,), x.dtype)
            return jnp.reshape(u, (1,)), discrete, Diagnostics(z, z, z[0], z, z[0], jnp.asarray(0, jnp.int32), jnp.zeros((0,), x.dtype), z + 150.0)

    run = jit(jax.vmap(lambda gain: simulate(plant, PD(gain), x0, t_final=t_final, dt=1e-3, save_every=round(t_final / 1e-3)).metrics.rmse))
    gains = jnp.linspace(100.0, 200.0, members)
    jax.block_until_ready(run(gains))
    best = min(_timed(lambda: jax.block_until_ready(run(gains))) for _ in range(3))
    return best / (members * round(t_final / 1e-3)) * 1e9


def _timed(fn):
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--members-unc", type=int, default=11)
    parser.add_argument("--members-push", type=int, default=10)
    parser.add_argument("--t-final", type=float, default=100.0)
    parser.add_argument("--numpy-seconds", type=float, default=2.0, help="simulated seconds of the NumPy loop")
    parser.add_argument("--numpy-members", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="smoke run (2 x 2 members, 0.5 s, NumPy 0.2 s); overrides the sizes")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "ch3_sweep.json"))
    add_worker_arguments(parser)
    args = parser.parse_args()
    if args.one_core_worker:
        pin_to_core(args.worker_core)  # before the first use of JAX (see _timing.run_on_one_core)
        one_core = None
    else:
        # The per-core row first, in its own process pinned to one core with one XLA device.
        forwarded = [f"--{k.replace('_', '-')}={getattr(args, k)}" for k in ("members_unc", "members_push", "t_final", "numpy_seconds",
                                                                              "numpy_members")]
        one_core = run_on_one_core(Path(__file__), *forwarded, *(["--quick"] if args.quick else []))
    if args.quick:
        args.members_unc, args.members_push, args.t_final, args.numpy_seconds, args.numpy_members = 2, 2, 0.5, 0.2, 1
    scenario = load_scenario("ch3-sweep-foot-leg")
    plant = build_plant(scenario.plant)
    reference = build_reference(scenario.reference)
    controller = build_controller(scenario.variants[0], plant, reference, 1e-3)
    unc = np.linspace(0.0, 1.0, args.members_unc)
    pushes = np.linspace(0.0, 90.0, args.members_push)
    members = unc.size * pushes.size
    steps = round(args.t_final / 1e-3)
    x0 = jnp.asarray(scenario.simulation["x0"])
    print(f"device {jax.devices()[0]}, jax {jax.__version__}, python {platform.python_version()}, float64")
    numpy_steps = args.numpy_members * round(args.numpy_seconds / 1e-3)

    def numpy_rate():
        """Sim-steps/s of the NumPy loop, timed now: it brackets each JAX run (the machine drifts by up to 2x over minutes)."""
        start = time.perf_counter()
        for _ in range(args.numpy_members):
            numpy_qp_irclf(args.numpy_seconds, delta=0.4, push=30.0)
        return numpy_steps / (time.perf_counter() - start)

    numpy_rate()  # warm-up
    t0 = time.perf_counter()
    out = sweep_members(plant, controller, x0, plant, unc, pushes, t_final=args.t_final, dt=1e-3)
    jax.block_until_ready(out)
    first = time.perf_counter() - t0
    np_before = numpy_rate()
    t0 = time.perf_counter()
    out = sweep_members(plant, controller, x0, plant, unc + 1e-9, pushes, t_final=args.t_final, dt=1e-3)
    jax.block_until_ready(out)
    run = time.perf_counter() - t0
    np_after = numpy_rate()
    rate = members * steps / run
    if args.one_core_worker:
        np_rate = 0.5 * (np_before + np_after)
        plant_ns = plant_only_ns_per_member_step(plant, x0, members, t_final=min(10.0, args.t_final))
        Path(args.one_core_worker).write_text(json.dumps({
            "plant_only_ns_per_member_step": plant_ns, "ratio_cap_from_plant_alone": 1e9 / np_rate / plant_ns,
            "devices": len(jax.devices()), "affinity": sorted(os.sched_getaffinity(0)), "first_call_s": first, "run_s": run,
            "sim_steps_per_s": rate, "numpy_sim_steps_per_s_before_after": [np_before, np_after],
            "speedup_vs_numpy_loop": rate / np_rate, "falls": int(np.sum(out["fell"])),
            "fell": np.asarray(out["fell"]).reshape(-1).tolist(),
            "note": "a separate process pinned to one core (os.sched_setaffinity) with one XLA CPU device; the NumPy loop runs in the "
                    "same process on the same core, right before and after the JAX run"}))
        return
    if one_core:
        one_core["same_members_fell"] = one_core.pop("fell") == np.asarray(out["fell"]).reshape(-1).tolist()
        print(f"one core (pinned process, one device): run {one_core['run_s']:.1f} s, {one_core['sim_steps_per_s']:,.0f} sim-steps/s, "
              f"{one_core['speedup_vs_numpy_loop']:.0f}x the NumPy loop on that core; same members fell: {one_core['same_members_fell']}; "
              f"the plant alone (RK4 + PD) {one_core['plant_only_ns_per_member_step']:.0f} ns per member-step caps that ratio at "
              f"{one_core['ratio_cap_from_plant_alone']:.0f}x")
    print(f"QP-IRCLF sweep: {members} members x {steps} steps; first call (compile + run) {first:.1f} s, "
          f"run {run:.1f} s -> compile ~{first - run:.1f} s, {rate:,.0f} sim-steps/s; falls: {int(np.sum(out['fell']))}/{members}")
    sharded = {}
    if len(jax.devices()) > 1:
        # The same members split over every local device (one per core) by `qpclbf_jax.sweep.sharded_map`.
        member = sweep_member(plant, controller, x0, plant, t_final=args.t_final, dt=1e-3)
        member_fn = lambda dp: member(*dp)  # one object, so the second call reuses the compiled program
        D, P = (a.reshape(-1) for a in np.meshgrid(unc, pushes, indexing="ij"))
        t0 = time.perf_counter()
        s_out = jax.block_until_ready(sharded_map(member_fn, (jnp.asarray(D), jnp.asarray(P))))
        s_first = time.perf_counter() - t0
        s_np_before = numpy_rate()
        t0 = time.perf_counter()
        s_out = jax.block_until_ready(sharded_map(member_fn, (jnp.asarray(D + 1e-9), jnp.asarray(P))))
        s_run = time.perf_counter() - t0
        s_np_after = numpy_rate()
        s_np_rate = 0.5 * (s_np_before + s_np_after)
        s_fell = int(np.sum(np.asarray(s_out["fell"])))
        # Compared on the members that stand in both runs: after a fall the motion is chaotic, and the last-bit
        # differences of a different batch split (XLA may order a reduction differently) grow without bound.
        standing = ~(np.asarray(out["fell"]).reshape(-1) | np.asarray(s_out["fell"]).reshape(-1))
        s_diff = max(float(np.max(np.abs(np.asarray(out[k], float).reshape(-1) - np.asarray(s_out[k], float).reshape(-1))[standing],
                                  initial=0.0)) for k in out)
        print(f"sharded over {len(jax.devices())} devices: first call {s_first:.1f} s, run {s_run:.1f} s, "
              f"{members * steps / s_run:,.0f} sim-steps/s; falls {s_fell}/{members}; max |diff| vs one device on the members that stand {s_diff:.1e}")
        sharded = {"devices": len(jax.devices()), "first_call_s": s_first, "run_s": s_run, "sim_steps_per_s": members * steps / s_run,
                   "numpy_sim_steps_per_s_before_after": [s_np_before, s_np_after],
                   "speedup_vs_numpy_loop": members * steps / s_run / s_np_rate,
                   "falls": s_fell, "same_members_fell": bool(np.array_equal(np.asarray(out["fell"]).reshape(-1), np.asarray(s_out["fell"]).reshape(-1))),
                   "max_abs_diff_vs_single_device_standing_members": s_diff}
    np_rate = 0.5 * (np_before + np_after)
    print(f"NumPy per-step loop: {np_rate:,.0f} sim-steps/s ({args.numpy_members} member(s) x {args.numpy_seconds} s simulated); "
          f"extrapolated sweep time {members * steps / np_rate:,.0f} s")
    print(f"speed-up (vmapped run vs NumPy loop, same machine): {rate / np_rate:,.0f}x; including compile: "
          f"{members * steps / first / np_rate:,.0f}x" + (f"; sharded: {sharded['speedup_vs_numpy_loop']:,.0f}x" if sharded else ""))
    report = {
        "benchmark": "Ch.3 QP-IRCLF foot-leg uncertainty x push sweep (scenario ch3-sweep-foot-leg, variant 1)",
        "members": members, "grid": f"{unc.size} uncertainty levels x {pushes.size} pushes", "t_final": args.t_final, "dt": 1e-3,
        "sim_steps": members * steps, "dtype": "float64", "quick": args.quick,
        "jax": {"first_call_s": first, "run_s": run, "compile_s_estimate": first - run, "sim_steps_per_s": rate,
                "falls": int(np.sum(out["fell"]))},
        "numpy_per_step_loop": {"sim_steps_per_s": np_rate, "sim_steps_per_s_before_after": [np_before, np_after],
                                "extrapolated_sweep_s": members * steps / np_rate,
                                "note": f"{args.numpy_members} member(s) x {args.numpy_seconds} s simulated, timed right before and "
                                        "right after the JAX run (their mean is used), extrapolated linearly"},
        "speedup_vs_numpy_loop": rate / np_rate,
        "speedup_incl_compile": members * steps / first / np_rate,
        "sharded": ({**sharded, "note": "the members split over one XLA CPU device per core; the NumPy loop is single-threaded "
                                        "and timed right before and after the sharded run"}
                    if sharded else {}),
        "one_core": one_core,
        "environment": {"jax": jax.__version__, "device": str(jax.devices()[0]), "python": platform.python_version(),
                        "cpu_count": os.cpu_count(), "date": time.strftime("%Y-%m-%d")},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

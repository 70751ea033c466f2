"""Chapter 4 ablation harness: one variant of `ch4-flexible-joint` with controller overrides, full size.

    python benchmarks/ablate_ch4.py LABEL T_FINAL [key=JSON ...]

`key=JSON` overrides a `[controller]` field of the scenario's first variant (e.g. `weight_bound=[5,50,500]`,
`adaptation_gain=1.0`, `cl_targets='"kf_residual"'`, `weight_feedforward=false`); `_variant=i` starts from variant i,
`_nodist=true` removes the disturbance. Prints one `RESULT {json}` line (Table 4.1 metrics, gain and weight statistics, the
estimates' and both targets' RMS errors against the true lumps) and writes $ABLATE_CH4_DIR/LABEL.npz (default: a
`ablate_ch4` folder under the system's temporary directory) for networks-on runs.
"""
import json
import os
import sys
import tempfile
import time

import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from qpclbf_jax.experiments._schema import load_scenario
from qpclbf_jax.experiments._build import build_controller, build_disturbance, build_plant, build_reference, simulate_kwargs
from qpclbf_jax.experiments._ch4 import table_metrics, true_lumps
from qpclbf_jax.sim import simulate

label, t_final = sys.argv[1], float(sys.argv[2])
over = {}
for a in sys.argv[3:]:
    k, v = a.split("=", 1)
    over[k] = json.loads(v)
sc = load_scenario("ch4-flexible-joint")
vi = int(over.pop("_variant", 0))
variant = dict(sc.variants[vi]); variant.update(over)
plant, model = build_plant(sc.plant), build_plant(sc.model)
ref = build_reference(sc.reference)
dist = build_disturbance(sc.disturbances) if not over.get("_nodist") else None
kw = simulate_kwargs(sc.simulation); kw["t_final"] = t_final
variant.pop("_nodist", None)
ctrl = build_controller(variant, model, ref, kw["dt"])
x0 = jnp.asarray(sc.simulation["x0"])
t0 = time.perf_counter()
traj = simulate(plant, ctrl, x0, disturbance=dist, **kw)
jax.block_until_ready(traj)
el = time.perf_counter() - t0
m = {k: float(v) for k, v in table_metrics(traj).items()}
ds = traj.discrete_states
out0 = dict(label=label, t_final=t_final, seconds=el, **{k: m[k] for k in ("rms_e1", "rms_u2", "z3_max", "diverged", "peak_u")})
z3 = np.abs(np.asarray(traj.xs)[:, 1]); ts = np.asarray(traj.ts)
bad = np.nonzero(z3 > 2 * np.pi / 5)[0]
out0["t_first_violation"] = float(ts[bad[0]]) if bad.size else None
if not hasattr(ds, "beta"):
    print("RESULT", json.dumps(out0), flush=True); sys.exit()
out = dict(label=label, t_final=t_final, seconds=el, **{k: m[k] for k in ("rms_e1", "rms_u2", "z3_max", "diverged", "peak_u")})
errs = np.asarray(ds.errors); drive = errs * np.tanh(errs / np.asarray(ctrl.widths))
out["error_rms"] = np.sqrt(np.mean(errs ** 2, 0)).round(4).tolist(); out["drive_mean"] = drive.mean(0).round(4).tolist()
out["drive_mean_2nd_half"] = drive[len(drive) // 2:].mean(0).round(4).tolist()
out["beta"] = [float(np.min(ds.beta)), float(np.max(ds.beta))]
kr = np.asarray(ds.theta.robust_gains)
out["kr_mean"] = kr.mean(0).round(2).tolist(); out["kr_frac_at_bound"] = (kr > 0.99 * ctrl.gain_bound).mean(0).round(2).tolist()
W = np.asarray(ds.theta.weights)
out["wnorm_max"] = np.linalg.norm(W, axis=-1).max(0).round(2).tolist()
out["wnorm_final"] = np.linalg.norm(W[-1], axis=-1).round(2).tolist()
if ctrl.networks is not None:
    lumps = np.asarray(true_lumps(ctrl, plant, dist, traj)); est = np.asarray(ds.estimates)
    ok = np.all(np.isfinite(lumps), axis=1)
    out["lump_rms"] = np.sqrt(np.mean(lumps[ok] ** 2, 0)).round(3).tolist()
    out["est_err_rms"] = np.sqrt(np.mean((est[ok] - lumps[ok]) ** 2, 0)).round(3).tolist()
    out["est_rms"] = np.sqrt(np.mean(est[ok] ** 2, 0)).round(3).tolist()
    n = len(est); h = n // 2
    out["est_err_rms_2nd_half"] = np.sqrt(np.mean((est[h:][ok[h:]] - lumps[h:][ok[h:]]) ** 2, 0)).round(3).tolist()
    tg = np.asarray(ds.targets)
    out["target_err_rms"] = np.sqrt(np.mean((tg[ok] - lumps[ok]) ** 2, 0)).round(3).tolist()
    fin = np.asarray(ds.finalised); smt = np.asarray(ds.smoothed_targets)
    errs = []
    for j in range(fin.shape[1]):
        idx = np.nonzero(fin[:, j])[0]; idx = idx[idx >= 5]
        errs.append(float(np.sqrt(np.mean((smt[idx, j] - lumps[idx - 5, j]) ** 2))) if idx.size else None)
    out["smoothed_target_err_rms"] = errs
    out["n_finalised"] = fin.sum(0).tolist()
    folder = os.environ.get("ABLATE_CH4_DIR", os.path.join(tempfile.gettempdir(), "ablate_ch4"))
    os.makedirs(folder, exist_ok=True)
    np.savez(os.path.join(folder, f"{label}.npz"), ts=np.asarray(traj.ts), lumps=lumps, est=est, targets=tg, W=W, kr=kr, xs=np.asarray(traj.xs))
# first time |z3| > bound
z3 = np.abs(np.asarray(traj.xs)[:, 1]); ts = np.asarray(traj.ts)
bad = np.nonzero(z3 > 2 * np.pi / 5)[0]
out["t_first_violation"] = float(ts[bad[0]]) if bad.size else None
print("RESULT", json.dumps(out), flush=True)

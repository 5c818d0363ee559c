"""Stiff wrists: the Rosenbrock-W stepper against RK4 at equal accuracy, and check_dt at robot scale
(issue 11, item 6).

Problem: a ring of ``--agents`` arms under Slotine-Li sync (Cor. 1: Pi = 3.5, Delta = 1, K), one
initial condition, float64, ``--t-final`` seconds. The arm: ``--arm iiwa14`` or ``--arm xarm7``
(7-joint arms with the link inertials of mujoco_menagerie's ``kuka_iiwa_14/iiwa14.xml`` and
``ufactory_xarm7/xarm7.xml``, embedded in benchmarks/rigid_body.py, no armature: RK4 step
limits 2.1e-4 s and 3.2e-5 s at K = 12), ``--arm panda_noarm``, ``--xml PATH``, or by default
``examples/three_link_arm.xml`` with a very light wrist (mass ``--wrist-mass`` kg, inertia
scaled with it, armature ``--wrist-armature``).

Measured, in this process:

* ``check_dt``: :func:`netpbc.stability.max_stable_dt` at the equilibrium and the IC (the limit
  and the fastest rate), wall time including its compile;
* the reference: ``scipy.integrate.solve_ivp(method="Radau", rtol=atol=1e-12)`` of netpbc's
  own vector field (jitted; its Jacobian by ``jax.jacfwd``) at the saved times;
* main rows, timed in ``--rounds`` interleaved rounds (every row once per round; median and
  min-max reported, compile = first call minus the median): RK4 at ``dt = 1e-4`` (or half the
  stability limit when that is smaller) and every ``--methods`` x ``--tols`` (default
  ``method="rosw"``, :class:`netpbc.rosenbrock.RosenbrockW`): max error against the reference
  over the saved points and states;
* context rows (``--context method:tol,...``, e.g. ``kvaerno5:1e-8,tsit5:1e-10``), timed once.

Target: the stiff method reaches RK4's error for less than RK4's time (compile excluded).

    python benchmarks/stiff.py                      # 3 three-link arms, 1 s
    python benchmarks/stiff.py --arm iiwa14 --agents 6 --t-final 1 --tols 3e-10,2e-10 \
        --context kvaerno5:1e-8,tsit5:1e-10 --write   # the stiff_iiwa14 block of RESULTS.md
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import netpbc as npc  # noqa: E402
from netpbc.network import State  # noqa: E402
from netpbc.simulation import prepare_state  # noqa: E402
from netpbc.stability import max_stable_dt  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent



def with_tol(npc, method: str, tol: float):
    """The stepper ``method`` names at ``rtol = atol = tol`` (tolerances belong to the stepper)."""
    if method == "rosw":
        from netpbc.rosenbrock import RosenbrockW

        return RosenbrockW(tol, tol)
    return getattr(npc.steppers, {"tsit5": "Tsit5", "dopri5": "Dopri5", "dopri8": "Dopri8", "kvaerno5": "Kvaerno5"}[method])(
        rtol=tol, atol=tol)

def light_wrist_xml(mass: float, armature: float) -> str:
    """examples/three_link_arm.xml with its wrist (link 3) made light."""
    xml = (ROOT / "examples" / "three_link_arm.xml").read_text()
    scale = mass / 0.6
    xml = xml.replace('<joint name="wrist" armature="0.005"/>', f'<joint name="wrist" armature="{armature:g}"/>')
    xml = xml.replace('<inertial pos="0.2 0.02 0" mass="0.6" diaginertia="0.0002 0.008 0.008"/>',
                      f'<inertial pos="0.2 0.02 0" mass="{mass:g}" diaginertia="{0.0002 * scale:g} {0.008 * scale:g} {0.008 * scale:g}"/>')
    return re.sub(r"<!--.*?-->", "", xml, flags=re.S)


def arm_xml(args):
    """The MJCF text of the arm: ``--arm iiwa14|xarm7`` (benchmarks/rigid_body.py), ``--xml PATH``
    or the light-wrist three-link arm."""
    if args.arm:
        import sys

        sys.path.insert(0, str(ROOT / "benchmarks"))
        import rigid_body

        return {"iiwa14": rigid_body.iiwa14, "xarm7": rigid_body.xarm7, "panda_noarm":
                lambda: rigid_body._chain("panda_noarm", rigid_body.panda_links(), armature=0)}[args.arm]()
    return Path(args.xml) if args.xml else light_wrist_xml(args.wrist_mass, args.wrist_armature)


def build(args):
    model = npc.models.from_mjcf(arm_xml(args))
    law = npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=args.K)
    net = npc.Network(npc.Graph.ring(args.agents), model, law, npc.reference.Sinusoid(0.3, 1.0))
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-0.5, 0.5, (args.agents, model.dim))
    v0 = rng.uniform(-0.3, 0.3, (args.agents, model.dim))
    return net, q0, v0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--t-final", type=float, default=1.0)
    ap.add_argument("--save", type=float, default=0.05, help="output spacing (s)")
    ap.add_argument("--K", type=float, default=12.0)
    ap.add_argument("--wrist-mass", type=float, default=0.01)
    ap.add_argument("--wrist-armature", type=float, default=1e-5)
    ap.add_argument("--xml", default=None)
    ap.add_argument("--arm", default=None, choices=["iiwa14", "xarm7", "panda_noarm"],
                    help="a 7-joint arm of benchmarks/rigid_body.py instead of --xml")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds of the main rows")
    ap.add_argument("--context", default="",
                    help="comma-separated method:tol rows timed once after the rounds (e.g. kvaerno5:1e-8,tsit5:1e-10)")
    ap.add_argument("--tols", default="1e-9,3e-10,1e-10")
    ap.add_argument("--methods", default="rosw",
                    help="comma-separated adaptive methods (simulate(method=...)), each run at every --tols")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--write", action="store_true", help="write the table into benchmarks/RESULTS.md (stiff block)")
    args = ap.parse_args(argv)
    res = {"args": vars(args), "argv": list(argv) if argv is not None else __import__("sys").argv[1:]}
    t = time.perf_counter()
    net, q0, v0 = build(args)
    res["build_s"] = time.perf_counter() - t
    x0, _ = prepare_state(net, q0, v0, None)
    t = time.perf_counter()
    limit, rate = max_stable_dt(net, x0)
    res["check_dt"] = {"limit_s": limit, "rate": rate, "wall_s": time.perf_counter() - t, "state_size": net.state_size}
    print("check_dt:", res["check_dt"], flush=True)

    # reference: Radau on netpbc's own vector field
    S = net.state_size
    f = jax.jit(lambda t, z: net.vector_field(t, State(z[: S // 2].reshape(x0.q.shape[:-1] + (1,)),
                                                        z[S // 2:].reshape(x0.q.shape[:-1] + (1,)), None))[0])

    def rhs_flat(t, z):
        dx = f(t, jnp.asarray(z))
        return np.concatenate([np.asarray(dx.q).ravel(), np.asarray(dx.v).ravel()])

    jac = jax.jit(jax.jacfwd(lambda t, z: jnp.concatenate([a.ravel() for a in jax.tree_util.tree_leaves(f(t, z))]), argnums=1))
    n_saves = int(round(args.t_final / args.save))
    ts = np.arange(n_saves + 1) * args.save
    z0 = np.concatenate([q0.ravel(), v0.ravel()])
    t = time.perf_counter()
    ref = solve_ivp(rhs_flat, (0.0, args.t_final), z0, method="Radau", t_eval=ts, rtol=1e-12, atol=1e-12,
                    jac=lambda t, z: np.asarray(jac(t, jnp.asarray(z))))
    res["reference"] = {"method": "Radau 1e-12", "wall_s": time.perf_counter() - t, "nfev": int(ref.nfev)}
    Zref = ref.y.T  # (T, S)

    def err(tr):
        Z = np.concatenate([np.asarray(tr.q).reshape(len(ts), -1), np.asarray(tr.v).reshape(len(ts), -1)], axis=1)
        return float(np.abs(Z - Zref).max())

    # a whole number of steps per output: RK4's saved times are exactly the reference's
    every = int(np.ceil(args.save / min(1e-4, 0.5 * limit) - 1e-9))
    dt = args.save / every
    runs = {f"rk4 dt={dt:.3g}": lambda: npc.simulate(net, q0, v0, dt=dt, num_steps=every * n_saves, save_every=every,
                                                       check_dt="off")}
    for method in args.methods.split(","):
        for tol in [float(x) for x in args.tols.split(",")]:
            runs[f"{method} tol={tol:g}"] = lambda tol=tol, method=method: npc.simulate(
                net, q0, v0, dt=args.save, num_steps=n_saves, save_every=1, method=with_tol(npc, method, tol))
    rows = {}
    for name, fn in runs.items():  # first calls: compile (a later tolerance reuses the program)
        t = time.perf_counter()
        tr = jax.block_until_ready(fn())
        rows[name] = {"method": name, "first_s": time.perf_counter() - t, "error": err(tr),
                      "status": int(np.asarray(tr.status)), "walls": []}
        print(name, "first call", rows[name]["first_s"], "error", rows[name]["error"], flush=True)
    for r in range(args.rounds):  # interleaved rounds: every method once per round
        for name, fn in runs.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            rows[name]["walls"].append(time.perf_counter() - t)
        print("round", r, {k: round(v["walls"][-1], 3) for k, v in rows.items()}, flush=True)
    for row in rows.values():
        w = np.asarray(row["walls"])
        row.update(wall_s=float(np.median(w)), wall_min=float(w.min()), wall_max=float(w.max()),
                   compile_s=row["first_s"] - float(np.median(w)))
    for spec in [c for c in args.context.split(",") if c]:
        method, tol = spec.split(":")
        fn = lambda method=method, tol=float(tol): npc.simulate(  # noqa: E731
            net, q0, v0, dt=args.save, num_steps=n_saves, save_every=1, method=with_tol(npc, method, tol))
        t = time.perf_counter()
        tr = jax.block_until_ready(fn())
        first = time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(fn())
        wall = time.perf_counter() - t
        name = f"{method} tol={float(tol):g}"
        rows[name] = {"method": name, "error": err(tr), "wall_s": wall, "wall_min": wall, "wall_max": wall,
                      "compile_s": first - wall, "status": int(np.asarray(tr.status)), "walls": [wall], "context": True}
        print(rows[name], flush=True)
    rows = list(rows.values())
    res["rows"] = rows
    if args.write:
        write_block(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


def write_block(res):
    a = res["args"]
    c = res["check_dt"]
    arm = a["arm"] or a["xml"] or f"three_link_arm.xml, wrist {a['wrist_mass']:g} kg, armature {a['wrist_armature']:g}"
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import _bench as bench

    lines = [f"`python benchmarks/stiff.py {' '.join(res.get('argv', []))}` ({bench.machine()}): ring of {a['agents']} "
             f"arms ({arm}), Cor. 1 (Pi = 3.5, Delta = 1, K = {a['K']:g}), {a['t_final']:g} s, one initial condition, "
             f"outputs every {a['save']:g} s. check_dt: RK4 limit {c['limit_s']:.3g} s (fastest rate {c['rate']:.3g} 1/s), "
             f"{c['wall_s']:.1f} s including its compile (state size {c['state_size']}). Error: max over the saved "
             f"points and states against Radau, rtol = atol = 1e-12 ({res['reference']['wall_s']:.0f} s). Wall: median "
             f"of {a['rounds']} interleaved rounds (min-max), compile excluded; context rows timed once.", "",
             "| method | max error vs Radau | wall (s) | min-max (s) | compile (s) | status |", "|---|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        comp = f"{r['compile_s']:.1f}" if r["compile_s"] > 0.5 else "reused (tolerances are traced)"
        lines.append(f"| {r['method']}{' (context)' if r.get('context') else ''} | {r['error']:.2e} | {r['wall_s']:.3f} | "
                     f"{r['wall_min']:.3f}-{r['wall_max']:.3f} | {comp} | {r['status']} |")
    bench.write_section(f"stiff_{a['arm']}" if a["arm"] else "stiff", "\n".join(lines))


if __name__ == "__main__":
    main()

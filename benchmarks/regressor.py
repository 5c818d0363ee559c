"""The inertial-parameter regressor of MJCF arms against Pinocchio's (issue 27, item 6).

Per arm (the 2-link, UR5e-like 6-joint and Panda-like 7-joint arms of ``benchmarks/rigid_body.py``),
in ONE run (ratios are meaningful; the machine is shared, see its load line):

* Pinocchio (``pin``, the PyPI wheel): ``computeJointTorqueRegressor(model, data, q, v, a)``
  one state at a time from a Python loop (Pinocchio has no batched form in Python), and its
  ``rnea`` the same way for scale;
* netpbc: ``model.regressor(q, v, a, w)`` (:mod:`netpbc.models.rigid_body_regressor`, one
  recursive pass) jitted and vmapped at batch 1,024, per state; its compile time (lowering and
  XLA compile of the batched program, in this process); the kernel's ``inverse_dynamics`` at the
  same batch and its compile, for scale; and the alternative the regressor module does not use,
  ``jax.jacfwd`` of ``with_inertial_parameters(theta).inverse_dynamics`` over the ``p``
  parameters, at the same batch;
* the check ``max |Y theta - (M a + C(q, v) w + g)|`` over the batch.

Targets (issue 27, item 6): netpbc's regressor per state at batch 1,024 no slower than
Pinocchio's ``computeJointTorqueRegressor`` per state; its compile for the 7-joint arm <= 10 s.

Writes the table between ``<!-- regressor:start -->`` and ``<!-- regressor:end -->`` at the
end of benchmarks/RESULTS.md and ``benchmarks/_results/regressor.json``.

    python benchmarks/regressor.py            # about 2-4 minutes on 2 cores
    python benchmarks/regressor.py --quick    # smoke run (the 7-joint arm only, small batch)
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import _bench as bench
from rigid_body import panda, per_state_batched, per_state_loop, two_link, ur5e

BATCH = 1024
TARGETS = {"vs_pin": 1.0, "compile_7": 10.0}
ARMS = {"2-link": two_link, "UR5e-like (6)": ur5e, "Panda-like (7)": panda}


def bench_arm(name: str, xml: str, batch: int, jacfwd: bool = True) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pinocchio as pin

    import netpbc as npc

    model = npc.models.from_mjcf(xml)
    n = model.dim
    rng = np.random.default_rng(0)
    Q, V, A, W = (rng.uniform(-1, 1, (batch, n)) for _ in range(4))
    out = {"arm": name, "n": n, "p": len(model.inertial_parameter_names()), "batch": batch}

    with tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False) as fh:
        fh.write(xml)
    pm = pin.buildModelFromMJCF(fh.name)
    os.unlink(fh.name)
    pd = pm.createData()
    states = [(Q[i], V[i], A[i]) for i in range(min(256, batch))]
    out["pin_regressor"] = per_state_loop(lambda q, v, a: pin.computeJointTorqueRegressor(pm, pd, q, v, a), states)
    out["pin_rnea"] = per_state_loop(lambda q, v, a: pin.rnea(pm, pd, q, v, a), states)

    args = tuple(jnp.asarray(x) for x in (Q, V, A, W))
    theta = model.inertial_parameters()

    def compiled(fn):
        t0 = time.perf_counter()
        c = jax.jit(jax.vmap(fn)).lower(*args).compile()
        return c, time.perf_counter() - t0

    reg, out["compile_regressor"] = compiled(model.regressor)
    ident, out["compile_id"] = compiled(model.inverse_dynamics)
    Y = reg(*args)
    tau = ident(*args)
    extra = jax.vmap(lambda q, w: model.passive_outside_regressor(q, w) - model.passive(q, w))(args[0], args[3])
    out["max_err"] = float(jnp.abs(jnp.einsum("bij,j->bi", Y, theta) - tau - extra).max())
    out["regressor"] = per_state_batched(reg, args, batch)
    out["id"] = per_state_batched(ident, args, batch)
    if jacfwd:
        def by_jacobian(q, v, a, w):
            return jax.jacfwd(lambda t: model.with_inertial_parameters(t).inverse_dynamics(q, v, a, w))(theta)

        jac, out["compile_jacfwd"] = compiled(by_jacobian)
        out["jacfwd"] = per_state_batched(jac, args, batch)
        out["jacfwd_err"] = float(jnp.abs(jac(*args) - Y).max())
    return out


def report(rows: list, machine: str, started: str, load0: str) -> str:
    us = lambda s: bench.fmt(None if s is None else 1e6 * s)  # noqa: E731
    body = [[r["arm"], r["n"], r["p"], us(r["pin_regressor"]), us(r["regressor"]),
             bench.fmt(r["pin_regressor"] / r["regressor"], 3), us(r.get("jacfwd")), us(r["pin_rnea"]), us(r["id"]),
             bench.fmt(r["compile_regressor"], 3), bench.fmt(r.get("compile_jacfwd"), 3), bench.fmt(r["compile_id"], 3),
             f"{r['max_err']:.1e}"] for r in rows]
    seven = [r for r in rows if r["n"] == 7]
    lines = [
        f"`python benchmarks/regressor.py` ({started}; load average at the start {load0}; {machine}).",
        f"Per state in microseconds; netpbc jitted and vmapped at batch {rows[0]['batch']:,}, Pinocchio one state at a "
        "time from a Python loop (`computeJointTorqueRegressor(model, data, q, v, a)`, its columns are ours at "
        "`w = v` after the frame map, `tests/test_regressor.py`). `jacfwd`: `jax.jacfwd` of "
        "`with_inertial_parameters(theta).inverse_dynamics` over the `p` parameters (the alternative to the "
        "one-pass regressor). Compile: lowering and XLA compile of the batched program, in this process.",
        "",
        bench.table(["arm", "n", "p", "Pinocchio regressor", "netpbc regressor", "speed-up vs Pinocchio",
                     "netpbc jacfwd", "Pinocchio rnea", "netpbc ID", "compile regressor (s)", "compile jacfwd (s)",
                     "compile ID (s)", "max abs(Y theta - ID)"], body),
        "",
    ]
    if seven:
        r = seven[0]
        fast = r["pin_regressor"] / r["regressor"] >= TARGETS["vs_pin"]
        comp = r["compile_regressor"] <= TARGETS["compile_7"]
        lines.append(f"Targets, 7-joint arm: per state no slower than Pinocchio: {bench.verdict(fast)} "
                     f"({bench.fmt(r['pin_regressor'] / r['regressor'], 3)}x); compile <= 10 s: {bench.verdict(comp)} "
                     f"({bench.fmt(r['compile_regressor'], 3)} s; the kernel's own inverse dynamics compiles in "
                     f"{bench.fmt(r['compile_id'], 3)} s in the same run).")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    bench.add_output_args(ap)
    ap.add_argument("--no-jacfwd", action="store_true", help="skip the jacfwd alternative")
    args = ap.parse_args()
    bench.enable_x64()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load0 = bench.load()
    arms = {"Panda-like (7)": panda} if args.quick else ARMS
    batch = 128 if args.quick else BATCH
    rows = []
    for name, make in arms.items():
        rows.append(bench_arm(name, make(), batch, jacfwd=not args.no_jacfwd))
        print({k: v for k, v in rows[-1].items()}, flush=True)
    md = report(rows, bench.machine(), started, load0)
    print(md)
    if not args.no_write and (not args.quick or args.write):
        bench.write_section("regressor", md)
        bench.save_json("regressor", {"rows": rows, "machine": bench.machine_dict(), "started": started})


if __name__ == "__main__":
    main()

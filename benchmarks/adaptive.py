"""Issue 27 item 6 (the adaptive row): the adaptive ring's rollout cost against the nominal one.

Two rings, each under model error (``ModelError``: the plant 30-60 % heavier than the law's model),
a sinusoidal reference, RK4 at ``dt = 4e-3`` for 2 s (500 steps, saved every 25), a batch of
``B = 64`` initial conditions, ``check_dt="off"`` (the rollout alone):

* three unequal :class:`~netpbc.models.TwoLinkArm` agents (``p = 6`` parameters each);
* four MJCF arms on the recursive kernel (``from_mjcf(..., backend="tree")``,
  ``examples/three_link_arm.xml`` by default: ``p = 33``; ``--mjcf FILE`` for another arm).

Side by side in one process, per ring: the nominal Cor. 1 law (:class:`SlotineLiSync`) and the
adaptive one (:class:`AdaptiveSlotineLiSync`: ``tau = Y theta_hat - K s``, ``theta_hat' = -Gamma
Y' s``), first call (trace, compile and run) and warm (best of 3). Target: adaptive / nominal
<= 2 warm. Writes the block ``<!-- adaptive:start -->`` ... ``<!-- adaptive:end -->`` at the end
of benchmarks/RESULTS.md and ``benchmarks/_results/adaptive.json``.

    python benchmarks/adaptive.py              # a few minutes on 2 cores (the compiles)
    python benchmarks/adaptive.py --quick      # B = 8, 0.4 s: a smoke run, RESULTS.md untouched
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench as bench  # noqa: E402

TARGET = 2.0


def rings(mjcf: str):
    """``[(name, nominal network, adaptive network, q0 (N, n))]``."""
    import numpy as np

    import netpbc as npc
    from netpbc.controllers import AdaptiveSlotineLiSync, SlotineLiSync

    gains = dict(Pi=2.0, Delta=1.0, K=4.0)
    out = []
    m1, m2 = np.array([1.0, 1.3, 0.8]), np.array([0.8, 1.1, 0.6])
    arm = npc.models.TwoLinkArm(m1=m1, m2=m2, lc1=0.5, lc2=0.45, I1=[0.08, 0.1, 0.07], I2=[0.06, 0.07, 0.05])
    ref = npc.reference.Sinusoid(amplitude=np.array([0.6, 0.4]), omega=np.array([1.0, 1.7]), offset=np.array([0.3, 0.5]))
    err = (npc.effects.ModelError(mass_scale=np.array([1.3, 1.45, 1.6])),)
    out.append(("TwoLinkArm ring, N = 3, p = 6",
                npc.Network(npc.Graph.ring(3), arm, SlotineLiSync(**gains), ref, effects=err),
                npc.Network(npc.Graph.ring(3), arm, AdaptiveSlotineLiSync(**gains, Gamma=8.0), ref, effects=err)))
    model = npc.models.from_mjcf(mjcf, backend="tree", warn_constraints=False)
    n, N = model.dim, 4
    ref = npc.reference.Sinusoid(amplitude=0.4 * np.ones(n), omega=np.linspace(0.8, 1.6, n), offset=0.2 * np.ones(n))
    err = (npc.effects.ModelError(mass_scale=np.array([1.3, 1.45, 1.6, 1.4])),)
    p = int(np.asarray(model.inertial_parameters()).shape[-1])
    out.append((f"MJCF {Path(mjcf).stem} ring (tree), N = {N}, n = {n}, p = {p}",
                npc.Network(npc.Graph.ring(N), model, SlotineLiSync(**gains), ref, effects=err),
                npc.Network(npc.Graph.ring(N), model, AdaptiveSlotineLiSync(**gains, Gamma=5.0), ref, effects=err)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mjcf", default=str(bench.ROOT / "examples" / "three_link_arm.xml"))
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--t-final", type=float, default=2.0)
    bench.add_output_args(ap)
    args = ap.parse_args()
    B, T = (8, 0.4) if args.quick else (args.batch, args.t_final)

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import netpbc as npc

    kw = dict(t_final=T, dt=4e-3, save_every=25, check_dt="off")
    rows, data = [], {"machine": bench.machine_dict(), "batch": B, "t_final": T, "dt": 4e-3, "rings": {}}
    for name, nominal, adaptive, in ((r[0], r[1], r[2]) for r in rings(args.mjcf)):
        N, n = nominal.num_agents, nominal.model.dim
        q0 = 0.2 + 0.3 * np.random.default_rng(0).uniform(-1, 1, (B, N, n))
        res = {}
        for label, net in (("nominal", nominal), ("adaptive", adaptive)):
            _, first, _ = bench.timed(npc.simulate, net, q0, None, **kw)
            _, warm, cpu, reps = bench.best_of(lambda net=net: npc.simulate(net, q0, None, **kw), k=7)
            res[label] = {"first_s": first, "warm_s": warm, "warm_cpu_s": cpu}
            print(f"{name}: {label:8s} first {first:7.2f} s, warm {warm:.4f} s (best of {reps})", flush=True)
        ratio = res["adaptive"]["warm_s"] / res["nominal"]["warm_s"]
        res["ratio_warm"], res["ratio_first"] = ratio, res["adaptive"]["first_s"] / res["nominal"]["first_s"]
        data["rings"][name] = res
        rows.append([name, bench.fmt(res["nominal"]["warm_s"]), bench.fmt(res["adaptive"]["warm_s"]),
                     f"{ratio:.2f}x", "yes" if ratio <= TARGET else "**no**",
                     bench.fmt(res["nominal"]["first_s"]), bench.fmt(res["adaptive"]["first_s"])])
    md = "\n".join([
        "## Adaptive laws: rollout cost against the nominal law (issue 27 item 6)",
        "",
        f"`python benchmarks/adaptive.py`: {bench.machine()}.",
        ("The machine was busy (other jobs at the same time): the load average above is the measurement's "
         "context, the ratios are side by side in one process." if os.getloadavg()[0] > 2.5 else
         "A quiet machine; the ratios are side by side in one process."),
        "",
        "The adaptive law evaluates its errors and its regressor once per vector-field evaluation "
        "(`Controller.computed_torque_and_agent_rate`) and forms `Y d` and `Y^T s` as fused product-sums; "
        "before that (2026-12-22 05:14, busy machine) the rows read 2.86x and 3.72x. The two-link ring is "
        "overhead-bound (about 45 us per field evaluation): the regressor and the `(N, p)` estimate add "
        "a fixed number of small kernels, and its ratio moved between 1.7x and 2.8x over repeated runs "
        "this morning.",
        "",
        f"Cor. 1 under `ModelError(mass_scale=1.3-1.6)`, RK4 `dt = 4e-3` for {T} s ({round(T / 4e-3)} steps, "
        f"saved every 25), B = {B} initial conditions, `check_dt=\"off\"`; nominal `SlotineLiSync` "
        "against `AdaptiveSlotineLiSync` (`theta_hat (B, N, p)` integrated with the state). Warm: best of 7; "
        f"first: trace + compile + run. Target: adaptive / nominal <= {TARGET:g}x warm.",
        "",
        bench.table(["ring", "nominal warm (s)", "adaptive warm (s)", "adaptive / nominal", f"<= {TARGET:g}x",
                     "nominal first (s)", "adaptive first (s)"], rows, align="lrrrlrr"),
    ])
    print(md)
    if not args.quick or args.write:
        if not args.no_write:
            bench.write_section("adaptive", md)
            bench.save_json("adaptive", data)


if __name__ == "__main__":
    main()

"""Rigid-body kernel of MJCF agents against Pinocchio, MuJoCo's C API and MJX (issue 11, items 1-2).

Arms (MJCF written here from public datasheet-like parameters; no download): a planar 2-link
arm (unit links), a UR5e-like 6-joint arm (Universal Robots' published link masses and DH
lengths, cylinder inertias), a Panda-like 7-joint arm (the link inertias identified by Gaz et
al. 2019, as in Franka's published model), and the same Panda with a hand and one slide finger
(8 joints); the real arms with a rotor inertia (armature) of 0.1 kg m^2 per joint.

Per arm, in ONE run (ratios are meaningful; the machine is shared, see its load line):

* Pinocchio (``pin``, the PyPI wheel), one state at a time from a Python loop: ``rnea``,
  ``aba``, ``crba``, ``computeCoriolisMatrix`` and ``rnea + aba`` (what one step of a computed-
  torque law and the plant needs); the model is built by ``pin.buildModelFromMJCF`` from the
  same file and checked against netpbc (max |difference| printed);
* MuJoCo's C API per state: ``mj_forward`` (forward dynamics, with ``qfrc_applied``) and
  ``mj_inverse``;
* MJX vmapped over the batch: ``mjx.forward`` at batch 128 (per state; milliseconds per state on
  a CPU, so a smaller batch) and its compile time;
* netpbc (``from_mjcf``, the recursive kernel ``netpbc.models.rigid_body``):
  ``computed_torque_dynamics`` vmapped at batch 1,024 (per state), at batch 1 (one jitted call
  per state from Python), ``inverse_dynamics`` at batch 1,024, and the compile time of the
  batched ``computed_torque_dynamics``.

Then a ring of six Panda-like arms (``Graph.ring(6)``, ``SlotineLiSync``, ``Sinusoid(0.5, 1)``
reference, one initial condition), ``netpbc.simulate`` for 10 s at ``dt = 1e-3`` (RK4, states
saved every 100 steps, ``check_dt="off"``), in a fresh process: end to end (``from_mjcf`` to the
trajectory, compile included), the run alone (second call) and their difference (compile).

Targets (issue 11, item 2): per state of ``computed_torque_dynamics`` at batch 1,024 <= Pinocchio's
``rnea + aba`` per state; its compile for a 7-joint arm <= 10 s; the ring's rollout compile <= 20 s;
the ring end to end <= 30 s.

Writes its table between ``<!-- rigid_body:start -->`` and ``<!-- rigid_body:end -->`` of
benchmarks/RESULTS.md and ``benchmarks/_results/rigid_body.json``.

    python benchmarks/rigid_body.py            # about 3-5 minutes on 2 cores
    python benchmarks/rigid_body.py --quick    # smoke run (2- and 7-joint arms, small batches)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import _bench as bench

BATCH = 1024
MJX_BATCH = 128  # MJX costs milliseconds per state on a CPU: a smaller batch keeps the run short
TARGETS = {"ct_vs_pin": 1.0, "compile_7": 10.0, "ring_compile": 20.0, "ring_e2e": 30.0}

# ---------------------------------------------------------------------- the arms
_HEAD = ('<mujoco model="{name}"><compiler angle="radian" inertiafromgeom="false" balanceinertia="true"/>'
         '<option integrator="RK4"/><worldbody>')


def _chain(name: str, links: list, extra: str = "", extra_joints: tuple = (), armature: float = 0.0,
           joint_attrs: tuple = (), motor_attrs: str = "") -> str:
    """MJCF of a serial chain: ``links`` = (pos, quat, joint axis, mass, com, inertia attribute).

    ``joint_attrs``: extra attributes of each link's joint (e.g. ``'limited="true" range="-1 1"'``),
    one string per link; ``motor_attrs``: extra attributes of every motor (e.g. force ranges).
    """
    body, close = "", ""
    for i, (pos, quat, axis, m, com, inertia) in enumerate(links):
        attrs = f" {joint_attrs[i]}" if i < len(joint_attrs) and joint_attrs[i] else ""
        body += (f'<body name="link{i + 1}" pos="{pos}" quat="{quat}"><joint name="j{i + 1}" axis="{axis}" '
                 f'armature="{armature:g}"{attrs}/>'
                 f'<inertial pos="{com}" mass="{m}" {inertia}/>')
        close += "</body>"
    joints = [f"j{i + 1}" for i in range(len(links))] + list(extra_joints)
    motor = f" {motor_attrs}" if motor_attrs else ""
    act = "".join(f'<motor joint="{j}"{motor}/>' for j in joints)
    return _HEAD.format(name=name) + body + extra + close + f"</worldbody><actuator>{act}</actuator></mujoco>"


def two_link() -> str:
    d = 'diaginertia="0.0833 0.0833 0.0833"'
    return _chain("two_link", [("0 0 0", "1 0 0 0", "0 0 1", 1.0, "0.5 0 0", d),
                               ("1 0 0", "1 0 0 0", "0 0 1", 1.0, "0.5 0 0", d)])


def ur5e() -> str:
    """UR5e-like: link masses 3.761, 8.058, 2.846, 1.37, 1.3, 0.365 kg; d1 = 0.1625, a2 = 0.425,
    a3 = 0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m (Universal Robots' DH table)."""
    q90 = "0.7071068 0 0.7071068 0"
    cyl = lambda m, r, L: f'diaginertia="{m * (3 * r * r + L * L) / 12:.6g} {m * (3 * r * r + L * L) / 12:.6g} {m * r * r / 2:.6g}"'  # noqa: E731
    return _chain("ur5e", armature=0.1, links=[
        ("0 0 0.1625", "1 0 0 0", "0 0 1", 3.761, "0 -0.02561 0.00193", cyl(3.761, 0.06, 0.15)),
        ("0 0.138 0", q90, "0 1 0", 8.058, "0 0 0.2125", cyl(8.058, 0.06, 0.425)),
        ("0 -0.131 0.425", "1 0 0 0", "0 1 0", 2.846, "0 0 0.196", cyl(2.846, 0.045, 0.392)),
        ("0 0 0.3922", q90, "0 1 0", 1.37, "0 0.127 0", cyl(1.37, 0.04, 0.12)),
        ("0 0.127 0", "1 0 0 0", "0 0 1", 1.3, "0 0 0.0997", cyl(1.3, 0.04, 0.12)),
        ("0 0 0.0997", "1 0 0 0", "0 1 0", 0.365, "0 0.0771 0", cyl(0.365, 0.04, 0.04)),
    ])  # rotor inertia reflected through the gears (armature) 0.1 kg m^2 per joint


# Panda link inertials (Gaz, Cognetti, Oliva, Robuffo Giordano, De Luca 2019), Franka's kinematics
_PANDA = [
    ("0 0 0.333", "1 0 0 0", 4.970684, "0.003875 0.002081 -0.04762", "0.70337 0.70661 0.0091170 -0.000139 0.006772 0.019169"),
    ("0 0 0", "1 -1 0 0", 0.646926, "-0.003141 -0.02872 0.003495", "0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"),
    ("0 -0.316 0", "1 1 0 0", 3.228604, "0.027518 0.039252 -0.066502", "0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"),
    ("0.0825 0 0", "1 1 0 0", 3.587895, "-0.05317 0.104419 0.027454", "0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"),
    ("-0.0825 0.384 0", "1 -1 0 0", 1.225946, "-0.011953 0.041065 -0.038437", "0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"),
    ("0 0 0", "1 1 0 0", 1.666555, "0.060149 -0.014117 -0.010517", "0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"),
    ("0.088 0 0", "1 1 0 0", 0.735522, "0.010517 -0.004252 0.061597", "0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"),
]


# Franka's published joint ranges (rad)
PANDA_RANGES = ("-2.8973 2.8973", "-1.7628 1.7628", "-2.8973 2.8973", "-3.0718 -0.0698", "-2.8973 2.8973",
                "-0.0175 3.7525", "-2.8973 2.8973")


def panda_links() -> list:
    """The Panda-like arm's links in :func:`_chain`'s form."""
    return [(p, q, "0 0 1", m, c, f'fullinertia="{I}"') for p, q, m, c, I in _PANDA]


def panda_limited(name: str = "panda_like", armature: float = 0.1, effort: float = 87.0) -> str:
    """The Panda-like arm with Franka's joint limits and motors with ctrl and force ranges
    (+-``effort``), as MuJoCo's own stepping (``plant="mjx"``) sees it."""
    return _chain(name, panda_links(), armature=armature,
                  joint_attrs=tuple(f'limited="true" range="{r}"' for r in PANDA_RANGES),
                  motor_attrs=f'ctrlrange="-{effort:g} {effort:g}" forcerange="-{effort:g} {effort:g}"')


def panda(finger: bool = False) -> str:
    links = panda_links()
    hand = ('<body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">'
            '<inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>'
            '<body name="finger" pos="0 0 0.0584"><joint name="finger" type="slide" axis="0 1 0"/>'
            '<inertial pos="0 0.01 0.02" mass="0.015" diaginertia="2.4e-6 2.4e-6 1.2e-6"/></body></body>')
    if finger:
        return _chain("panda_finger", links, hand, ("finger",), armature=0.1)
    return _chain("panda", links, armature=0.1)


# KUKA LBR iiwa 14 link inertials and kinematics (mujoco_menagerie kuka_iiwa_14/iiwa14.xml; the
# fixed base body dropped): light wrist (link 7: 1.2 kg, 0.001 kg m^2 about its axis), no armature
_IIWA14 = [
    ("0 0 0.1575", "1 0 0 0", 5.76, "0 -0.03 0.12", "0.0333 0.033 0.0123"),
    ("0 0 0.2025", "0 0 1 1", 6.35, "0.0003 0.059 0.042", "0.0305 0.0304 0.011"),
    ("0 0.2045 0", "0 0 1 1", 3.5, "0 0.03 0.13", "0.025 0.0238 0.0076"),
    ("0 0 0.2155", "1 1 0 0", 3.5, "0 0.067 0.034", "0.017 0.0164 0.006"),
    ("0 0.1845 0", "0 0 1 1", 3.5, "0.0001 0.021 0.076", "0.01 0.0087 0.00449"),
    ("0 0 0.2155", "1 1 0 0", 1.8, "0 0.0006 0.0004", "0.0049 0.0047 0.0036"),
    ("0 0.081 0", "0 0 1 1", 1.2, "0 0 0.02", "0.001 0.001 0.001"),
]

# UFACTORY xArm7 link inertials and kinematics (mujoco_menagerie ufactory_xarm7/xarm7.xml) without
# the gripper, the joints' armature, damping and friction loss: a very light wrist (link 7: 0.17 kg)
_XARM7 = [
    ("0 0 0.267", "1 0 0 0", 2.382, "-0.0002 0.02905 -0.01233", "0.978953 -0.202769 -0.00441617 -0.0227264",
     "0.00569127 0.00533384 0.00293865"),
    ("0 0 0", "1 -1 0 0", 1.869, "0.00022 -0.12856 0.01735", "0.50198 0.86483 -0.00778841 0.00483285",
     "0.00959898 0.00937717 0.00201315"),
    ("0 -0.293 0", "1 1 0 0", 1.6383, "0.0466 -0.02463 -0.00768", "0.913819 0.289775 0.281481 -0.0416455",
     "0.00351721 0.00294089 0.00195868"),
    ("0.0525 0 0", "1 1 0 0", 1.7269, "0.07047 -0.11575 0.012", "0.422108 0.852026 -0.126025 0.282832",
     "0.00657137 0.00647948 0.00186763"),
    ("0.0775 -0.3425 0", "1 1 0 0", 1.3203, "-0.00032 0.01604 -0.026", "0.999311 -0.0304457 0.000577067 0.0212082",
     "0.00534729 0.00499076 0.0013489"),
    ("0 0 0", "1 1 0 0", 1.325, "0.06469 0.03278 0.02141", "-0.217672 0.772419 0.16258 0.574069",
     "0.00245421 0.00221646 0.00107273"),
    ("0.076 0.097 0", "1 -1 0 0", 0.17, "0 -0.00677 -0.01098", "0.487612 0.512088 -0.512088 0.487612",
     "0.000132176 9.3e-05 5.85236e-05"),
]


def iiwa14(armature: float = 0.0) -> str:
    """The iiwa14-like 7-joint arm (RK4 limit about 2e-4 s under Cor. 1 at K = 12, no armature)."""
    links = [(p, q, "0 0 1", m, c, f'diaginertia="{I}"') for p, q, m, c, I in _IIWA14]
    return _chain("iiwa14_like", links, armature=armature)


def xarm7(armature: float = 0.0) -> str:
    """The xArm7-like 7-joint arm, no gripper (RK4 limit about 2e-5 s under Cor. 1 at K = 12, no armature)."""
    links = [(p, q, "0 0 1", m, c, f'quat="{iq}" diaginertia="{I}"') for p, q, m, c, iq, I in _XARM7]
    return _chain("xarm7_like", links, armature=armature)


ARMS = {"2-link": two_link, "UR5e-like (6)": ur5e, "Panda-like (7)": panda, "Panda + finger (8)": lambda: panda(True)}


# ---------------------------------------------------------------------- timing helpers
def per_state_loop(fn, states, budget_s: float = 3.0) -> float:
    """Seconds per state of ``fn(*state)`` called from Python over ``states`` (best of passes)."""
    best = float("inf")
    spent = 0.0
    while spent < budget_s or best == float("inf"):
        t0 = time.perf_counter()
        for s in states:
            fn(*s)
        dt = time.perf_counter() - t0
        spent += dt
        best = min(best, dt / len(states))
        if spent > 2 * budget_s:
            break
    return best


def per_state_batched(fn, args, batch: int, k: int = 20) -> float:
    _, wall, _, _ = bench.best_of(lambda: fn(*args), k=k, budget_s=5.0, min_reps=2)
    return wall / batch


# ---------------------------------------------------------------------- one arm
def bench_arm(name: str, xml: str, batch: int, mjx_on: bool) -> dict:
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    import pinocchio as pin

    import netpbc as npc

    mj = mujoco.MjModel.from_xml_string(xml)
    n = mj.nv
    rng = np.random.default_rng(0)
    S = 256
    Q, Vq, A, W, F = (rng.uniform(-1, 1, (max(S, batch), n)) for _ in range(5))
    out = {"arm": name, "n": n}

    # Pinocchio, per state from Python
    with tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False) as fh:
        fh.write(xml)
    pm = pin.buildModelFromMJCF(fh.name)
    os.unlink(fh.name)
    pdata = pm.createData()
    states = [(Q[i], Vq[i], A[i]) for i in range(S)]
    out["pin_rnea"] = per_state_loop(lambda q, v, a: pin.rnea(pm, pdata, q, v, a), states)
    out["pin_aba"] = per_state_loop(lambda q, v, a: pin.aba(pm, pdata, q, v, a), states)
    out["pin_crba"] = per_state_loop(lambda q, v, a: pin.crba(pm, pdata, q), states)
    out["pin_coriolis"] = per_state_loop(lambda q, v, a: pin.computeCoriolisMatrix(pm, pdata, q, v), states)

    def rnea_aba(q, v, a):
        pin.rnea(pm, pdata, q, v, a)
        pin.aba(pm, pdata, q, v, a)

    out["pin_rnea_aba"] = per_state_loop(rnea_aba, states)

    # MuJoCo C API, per state
    d = mujoco.MjData(mj)

    def mj_fwd(q, v, tau):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q, v, tau
        mujoco.mj_forward(mj, d)

    def mj_inv(q, v, a):
        d.qpos[:], d.qvel[:], d.qacc[:] = q, v, a
        mujoco.mj_inverse(mj, d)

    out["mj_forward"] = per_state_loop(mj_fwd, states)
    out["mj_inverse"] = per_state_loop(mj_inv, states)

    # netpbc
    model = npc.models.from_mjcf(xml, warn_constraints=False)
    ct = lambda m, q, v, a, w, f: m.computed_torque_dynamics(q, v, a, w, f)  # noqa: E731
    batched = jax.jit(jax.vmap(ct, in_axes=(None, -1, -1, -1, -1, -1), out_axes=-1))
    X = [jnp.asarray(x[:batch].T) for x in (Q, Vq, A, W, F)]
    t0 = time.perf_counter()
    compiled = batched.lower(model, *X).compile()
    out["ct_compile_s"] = time.perf_counter() - t0
    bench.block(compiled(model, *X))
    out["ct_batch"] = per_state_batched(compiled, (model, *X), batch)
    idb = jax.jit(jax.vmap(lambda m, q, v, a: m.inverse_dynamics(q, v, a, v), in_axes=(None, -1, -1, -1), out_axes=-1))
    bench.block(idb(model, *X[:3]))
    out["id_batch"] = per_state_batched(idb, (model, *X[:3]), batch)
    one = jax.jit(ct)
    one_states = [(model, *(jnp.asarray(x[i]) for x in (Q, Vq, A, W, F))) for i in range(64)]
    bench.block(one(*one_states[0]))
    out["ct_one"] = per_state_loop(lambda *s: bench.block(one(*s)), one_states, budget_s=2.0)

    # agreement with Pinocchio: RNEA and ABA
    tau = np.asarray(idb(model, *X[:3])).T
    acc = np.asarray(jax.jit(jax.vmap(lambda m, q, v, u: m.forward_dynamics(q, v, u), in_axes=(None, -1, -1, -1),
                                      out_axes=-1))(model, X[0], X[1], X[4])).T
    err_id = max(np.abs(tau[i] - pin.rnea(pm, pdata, Q[i], Vq[i], A[i])).max() for i in range(32))
    err_fd = max(np.abs(acc[i] - pin.aba(pm, pdata, Q[i], Vq[i], F[i])).max() for i in range(32))
    out["err_vs_pin"] = float(max(err_id, err_fd))

    # MJX, vmapped
    if mjx_on:
        from mujoco import mjx

        mx = mjx.put_model(mj)
        dx = mjx.make_data(mx)
        fwd = jax.jit(jax.vmap(lambda q, v, u: mjx.forward(mx, dx.replace(qpos=q, qvel=v, qfrc_applied=u)).qacc))
        mb = min(batch, MJX_BATCH)
        Xb = [jnp.asarray(x[:mb]) for x in (Q, Vq, F)]
        t0 = time.perf_counter()
        cf = fwd.lower(*Xb).compile()
        out["mjx_compile_s"] = time.perf_counter() - t0
        bench.block(cf(*Xb))
        out["mjx_forward"] = per_state_batched(cf, Xb, mb, k=3)
    return out


# ---------------------------------------------------------------------- the ring (fresh process)
def ring_child(t_final: float) -> dict:
    t0 = time.perf_counter()
    bench.enable_x64()
    import numpy as np

    import netpbc as npc

    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = npc.models.from_mjcf(panda(), warn_constraints=False)
    net = npc.Network(npc.Graph.ring(6), model, npc.controllers.SlotineLiSync(), npc.reference.Sinusoid(0.5, 1.0))
    rng = np.random.default_rng(0)
    q0, v0 = rng.uniform(-0.5, 0.5, (6, model.dim)), rng.uniform(-0.2, 0.2, (6, model.dim))
    opts = dict(t_final=t_final, dt=1e-3, save_every=100, check_dt="off")
    traj = npc.simulate(net, q0, v0, **opts)
    bench.block(traj.q)
    e2e = time.perf_counter() - t0
    t1 = time.perf_counter()
    traj2 = npc.simulate(net, q0 + 0.01, v0, **opts)
    bench.block(traj2.q)
    run = time.perf_counter() - t1
    qd = 0.5 * np.sin(np.asarray(traj.t))
    err = np.abs(np.asarray(traj.q) - qd[:, None, None]).max(axis=(1, 2))
    return {"import_s": t_import, "e2e_s": e2e, "run_s": run, "compile_s": e2e - run, "ok": bool(np.all(traj.ok)),
            "err_start": float(err[0]), "err_end": float(err[-1]), "t_final": t_final}


def ring(t_final: float) -> dict:
    cmd = [sys.executable, __file__, "--child", f"ring:{t_final}"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------- report
def report(rows: list, ring_res: dict, machine: str) -> str:
    us = lambda s: bench.fmt(1e6 * s) if s is not None else "-"  # noqa: E731
    head = ["arm", "n", "pin rnea", "pin aba", "pin crba", "pin C(q,v)", "pin rnea+aba", "mj_forward", "mj_inverse",
            f"MJX forward (B={min(BATCH, MJX_BATCH)})", f"netpbc ct (B={BATCH})", "netpbc ct (B=1)", f"netpbc ID (B={BATCH})",
            "ct / pin rnea+aba", "ct compile (s)", "MJX compile (s)", "max err vs pin"]
    body = []
    for r in rows:
        body.append([r["arm"], r["n"], us(r["pin_rnea"]), us(r["pin_aba"]), us(r["pin_crba"]), us(r["pin_coriolis"]),
                     us(r["pin_rnea_aba"]), us(r["mj_forward"]), us(r["mj_inverse"]), us(r.get("mjx_forward")),
                     us(r["ct_batch"]), us(r["ct_one"]), us(r["id_batch"]),
                     f"{r['ct_batch'] / r['pin_rnea_aba']:.2f}", bench.fmt(r["ct_compile_s"]),
                     bench.fmt(r.get("mjx_compile_s")), f"{r['err_vs_pin']:.1e}"])
    seven = [r for r in rows if r["n"] == 7]
    worst = max(r["ct_batch"] / r["pin_rnea_aba"] for r in rows)
    targets = [
        ["ct per state at B = 1,024 / Pinocchio rnea + aba (worst arm)", f"{worst:.2f}x", "<= 1x", bench.verdict(worst <= 1.0)],
    ]
    if seven:
        c7 = seven[0]["ct_compile_s"]
        targets.append(["compile of ct, 7-joint arm", f"{c7:.1f} s", "<= 10 s", bench.verdict(c7 <= 10.0)])
    if ring_res:
        targets += [
            [f"ring of six 7-joint arms, rollout compile ({ring_res['t_final']:g} s at dt = 1e-3)",
             f"{ring_res['compile_s']:.1f} s", "<= 20 s", bench.verdict(ring_res["compile_s"] <= 20.0)],
            ["... end to end, compile included (after `import netpbc`)", f"{ring_res['e2e_s']:.1f} s", "<= 30 s",
             bench.verdict(ring_res["e2e_s"] <= 30.0)],
        ]
    ring_line = ""
    if ring_res:
        ring_line = (f"\n\nRing (fresh process): `import netpbc` {ring_res['import_s']:.1f} s; `from_mjcf` to trajectory "
                     f"{ring_res['e2e_s']:.1f} s, of which the run alone {ring_res['run_s']:.2f} s; all samples ok: "
                     f"{ring_res['ok']}; max tracking error {ring_res['err_start']:.2f} rad at t = 0, "
                     f"{ring_res['err_end']:.1e} rad at t = {ring_res['t_final']:g} s.")
    analysis = (
        "\n\n**What limits `ct`.** It is one kinematics pass, a two-column modified RNEA (`(a_r, w, g)` and "
        "`(0, w - v, 0)`, sharing `V`, `I V` and `V x W`), a CRBA and a Cholesky solve written entry by entry "
        "(a few percent of the total); `inverse_dynamics` alone (one column) costs about 0.55x "
        "Pinocchio's `rnea + aba`. Under `vmap` JAX puts the batch axis first, so every kernel runs over "
        "`(B, n, 3)` arrays with a length-3 innermost axis that does not vectorise; 3x3 products are written as "
        "three broadcast products (a `reduce` or `dot` over the length-3 axis becomes a library call per sample, "
        "4-6x slower), and optimisation barriers between the stages keep XLA from fusing a pass into loops that "
        "recompute each link's ancestors (2x). Batch 1 is JAX's dispatch cost of one jitted call. MJX: "
        "`jax.vmap(mjx.forward)` on a CPU, as measured (its general pipeline; milliseconds per state for the "
        "6- to 8-joint arms).")
    return (f"## Rigid-body kernel of MJCF agents (`benchmarks/rigid_body.py`, issue 11)\n\n{machine}\n\n"
            "Microseconds per state (Pinocchio and MuJoCo: one call per state from a Python loop; MJX and netpbc "
            "batched: one vmapped call divided by the batch; netpbc B=1: one jitted call per state). `ct` is "
            "`Model.computed_torque_dynamics` (torque `M a_r + C w + g + f` and acceleration in one pass), "
            "`ID` `Model.inverse_dynamics`. Max err: netpbc's inverse and forward dynamics against "
            "`pin.rnea` / `pin.aba` (N m, rad/s^2).\n\n"
            + bench.table(head, body) + "\n\n" + bench.table(["target", "measured", "target value", "verdict"], targets)
            + ring_line + analysis)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bench.add_output_args(ap, child=True)
    ap.add_argument("--no-mjx", action="store_true", help="skip MJX (its compile takes longest)")
    ap.add_argument("--t-final", type=float, default=10.0, help="ring horizon (s)")
    ap.add_argument("--from-json", action="store_true", help="rewrite the table from _results/rigid_body.json")
    args = ap.parse_args()
    if args.child:
        kind, _, arg = args.child.partition(":")
        print(json.dumps(ring_child(float(arg))))
        return
    if args.from_json:
        data = bench.load_json("rigid_body")
        m = data["machine"]
        machine = (f"{m['cores']} cores ({m['cpu']}), load average {m['load']} (1, 5, 15 min) at {m['date']}; "
                   + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if k != "python") + "; float64")
        bench.write_section("rigid_body", report(data["arms"], data["ring"], machine))
        return
    bench.enable_x64()
    global BATCH
    arms = ARMS
    if args.quick:
        BATCH = 64
        arms = {k: ARMS[k] for k in ("2-link", "Panda-like (7)")}
    machine = bench.machine()
    rows = []
    for name, make in arms.items():
        r = bench_arm(name, make(), BATCH, mjx_on=not args.no_mjx)
        print(json.dumps(r), flush=True)
        rows.append(r)
    ring_res = ring(1.0 if args.quick else args.t_final)
    print(json.dumps(ring_res), flush=True)
    md = report(rows, ring_res, machine)
    print(md)
    if not args.no_write and (not args.quick or args.write):
        bench.write_section("rigid_body", md)
        bench.save_json("rigid_body", {"machine": bench.machine_dict(), "arms": rows, "ring": ring_res,
                                       "targets": TARGETS})


if __name__ == "__main__":
    main()

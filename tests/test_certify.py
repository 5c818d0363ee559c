"""Certificates on the paper's Section 5 example, against closed forms and an exact solution.

The example (paper Table 1, docs/THEORY.md#section-5s-missing-graph): ``Graph.ring(6)``, unit point masses, n = 1,
``q_d = 0.36``, ``Pi = 3.5``, ``K = 12``; Prop. 1 with ``K_zeta = 5``, ``zeta_d = 0``; the sync
laws with ``Delta = 1``; Arcak with ``K_z = 5``. References:

* the rates from docs/THEORY.md's formulas evaluated here (``A`` from a dense incidence matrix);
* the storage function along the exact solution (``expm`` of the numpy closed loop), from which
  the measured decay rate (same least-squares fit) and the bound violation are recomputed;
* the docs/THEORY.md closed form of ``dS/dt`` checked against a finite difference along the numpy
  vector field.
"""

from __future__ import annotations

import functools

import equinox as eqx
import numpy as np
import pytest

import netpbc as npc
from _reference import LAWS, NumpyNetwork, PointMasses, expm_trajectory, incidence, point_mass_closed_loop, split_state

C = npc.controllers
N, QD = 6, 0.36
GAINS = {
    "artificial_spring": dict(Pi=3.5, K=12.0, K_zeta=5.0, zeta_d=0.0),
    "slotine_li_sync": dict(Pi=3.5, Delta=1.0, K=12.0),
    "backstepping_sync": dict(Pi=3.5, Delta=1.0, K=12.0),
    "arcak": dict(K=12.0, K_z=5.0, z_d=0.0),
}
CTRL = {"artificial_spring": C.ArtificialSpring, "slotine_li_sync": C.SlotineLiSync,
        "backstepping_sync": C.BacksteppingSync, "arcak": C.ArcakDiffusive}
DT, STEPS, SAVE = 1e-3, 3000, 50
RNG = np.random.default_rng(5)
Q0 = QD + RNG.uniform(-1.0, 1.0, (2, N, 1))  # two seeded samples
V0 = RNG.uniform(-0.5, 0.5, (2, N, 1))


def paper_net(law, **over):
    return npc.Network(npc.Graph.ring(N), npc.models.PointMass(1.0), CTRL[law](**{**GAINS[law], **over}),
                       npc.reference.Constant(QD))


def closed_form_rates(law):
    """docs/THEORY.md: (beta_paper, beta_tight) for unit masses (lambda_max(M) = 1)."""
    g = GAINS[law]
    if law == "artificial_spring":
        k2 = max(g["Pi"], 1.0, g["K_zeta"])
        k3 = min(g["Pi"] ** 2, g["K"], g["K_zeta"] ** 2)
        return k3 / k2, 2 * min(g["Pi"], g["K"] / 1.0, g["K_zeta"])
    if law == "backstepping_sync":
        B = incidence(N, npc.Graph.ring(N).edges)
        ev = np.linalg.eigvalsh(g["Pi"] * np.eye(N) + g["Delta"] * B @ B.T)
        return min(ev[0] ** 2, g["K"]) / max(ev[-1], 1.0), 2 * min(ev[0], g["K"] / 1.0)
    if law == "slotine_li_sync":
        return np.nan, 2 * g["K"] / 1.0
    return np.nan, np.nan


def test_paper_example_closed_form_numbers():
    """The closed forms quoted in docs/THEORY.md: Prop. 1 beta = 12/5 = 2.4, beta* = 7; Prop. 2 beta =
    12/7.5 = 1.6 (lambda(A) in [3.5, 7.5] on the 6-ring), beta* = 7."""
    assert closed_form_rates("artificial_spring") == pytest.approx((2.4, 7.0), rel=1e-15)
    assert closed_form_rates("backstepping_sync") == pytest.approx((1.6, 7.0), rel=1e-12)


def reference_storage(law, times):
    """S(t) along the exact (expm) solution of the numpy closed loop, per sample ``(2, T)``."""
    g = npc.Graph.ring(N)
    F, L = point_mass_closed_loop(law, N, g.edges, 1, np.ones(N), GAINS[law])
    npn = NumpyNetwork(law, PointMasses(np.ones(N), 1), g.edges, GAINS[law], lambda t: (np.array([QD]), np.zeros(1), np.zeros(1)))
    B = incidence(N, g.edges)
    out = []
    for b in range(2):
        z0 = {"arcak": (B.T @ Q0[b]).ravel(), "artificial_spring": np.zeros(N)}.get(law, np.zeros(0))
        X = expm_trajectory(F, L, np.concatenate([Q0[b].ravel(), V0[b].ravel(), z0]), L.reference_vector(QD, 0, 0),
                            SAVE * DT, len(times))
        q, v, z = split_state(X, N, g.num_edges, 1, law in ("arcak", "artificial_spring"))
        out.append([npn.storage(t, q[k], v[k], None if z is None else z[k]) for k, t in enumerate(times)])
    return np.array(out)


def ls_rate(t, rel, floor=1e-20):
    """Least-squares slope of -log(S/S0) over the points above ``floor`` (the documented fit)."""
    keep = rel > floor
    return -np.polyfit(t[keep], np.log(rel[keep]), 1)[0]


@functools.lru_cache(maxsize=None)
def paper_run(law):
    """(network, trajectory) of the example, 3 s, two samples; computed once per law and process.

    The default dt check (a compile per law) runs for two laws; it is tested in test_simulate.py."""
    check = {"artificial_spring": "raise", "backstepping_sync": "raise"}.get(law, "off")
    net = paper_net(law)
    return net, npc.simulate(net, Q0, V0, t_final=STEPS * DT, dt=DT, save_every=SAVE, check_dt=check)


@pytest.fixture
def runs():
    class Lazy(dict):
        def __missing__(self, law):
            return paper_run(law)

    return Lazy()


@pytest.mark.parametrize("law", LAWS)
def test_paper_example_certificate(runs, law):
    """certify holds; beta_paper / beta_tight equal docs/THEORY.md's closed forms; the measured rate and
    the bound violation equal those recomputed from the exact solution; measured rate >= beta*;
    the dS/dt residual is at round-off."""
    net, traj = runs[law]
    cert = npc.certify(net, traj)
    assert cert.holds.shape == (2,) and cert.all_hold, cert.summary()
    bp, bt = closed_form_rates(law)
    t = np.asarray(traj.t)
    S_ref = reference_storage(law, t)
    # S falls by up to 1e30: relative accuracy is meaningful down to round-off of the O(1) state
    np.testing.assert_allclose(np.asarray(traj.storage), S_ref, rtol=1e-8, atol=1e-12 * S_ref[:, :1].max())
    assert np.all(cert.storage_mismatch <= 1e-13)
    np.testing.assert_allclose(cert.lambda_max_M, 1.0, rtol=1e-14)
    assert np.all(cert.rate_residual <= 1e-10)
    if law == "arcak":
        assert np.all(np.isnan(cert.beta_paper)) and np.all(np.isnan(cert.beta_tight))
        viol = np.max(np.diff(S_ref, axis=1), axis=1) / S_ref[:, 0]
        assert np.all(viol <= 0)
        np.testing.assert_allclose(cert.max_violation, viol, rtol=1e-6, atol=1e-12)
        return
    if np.isnan(bp):
        assert np.all(np.isnan(cert.beta_paper))
    else:
        np.testing.assert_allclose(cert.beta_paper, bp, rtol=1e-12)
    np.testing.assert_allclose(cert.beta_tight, bt, rtol=1e-12)
    rel = S_ref / S_ref[:, :1]
    for b in range(2):
        measured = ls_rate(t, rel[b])
        assert cert.measured_rate[b] == pytest.approx(measured, rel=1e-6)
        # >= beta* (equal in exact arithmetic for Cor. 1 with unit masses; RK4 decays 1e-8 slower)
        assert cert.measured_rate[b] >= bt * (1 - 1e-7)
        viol = np.max(rel[b] - np.exp(-bt * t))
        assert viol <= 1e-12
        assert cert.max_violation[b] == pytest.approx(viol, abs=1e-8)
        if not np.isnan(bp):
            viol_p = np.max(rel[b] - np.exp(-bp * t))
            assert cert.max_violation_paper[b] == pytest.approx(viol_p, abs=1e-8)
    if law == "slotine_li_sync":  # unit masses: s' = -K s exactly, S_s ~ exp(-2 K t)
        np.testing.assert_allclose(cert.measured_rate, 2 * GAINS[law]["K"], rtol=1e-6)


@pytest.mark.parametrize("law", LAWS)
def test_notes_closed_form_rate_is_the_derivative(law):
    """Reference self-check: docs/THEORY.md's closed-form dS/dt equals a central difference of S along
    the numpy vector field at random states."""
    g = npc.Graph.ring(N)
    rng = np.random.default_rng(1)
    npn = NumpyNetwork(law, PointMasses(rng.uniform(0.5, 2, N), 1), g.edges, GAINS[law],
                       lambda t: (np.array([QD]), np.zeros(1), np.zeros(1)))
    nx_ = 2 * N + (g.num_edges if law in ("arcak", "artificial_spring") else 0)
    for _ in range(3):
        x = rng.normal(size=nx_)
        f = npn.rhs(0.0, x)
        eps = 1e-6
        S = lambda y: npn.storage(0.0, *npn.split(y))  # noqa: E731
        fd = (S(x + eps * f) - S(x - eps * f)) / (2 * eps)
        assert npn.storage_rate(0.0, *npn.split(x)) == pytest.approx(fd, rel=1e-8)


def test_certificate_fails_for_a_different_network(runs):
    """A trajectory certified against a network with faster promised decay (Pi = 10, K = 50,
    K_zeta = 20: beta* = 20) violates the bound: holds is False."""
    _, traj = runs["artificial_spring"]
    other = paper_net("artificial_spring", Pi=10.0, K=50.0, K_zeta=20.0)
    cert = npc.certify(other, traj)
    assert np.allclose(cert.beta_tight, 20.0)
    assert not np.any(cert.holds) and np.all(cert.max_violation > 1e-3)
    assert np.all(cert.storage_mismatch > 1e-3)  # Pi enters S: traj.storage is not this network's S


def test_certificate_fails_for_a_tampered_storage(runs):
    """A storage that increases, or that no longer equals the law's S at the saved states (even
    one that decays faster than the truth), does not certify."""
    for law in ("artificial_spring", "backstepping_sync", "arcak"):
        net, traj = runs[law]
        S = np.asarray(traj.storage).copy()
        bump = S.copy()
        bump[:, 20] *= 50.0
        cert = npc.certify(net, eqx.tree_at(lambda tr: tr.storage, traj, bump))
        assert not np.any(cert.holds), law
        faster = S * np.exp(-5.0 * np.asarray(traj.t))[None]
        cert = npc.certify(net, eqx.tree_at(lambda tr: tr.storage, traj, faster))
        assert not np.any(cert.holds), law  # caught by the storage consistency check
        assert np.all(cert.storage_mismatch > 1e-3) and any("not this network's S" in n for n in cert.notes)
        assert npc.certify(net, traj).all_hold


# ---------------------------------------------------------------------- certify says only what it checked
def _ring3(law=None, effects=()):
    law = C.ArtificialSpring() if law is None else law
    return npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=1), law, effects=effects)


Q3 = np.array([[[1.0], [0.0], [-0.5]], [[0.01], [0.0], [-0.005]]])  # the first saturates at 1 N, the second not


def test_summary_says_what_was_checked_and_how_many_samples_hold():
    """Under Saturation on one sample of two: the header names both checks and "k of B samples
    hold"; the violation and the dS/dt residual of the voided sample are printed as the
    non-increasing check and as a measurement, never next to the rate's requirement."""
    from netpbc import effects as fx

    net = _ring3(effects=(fx.Saturation(1.0),))
    cert = npc.certify(net, npc.simulate(net, Q3, np.zeros_like(Q3), t_final=2.0, dt=1e-2))
    assert cert.covered.tolist() == [False, True]
    assert cert.checked.tolist() == ["S non-increasing", "S <= S(0) exp(-beta* t)"]
    text = cert.summary()
    head = text.splitlines()[0]
    k = int(np.sum(cert.holds))
    assert f"({k} of 2 samples hold)" in head
    assert "S <= S(0) exp(-beta* t) on 1 samples, S non-increasing on 1" in head
    lines = {ln.split("=")[0].strip(): ln for ln in text.splitlines()[1:] if "=" in ln}
    # the checked residual is the covered sample's (round-off), the voided one is "not checked"
    resid = [ln for ln in text.splitlines() if ln.strip().startswith("dS/dt residual")]
    assert len(resid) == 2 and "required" in resid[0] and "not checked" in resid[1]
    assert float(resid[0].split("=")[1].split()[0]) == pytest.approx(cert.rate_residual[1], rel=1e-2)
    assert float(resid[1].split("=")[1].split()[0]) == pytest.approx(cert.rate_residual[0], rel=1e-2)
    assert "max increase" in lines and "max violation" in lines
    assert "a measurement" in lines["ultimate S/S(0)"] and "not a bound" in lines["ultimate S/S(0)"]
    from netpbc.certify import Certificate

    assert "ultimate_storage" in Certificate.MEASUREMENTS


def test_summary_without_a_rate_never_prints_the_exponential_bound():
    """A delay voids every rate: the summary says "S non-increasing" only, "(no rate claimed)",
    and no residual next to a requirement."""
    from netpbc import effects as fx

    net = _ring3(effects=(fx.Delay(0.05),))
    cert = npc.certify(net, npc.simulate(net, Q3, np.zeros_like(Q3), t_final=2.0, dt=1e-2))
    text = cert.summary()
    assert "exp(-beta" not in text and "S non-increasing" in text.splitlines()[0]
    assert f"({int(cert.holds.sum())} of 2 samples hold)" in text.splitlines()[0]
    assert "(no rate claimed)" in text
    assert all("required" not in ln for ln in text.splitlines() if "dS/dt residual" in ln)
    assert set(cert.checked.tolist()) == {"S non-increasing"}


def test_certify_refuses_another_networks_trajectory_with_one_line():
    """A trajectory whose agents, dofs or edge state are not the network's: a one-line ValueError
    naming the field, before any JAX transform (no jvp TypeError)."""
    from netpbc import effects as fx

    net = _ring3()
    traj = npc.simulate(net, Q3, np.zeros_like(Q3), t_final=0.1, dt=1e-2)
    others = {
        "traj.q": npc.Network(npc.Graph.ring(4), npc.models.PointMass(1.0, dim=1), C.ArtificialSpring()),
        "traj.q ": npc.Network(npc.Graph.ring(3), npc.models.PointMass(1.0, dim=2), C.ArtificialSpring()),
        "traj.zeta is None": None,
        "no edge state": _ring3(C.SlotineLiSync()),
        "traj.zeta has shape": _ring3(effects=(fx.Delay(0.05),)),  # 2E copies expected
    }
    sync = _ring3(C.SlotineLiSync())
    others["traj.zeta is None"] = (net, npc.simulate(sync, Q3, np.zeros_like(Q3), t_final=0.1, dt=1e-2))
    for want, other in others.items():
        other, tr = other if isinstance(other, tuple) else (other, traj)
        with pytest.raises(ValueError) as err:
            npc.certify(other, tr)
        msg = str(err.value)
        assert want.strip() in msg and "\n" not in msg, msg
    with pytest.raises(ValueError, match="netpbc.Trajectory"):
        npc.certify(net, {"q": traj.q})


def test_summary_header_names_another_networks_trajectory(runs):
    """Same shapes, another network's gains: not refused, but the header says the storage is not
    this network's, next to "FAILS (0 of 2 samples hold)"."""
    _, traj = runs["artificial_spring"]
    head = npc.certify(paper_net("artificial_spring", Pi=10.0, K=50.0, K_zeta=20.0), traj).summary().splitlines()[0]
    assert "FAILS (0 of 2 samples hold)" in head and "not this network's" in head

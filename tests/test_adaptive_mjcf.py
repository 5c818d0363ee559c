"""The adaptive laws on a ring of MJCF arms (the recursive kernel's regressor, 10 parameters per body
and one per armature): with the true parameters as the estimate the adaptive field is the nominal
law's, and under a payload on the last link the closed form of dS/dt (S with the parameter error)
matches a central difference of S along the field and is negative. No rollout: the field and S
at random states (notebooks/06_uncertain_robots.ipynb runs the ring)."""

from pathlib import Path

import numpy as np
import pytest

import netpbc as npc
from netpbc.controllers import AdaptiveBacksteppingSync, AdaptiveSlotineLiSync, BacksteppingSync, SlotineLiSync

XML = str(Path(__file__).resolve().parent.parent / "examples" / "three_link_arm.xml")
N, B = 3, 2
GAINS = dict(Pi=2.0, Delta=1.0, K=4.0)


@pytest.fixture(scope="module")
def arm():
    return npc.models.from_mjcf(XML, backend="tree")


def _ref(n):
    return npc.reference.Sinusoid(amplitude=0.4 * np.ones(n), omega=np.linspace(0.8, 1.6, n), offset=0.2 * np.ones(n))


def _states(n, p, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (N, n, B)), rng.uniform(-1, 1, (N, n, B)), rng


@pytest.mark.parametrize("pair", [(SlotineLiSync, AdaptiveSlotineLiSync), (BacksteppingSync, AdaptiveBacksteppingSync)],
                         ids=["cor1", "prop2"])
@pytest.mark.slow
def test_adaptive_field_at_the_true_parameters_is_the_nominal_laws(arm, pair):
    nominal_law, adaptive_law = pair
    n = arm.dim
    theta = np.asarray(arm.inertial_parameters())  # (p,): the law's model is the plant here
    q, v, _ = _states(n, theta.shape[-1], 0)
    nominal = npc.Network(npc.Graph.ring(N), arm, nominal_law(**GAINS), _ref(n))
    adaptive = npc.Network(npc.Graph.ring(N), arm, adaptive_law(**GAINS, Gamma=5.0), _ref(n))
    xi = np.broadcast_to(theta[None, :, None], (N, theta.shape[-1], B)).copy()
    dx_nom, _ = nominal.vector_field(0.3, npc.State(q, v, None))
    dx_ada, _ = adaptive.vector_field(0.3, npc.State(q, v, None, xi))
    np.testing.assert_allclose(np.asarray(dx_ada.q), np.asarray(dx_nom.q), rtol=0, atol=1e-12)
    scale = 1.0 + np.abs(np.asarray(dx_nom.v)).max()
    np.testing.assert_allclose(np.asarray(dx_ada.v), np.asarray(dx_nom.v), rtol=0, atol=1e-12 * scale)


@pytest.mark.slow
def test_dS_dt_under_a_payload_against_a_central_difference_along_the_field(arm):
    """The plant's last link 1.6-2.5 times as heavy (``ModelError(plant=...)``), the estimate wrong."""
    n = arm.dim
    masses = np.asarray(arm.body_mass) * np.stack([np.ones(N), np.ones(N), np.array([1.6, 2.0, 2.5])], axis=1)
    plant = npc.models.from_mjcf(XML, backend="tree", body_mass=masses)
    net = npc.Network(npc.Graph.ring(N), arm, AdaptiveSlotineLiSync(**GAINS, Gamma=5.0), _ref(n),
                      effects=(npc.effects.ModelError(plant=plant),))
    theta0 = np.asarray(arm.inertial_parameters())
    q, v, rng = _states(n, theta0.shape[-1], 1)
    xi = theta0[None, :, None] * rng.uniform(0.7, 1.3, (N, theta0.shape[-1], B))
    x = npc.State(q, v, None, xi)
    dx, _ = net.vector_field(0.4, x)
    h = 1e-5
    shift = lambda c: npc.State(q + c * h * np.asarray(dx.q), v + c * h * np.asarray(dx.v), None,  # noqa: E731
                                xi + c * h * np.asarray(dx.xi))
    central = (np.asarray(net.storage(0.4 + h, shift(1))) - np.asarray(net.storage(0.4 - h, shift(-1)))) / (2 * h)
    closed = np.asarray(net.storage_rate(0.4, x))
    np.testing.assert_allclose(closed, central, rtol=1e-6, atol=1e-8)
    assert np.all(closed < 0)

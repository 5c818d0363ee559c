"""The sweep's streaming certificate and ``certify`` share one verdict (netpbc.certificate_math):
a custom convex edge potential is certified "S non-increasing" and a run that starts at the
equilibrium holds, in both."""

import jax.numpy as jnp
import numpy as np

import netpbc as npc


def log_cosh(z, k, zd):
    return jnp.sum(k * jnp.log(jnp.cosh(z - zd)))


def test_sweep_certifies_custom_potential_and_equilibrium_like_certify():
    net = npc.Network(npc.Graph.ring(4), npc.models.PointMass(1.0), npc.controllers.ArtificialSpring(potential=log_cosh),
                      npc.reference.Constant(0.3))
    # sample 0 starts at the equilibrium (S(0) = 0), sample 1 away from it
    q0 = np.stack([np.full((4, 1), 0.3), 0.3 + np.linspace(-1, 1, 4)[:, None]])
    v0 = np.zeros_like(q0)
    df = npc.sweep(net, npc.sampling.from_arrays(q0=q0, v0=v0), t_final=1.0, dt=1e-3, num_workers=1)
    cert = npc.certify(net, npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=1))
    assert cert.guarantee == npc.controllers.NON_INCREASING
    assert df.certificate_holds.tolist() == cert.holds.tolist() == [True, True]
    # the decreasing sample really decreased: S(T) < S(0) in both
    S = np.asarray(npc.simulate(net, q0, v0, t_final=1.0, dt=1e-3, save_every=1000).storage)
    assert S[1, -1] < S[1, 0] and S[0, 0] == 0.0

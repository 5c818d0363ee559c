"""The network fields a sample sets (gains, model parameters, effect parameters): the lowest
sweeps module, used by the validation (:mod:`~netpbc.sweeps.problem`), the chunk and the host
certificate (:mod:`~netpbc.sweeps.certificate`) alike.
"""

from __future__ import annotations

import equinox as eqx

from ..effects import certificate as fxc
from ..network import Network

EFFECT_ALIASES = fxc.ALIASES  #: sample names that stand for ``<Effect>_<field>`` (``delay``: ``Delay_seconds``, ...)


def _replace_fields(net: Network, kinds: dict, values: dict) -> Network:
    """``net`` with the sampled ``values`` set: ``kinds`` maps a sample name to ``("gain" | "model" |
    "effect", field)`` (other kinds are left out)."""
    for name, (kind, field) in kinds.items():
        if kind == "gain" and getattr(getattr(net.controller, field), "inertia_scaled", False):
            # K = InertiaScaled(k): the sample sets k and the gain keeps its form (k M(q))
            net = eqx.tree_at(lambda n, f=field: getattr(n.controller, f).k, net, values[name])
        elif kind == "gain":
            net = eqx.tree_at(lambda n, f=field: getattr(n.controller, f), net, values[name])
        elif kind == "model":
            net = eqx.tree_at(lambda n, f=field: getattr(n.model, f), net, values[name])
        elif kind == "effect":
            net = fxc.with_parameter(net, *field, values[name])
    return net


def _effect_field(net: Network, name: str):
    """``(index, field)`` of a sample name ``<Effect>_<field>`` (or an alias: ``delay``, ``loss``,
    ``q_std``, ``v_std``, ``sample_period``) among the network's effects; None when it names none."""
    return fxc.parameter(net, name)

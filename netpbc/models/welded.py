"""Welded (jointless) bodies merged into one body per link, as MuJoCo's ``fusestatic`` and
Pinocchio's fixed joints do.

A body with no joint moves rigidly with its parent's link, so its inertia can be added to that
link's body once and for all: two arms whose hinge chains are identical but where one carries
an extra welded flange, camera or payload body then have the same kinematic tree (one body per
link) and stack into one network kernel (:func:`~netpbc.models.stack_mjcf`). Bodies welded to
the world (a base, a pedestal) do not move and are dropped.

Merging the bodies ``b`` on one link (masses ``m_b`` in kg, centres of mass ``c_b`` in m and
rotational inertias ``I_b = R_b diag(i_b) R_b^T`` about them in kg m^2, all in the link's
frame) gives the body of mass ``m = sum m_b``, centre of mass ``c = sum m_b c_b / m`` and
inertia about it ``I = sum_b [I_b + m_b (|d_b|^2 1 - d_b d_b^T)]``, ``d_b = c_b - c`` (the
parallel-axis theorem); its principal frame and moments come from ``I``'s eigendecomposition
(a proper rotation). The dynamics are unchanged to round-off (``tests/test_rigid_body.py``,
against MuJoCo's C API on the unmerged model).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .rigid_body import RigidBodyTree


def has_welded_bodies(tree: RigidBodyTree) -> bool:
    """Whether some link carries several bodies or some body is welded to the world (static)."""
    links = list(tree.body_link)
    return any(l < 0 for l in links) or len(set(links)) != len(links)


def merge_link_bodies(body_link, body_rot, body_pos, body_mass, body_inertia, body_names):
    """One body per link that carries any, bodies welded to the world dropped (numpy, concrete).

    Args:
        body_link: ``(nb,)`` the link of each body, ``-1`` for the world.
        body_rot, body_pos: ``(nb, 3, 3)``, ``(nb, 3)`` each body's principal frame and centre of
            mass (m) in its link's frame.
        body_mass, body_inertia: ``(nb,)`` kg, ``(nb, 3)`` principal moments (kg m^2).
        body_names: ``(nb,)`` names; the merged body keeps its link's first body's name (the body
            that carries the link's joint, MuJoCo's bodies being in depth-first order).

    Returns:
        ``(body_link, body_rot, body_pos, body_mass, body_inertia, body_names)`` of the merged
        bodies, in link order.
    """
    body_link = np.asarray(body_link)
    R, c = np.asarray(body_rot, float), np.asarray(body_pos, float)
    m, inert = np.asarray(body_mass, float), np.asarray(body_inertia, float)
    out = ([], [], [], [], [], [])
    for link in sorted({int(l) for l in body_link if l >= 0}):
        idx = np.flatnonzero(body_link == link)
        mass = float(m[idx].sum())
        com = (m[idx, None] * c[idx]).sum(0) / mass if mass > 0 else c[idx[0]].copy()
        inertia = np.zeros((3, 3))
        for b in idx:
            d = c[b] - com
            inertia += (R[b] * inert[b][None, :]) @ R[b].T + m[b] * (d @ d * np.eye(3) - np.outer(d, d))
        if len(idx) == 1:  # nothing to merge: keep the body exactly as it is
            rot, moments = R[idx[0]], inert[idx[0]]
        else:
            moments, rot = np.linalg.eigh(0.5 * (inertia + inertia.T))
            if np.linalg.det(rot) < 0:
                rot[:, 0] = -rot[:, 0]
            moments = np.maximum(moments, 0.0)
        for lst, x in zip(out, (link, rot, com, mass, moments, body_names[idx[0]])):
            lst.append(x)
    links, rots, coms, masses, moments, names = out
    return (tuple(links), np.stack(rots), np.stack(coms), np.asarray(masses), np.stack(moments), tuple(names))


def merge_welded_bodies(model):
    """``model`` (a one-agent ``backend="tree"`` MJCF model) with one body per moving link.

    Bodies without joints are merged into their link's body (module docstring) and bodies
    welded to the world are dropped, so ``body_mass (nb',)``, ``body_inertia (nb', 3)`` and
    ``body_names`` then list one body per link, named after the body that carries the link's
    joint. The dynamics (``M``, ``C``, ``g``, passive forces) are unchanged; the inertial
    parameters and regressor columns are those of the merged bodies. A model with nothing to
    merge is returned as it is.

    Raises:
        MJCFError: a model with per-agent or stacked parameters, inertial parameters set by
            ``with_inertial_parameters``, or no recursive-kernel geometry (``backend="mjx"``).
    """
    from .mjx_support import MJCFError

    tree = getattr(model, "tree", None)
    if tree is None:
        raise MJCFError(f"merge_welded_bodies: MJCF model {getattr(model, 'name', model)!r} has no recursive-kernel "
                        "geometry (backend='mjx'); load it with backend='tree'.")
    if model.num_agents_given() is not None or getattr(model, "inertial", None) is not None:
        raise MJCFError(f"merge_welded_bodies: MJCF model {model.name!r} has per-agent, stacked or theta-set inertial "
                        "parameters; merge the one-agent model first, then set them.")
    if not has_welded_bodies(tree):
        return model
    links, rot, pos, mass, inertia, names = merge_link_bodies(
        tree.body_link, tree.body_rot, tree.body_pos, model.body_mass, model.body_inertia, model.body_names)
    new_tree = RigidBodyTree(**{k: getattr(tree, k) for k in RigidBodyTree.leaf_ndim if k not in ("body_rot", "body_pos")},
                             body_rot=jnp.asarray(rot), body_pos=jnp.asarray(pos), parent=tree.parent,
                             hinge=tree.hinge, body_link=links)
    return dataclasses.replace(model, tree=new_tree, body_mass=jnp.asarray(mass), body_inertia=jnp.asarray(inertia),
                               body_names=names)

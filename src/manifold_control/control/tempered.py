"""The ring-tempered composite (beyond the paper).

Eq. 3 over a composite's PEs can be read ring by ring: with ``W_r(x)`` the summed weight
of ring ``r``'s PEs (eq. 2, times their priors) and ``u_r(x)`` ring ``r``'s own eq. 3 (its
PEs alone), the composite's action is ``sum_r W_r u_r / sum_r W_r``. The tempered
composite raises the rings' shares to a power ``beta``:

    u(x) = sum_r W_r(x)^beta u_r(x) / sum_r W_r(x)^beta

``beta = 1`` is eq. 3 exactly; ``beta > 1`` hands the state to the rings that hold the
most weight sooner (``beta -> inf``: the heaviest ring alone), ``beta < 1`` mixes more
rings. Per PE it is eq. 3 with the weight ``w_i W_{r(i)}^(beta - 1)``, so it costs one
sum per ring more than eq. 3. A composite file carries its ``beta`` in its metadata
(``info.ring_beta``; :func:`manifold_control.control.files.policy_of`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from manifold_control.control import manifold


class TemperedParams(NamedTuple):
    """A tempered composite: the PEs (``params``), each PE's ring (``ring_id``, (N,) ints
    in ``0 .. N-1``) and the exponent ``beta`` (()), all arrays (a JAX pytree)."""

    params: manifold.ManifoldParams
    ring_id: Array
    beta: Array


class TemperedPrepared(NamedTuple):
    """:class:`TemperedParams` with eq. 3's parameter terms computed once
    (:func:`manifold.prepare`)."""

    prepared: manifold.Prepared
    ring_id: Array
    beta: Array


def make(params: manifold.ManifoldParams, ring_id: ArrayLike, beta: float) -> TemperedParams:
    """The tempered composite of ``params`` whose PE ``i`` belongs to ring ``ring_id[i]``."""
    ring_id = jnp.asarray(ring_id, dtype=jnp.int32)
    if ring_id.shape != (params.centers.shape[0],):
        raise ValueError(f"ring_id must have one entry per PE ({params.centers.shape[0]}), "
                         f"got shape {ring_id.shape}")
    return TemperedParams(params, ring_id, jnp.asarray(beta, dtype=params.centers.dtype))


def prepare(tp: TemperedParams) -> TemperedPrepared:
    """:class:`TemperedPrepared` terms of ``tp`` for :func:`action_prepared`."""
    return TemperedPrepared(manifold.prepare(tp.params), tp.ring_id, tp.beta)


def action_prepared(tp: TemperedPrepared, x: Array) -> Array:
    """The tempered composite's action from :func:`prepare`'s terms (module docstring)."""
    y, w = manifold.prepared_weights(tp.prepared, x)
    # W_r per ring (at most N rings), read back per PE; a ring whose weight underflowed
    # to 0 has only PEs of weight 0, whatever its factor
    ring_w = jax.ops.segment_sum(w, tp.ring_id, num_segments=w.shape[0])[tp.ring_id]
    w = w * jnp.where(ring_w > 0, ring_w, 1.0) ** (tp.beta - 1.0)
    return manifold.prepared_mixture_of(tp.prepared, y, w)[0]


def action(tp: TemperedParams, x: Array) -> Array:
    """The tempered composite's action ``u(x)`` (module docstring).

    Args:
        tp: the composite, its rings and ``beta``.
        x: (n,) state.

    Returns:
        (m,) action; eq. 3's (:func:`manifold.action`) to round-off when ``beta = 1``.
    """
    return action_prepared(prepare(tp), x)


def _prepared_policy(tp: TemperedParams) -> tuple:
    return action_prepared, prepare(tp)


# the simulator's hook (:func:`manifold_control.simulate.prepared_policy`): rollouts of
# ``action`` evaluate ``action_prepared``, its parameter terms computed once
action.prepare = _prepared_policy

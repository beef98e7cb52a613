"""The manifold-control policy of Erez & Smart (2007), Sec. III-A, as pure JAX functions.

A policy is a set of ``N`` locally linear processing elements (PEs) placed along a gait's
limit cycle. With state ``x`` (``n``,), PE centers ``c_i``, a diagonal scale ``M`` (stored
as its diagonal ``scale``) and a scalar bandwidth ``sigma`` shared by all PEs:

* eq. 1, local policy:    ``mu_i(x) = [1, (x - c_i)^T M^T] G_i``   (``G_i`` is ``(n+1, m)``)
* eq. 2, activation:      ``w_i(x) = exp(-(x - c_i)^T M^T sigma M (x - c_i))``
* eq. 3, mixture:         ``u(x) = sum_i w_i mu_i / sum_i w_i``

Each PE also carries a log-prior ``p_i`` added to ``log w_i``; all zeros is exactly eq. 2,
and :data:`MASKED_LOG_PRIOR` switches a PE off (used to pick one ring of a composite).

The functions here act on one state and compose with ``jax.jit``, ``jax.vmap`` and every
JAX derivative; all arrays are float64. The host-side helpers (:func:`choose_sigma`,
:func:`place_centers`, :func:`fit_gains`, :func:`build_fast_index`) use NumPy/SciPy.
:func:`action_fast` evaluates eq. 3 for composites of thousands of PEs at a cost set by
the PEs near the state, not by ``N``, with a rigorous error bound.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from jax import Array, custom_batching
from jax.custom_derivatives import SymbolicZero
from jax.typing import ArrayLike

from manifold_control import _jax  # noqa: F401  (float64 before any array is made)

#: log-prior that masks a PE out: its weight is ``exp(-1e30)`` relative to an unmasked one.
MASKED_LOG_PRIOR = -1e30


class ManifoldParams(NamedTuple):
    """Parameters of a manifold controller (a JAX pytree).

    Attributes:
        centers: (N, n) PE locations ``c_i`` (eq. 1, 2).
        gains: (N, n+1, m) gain matrices ``G_i``; row 0 is the bias, rows 1: multiply
            ``M (x - c_i)`` (eq. 1).
        scale: (n,) diagonal of ``M`` (eq. 1, 2), positive.
        sigma: () bandwidth ``sigma`` (eq. 2), positive.
        log_prior: (N,) added to each ``log w_i``; zeros reproduce eq. 2 exactly.
    """

    centers: Array
    gains: Array
    scale: Array
    sigma: Array
    log_prior: Array


def make_params(
    centers: ArrayLike,
    gains: ArrayLike,
    scale: ArrayLike,
    sigma: ArrayLike,
    log_prior: ArrayLike | None = None,
) -> ManifoldParams:
    """Build :class:`ManifoldParams` as float64 JAX arrays.

    Args:
        centers: (N, n) PE centers.
        gains: (N, n+1, m) PE gains.
        scale: (n,) diagonal of ``M``.
        sigma: () bandwidth.
        log_prior: (N,) log-priors; ``None`` means zeros (plain eq. 2).

    Returns:
        The parameters; raises ``ValueError`` when the shapes disagree.
    """
    c = jnp.asarray(centers, dtype=jnp.float64)
    g = jnp.asarray(gains, dtype=jnp.float64)
    s = jnp.asarray(scale, dtype=jnp.float64)
    sg = jnp.asarray(sigma, dtype=jnp.float64)
    if c.ndim != 2:
        raise ValueError(f"centers must be (N, n), got shape {c.shape}")
    n_pe, n = c.shape
    if g.ndim != 3 or g.shape[:2] != (n_pe, n + 1):
        raise ValueError(f"gains must be ({n_pe}, {n + 1}, m), got shape {g.shape}")
    if s.shape != (n,):
        raise ValueError(f"scale must be ({n},), got shape {s.shape}")
    if sg.shape != ():
        raise ValueError(f"sigma must be a scalar, got shape {sg.shape}")
    lp = jnp.zeros(n_pe) if log_prior is None else jnp.asarray(log_prior, dtype=jnp.float64)
    if lp.shape != (n_pe,):
        raise ValueError(f"log_prior must be ({n_pe},), got shape {lp.shape}")
    return ManifoldParams(c, g, s, sg, lp)


# --- eqs. 1-3 -------------------------------------------------------------------------


def scaled_offsets(params: ManifoldParams, x: Array) -> Array:
    """Offsets ``M (x - c_i)`` of a state from every PE (eqs. 1, 2).

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (N, n) scaled offsets.
    """
    return (x - params.centers) * params.scale


def log_weights(params: ManifoldParams, x: Array) -> Array:
    """Un-normalized log activations ``log w_i + p_i`` (eq. 2 plus the log-prior).

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (N,) ``-sigma |M (x - c_i)|^2 + log_prior_i``.
    """
    d = scaled_offsets(params, x)
    return -params.sigma * jnp.sum(d * d, axis=-1) + params.log_prior


def log_max_weight(params: ManifoldParams, x: Array) -> Array:
    """Largest un-normalized log activation, ``max_i (log w_i + p_i)`` (eq. 2).

    A state is "far from every PE" when this is very negative (see :func:`is_far`); eq. 3
    is still defined there and :func:`action` still returns the nearest PEs' mixture.

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        () the maximum log-weight.
    """
    return jnp.max(log_weights(params, x))


def is_far(params: ManifoldParams, x: Array, threshold: float = -50.0) -> Array:
    """Whether a state is far from every PE: ``log_max_weight(x) < threshold``.

    With the default ``-50`` every PE's weight is below ``exp(-50) ~ 2e-22``: the
    state lies more than ``sqrt(50 / sigma)`` scaled units from the manifold.

    Args:
        params: the controller.
        x: (n,) state.
        threshold: log-weight threshold.

    Returns:
        () bool.
    """
    return log_max_weight(params, x) < threshold


def activation(params: ManifoldParams, x: Array) -> Array:
    """Normalized activations ``w_i / sum_j w_j`` (eqs. 2, 3), computed stably.

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (N,) non-negative weights summing to one (the share of each PE in eq. 3).
    """
    return jax.nn.softmax(_offsets_and_relative_log_weights(params, x)[1])


def local_actions(params: ManifoldParams, x: Array) -> Array:
    """Every PE's local linear policy ``mu_i(x)`` (eq. 1).

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (N, m) local actions.
    """
    d = scaled_offsets(params, x)
    return params.gains[:, 0, :] + jnp.einsum("ik,ikj->ij", d, params.gains[:, 1:, :])


def _relative_log_weights(
    d: Array, zc: Array, log_prior: Array, sigma: Array
) -> tuple[Array, Array]:
    """Log-weights (eq. 2 plus log-prior) relative to the largest, accurate far away.

    Far from every PE, ``sigma |d_i|^2`` is huge and loses ``sigma |d|^2 eps`` absolutely,
    which is what matters in eq. 3. The difference to the largest (PE ``j``) is instead
    computed as ``-sigma (M c_j - M c_i) . (d_i + d_j)``, from O(1) center differences.

    Args:
        d: (P, n) scaled offsets ``M (x - c_i)``.
        zc: (P, n) scaled centers ``M c_i``.
        log_prior: (P,) log-priors (``-inf`` drops a PE).
        sigma: () bandwidth.

    Returns:
        ``(rel, top)``: (P,) ``log w_i + p_i - (log w_j + p_j)`` and () the largest
        log-weight ``log w_j + p_j`` (plain formula).
    """
    log_w = -sigma * jnp.sum(d * d, axis=-1) + log_prior
    j = jnp.argmax(log_w)
    rel = -sigma * jnp.sum((zc[j] - zc) * (d + d[j]), axis=-1) + (log_prior - log_prior[j])
    return rel, log_w[j]


def _offsets_and_relative_log_weights(params: ManifoldParams, x: Array) -> tuple[Array, Array]:
    """Scaled offsets (N, n) and relative log-weights (N,) of all PEs (eq. 2)."""
    d = scaled_offsets(params, x)
    zc = params.centers * params.scale
    return d, _relative_log_weights(d, zc, params.log_prior, params.sigma)[0]


def _mix_features(d: Array, log_w: Array) -> tuple[Array, Array]:
    """Normalized weight times regressor (eqs. 1-3) and the log of the weight sum.

    Args:
        d: (P, n) scaled offsets ``M (x - c_i)``.
        log_w: (P,) log-weights (``-inf`` drops a PE).

    Returns:
        ``(F, lse)``: (P, n+1) ``a_i [1, d_i]`` and () ``log sum_i w_i``.
    """
    top = jax.lax.stop_gradient(jnp.max(log_w))  # u is invariant to this shift
    w = jnp.exp(log_w - top)
    total = jnp.sum(w)
    f = (w / total)[:, None] * jnp.concatenate([jnp.ones_like(d[:, :1]), d], axis=1)
    return f, top + jnp.log(total)


def _mix(d: Array, log_w: Array, gains: Array) -> tuple[Array, Array]:
    """Eq. 3 over P PEs: d (P, n), log_w (P,), gains (P, n+1, m) -> ((m,), lse ()).

    The local actions ``mu_i`` (eq. 1) first, then their weighted mean: the same numbers
    as ``sum_ik F_ik G_ik`` (:func:`_mix_features`) to round-off, about twice as fast on
    CPU (no (P, n+1) weighted regressor is formed).
    """
    top = jax.lax.stop_gradient(jnp.max(log_w))  # u is invariant to this shift
    w = jnp.exp(log_w - top)
    total = jnp.sum(w)
    regressor = jnp.concatenate([jnp.ones_like(d[:, :1]), d], axis=1)
    mu = jnp.einsum("ik,ikj->ij", regressor, gains)
    return (w @ mu) / total, top + jnp.log(total)


def features(params: ManifoldParams, x: Array) -> Array:
    """Regressors ``F`` with ``u(x) = einsum('ik,ikj->j', F, G)`` (eqs. 1-3).

    ``F_ik = a_i(x) [1, M (x - c_i)]_k`` with ``a_i`` the normalized activation. Since
    ``u`` is linear in ``G``, ``F`` is also ``du_j / dG_ikj``.

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (N, n+1) features.
    """
    return _mix_features(*_offsets_and_relative_log_weights(params, x))[0]


@jax.custom_jvp
def action(params: ManifoldParams, x: Array) -> Array:
    """The manifold-control action ``u(x)`` (eqs. 1-3), dense over all PEs.

    Written so that XLA sees matrix products: with ``r`` the mean scaled center,
    ``y = M x - r`` and ``z_i = M c_i - r``,

    * ``log w_i + p_i = sigma (2 z_i . y - |z_i|^2) + p_i`` plus the PE-independent
      ``-sigma |y|^2``, which cancels in eq. 3 (eq. 2);
    * ``mu_i = (G_i[0] - z_i^T G_i[1:]) + y^T G_i[1:]`` (eq. 1), so
      ``u = sum_i a_i (G_i[0] - z_i^T G_i[1:]) + y^T sum_i a_i G_i[1:]``, with ``a_i``
      the normalized weights (eq. 3).

    Under ``vmap`` over states the PE sums become two (B, N) matrix products instead of a
    (B, N, n) gather and N small products per state. Centering on ``r`` keeps the
    rounding of the log-weights at about ``eps sigma |y| |z_i|``, with ``|z_i|`` at most
    the spread of the centers: near the PEs of a compass composite the action is within
    ~5e-12 relative of eq. 3 in exact arithmetic, and far from every PE it is still
    finite and accurate, the mixture of the nearest PEs' local policies.

    Derivatives (``custom_jvp``; forward and reverse, in ``x`` and ``params``) are those
    of the same eq. 3 written with offsets to every center (``mu_i`` from ``M (x - c_i)``,
    log-weights relative to the largest): reverse mode through that form is about 25%
    cheaper than through the matrix products (the RABBIT gradient, ``docs/benchmarks.md``).
    The primal output of a derivative is this function's, bit for bit, so a computation
    does not change its values by being differentiated.

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (m,) action.
    """
    zc = params.centers * params.scale
    ref = jax.lax.stop_gradient(jnp.mean(zc, axis=0))  # u does not depend on it
    z = zc - ref
    y = x * params.scale - ref
    log_w = params.sigma * (2.0 * (z @ y) - jnp.sum(z * z, axis=-1)) + params.log_prior
    w = jnp.exp(log_w - jax.lax.stop_gradient(jnp.max(log_w)))  # u is invariant to the shift
    a = w / jnp.sum(w)
    slopes = params.gains[:, 1:, :]
    bias = params.gains[:, 0, :] - jnp.sum(z[:, :, None] * slopes, axis=1)
    mixed_slopes = (a @ slopes.reshape(slopes.shape[0], -1)).reshape(slopes.shape[1:])
    return a @ bias + jnp.sum(y[:, None] * mixed_slopes, axis=0)


def _action_by_centers(params: ManifoldParams, x: Array) -> Array:
    """Eq. 3 from the offsets to every center and their relative log-weights: the form
    :func:`action` is differentiated through (see its docstring)."""
    d, rel = _offsets_and_relative_log_weights(params, x)
    return _mix(d, rel, params.gains)[0]


@action.defjvp
def _action_jvp(primals: tuple, tangents: tuple) -> tuple[Array, Array]:
    _, tangent = jax.jvp(_action_by_centers, primals, tangents)
    return action(*primals), tangent


class Prepared(NamedTuple):
    """The terms of :func:`action` that depend on the parameters only, computed once
    (a JAX pytree; build it with :func:`prepare`).

    With ``r`` the mean scaled center and ``z_i = M c_i - r`` (eqs. 1-3, as in
    :func:`action`):

    Attributes:
        params: the controller (for derivatives).
        ref: (n,) ``r``.
        weight_slopes: (n, N) ``2 sigma z_i``, so that ``log w_i + p_i`` is
            ``y . (2 sigma z_i) + offsets_i`` up to the PE-independent ``-sigma |y|^2``.
        offsets: (N,) ``p_i - sigma |z_i|^2``.
        bias: (N, m) ``G_i[0] - z_i^T G_i[1:]``.
        slopes: (N, n m) ``G_i[1:]``, flattened.
    """

    params: ManifoldParams
    ref: Array
    weight_slopes: Array
    offsets: Array
    bias: Array
    slopes: Array


def prepare(params: ManifoldParams) -> Prepared:
    """:class:`Prepared` terms of ``params`` for :func:`action_prepared`."""
    zc = params.centers * params.scale
    ref = jnp.mean(zc, axis=0)
    z = zc - ref
    slopes = params.gains[:, 1:, :]
    return Prepared(params, ref, (2.0 * params.sigma * z).T,
                    params.log_prior - params.sigma * jnp.sum(z * z, axis=-1),
                    params.gains[:, 0, :] - jnp.sum(z[:, :, None] * slopes, axis=1),
                    slopes.reshape(slopes.shape[0], -1))


@jax.custom_jvp
def action_prepared(prepared: Prepared, x: Array) -> Array:
    """:func:`action` from :func:`prepare`'s terms: eq. 3 without the per-call work on the
    parameters (``N (n + 1) m`` products and their kernels, redone at every call of
    :func:`action` inside a simulation loop), about 1.7x faster for a batch of 16
    states of a 1650-PE compass composite. Its value equals :func:`action`'s to
    round-off (the sums run in another order: ~1e-14 relative). Its derivatives are
    :func:`action`'s: in ``prepared.params`` by the same formula, in ``x`` alone (the
    impact location of every simulation) from the prepared terms, equal to round-off and
    about 5x cheaper for a 1,650-PE composite.

    Args:
        prepared: from :func:`prepare`.
        x: (n,) state.

    Returns:
        (m,) action.
    """
    return _prepared_mixture(prepared, x)[0]


def _prepared_mixture(prepared: Prepared, x: Array) -> tuple[Array, tuple]:
    """:func:`action_prepared`'s ``u``, and the terms its state tangent reuses:
    ``y = M x - r``, the shifted weights ``w``, their sum and the mixed slopes."""
    return prepared_mixture_of(prepared, *prepared_weights(prepared, x))


def prepared_weights(prepared: Prepared, x: Array) -> tuple[Array, Array]:
    """``y = M x - r`` and eq. 2's weights ``w_i`` (times the priors) from the prepared
    terms, all divided by the largest (eq. 3 is invariant to that shift)."""
    y = x * prepared.params.scale - prepared.ref
    log_w = y @ prepared.weight_slopes + prepared.offsets
    return y, jnp.exp(log_w - jnp.max(log_w))


def prepared_mixture_of(prepared: Prepared, y: Array, w: Array) -> tuple[Array, tuple]:
    """Eq. 3's mixture ``sum_i w_i mu_i(x) / sum_i w_i`` of the local policies for any
    non-negative weights ``w`` (:func:`prepared_weights`' for eq. 3 itself), with the
    terms :func:`action_prepared`'s state tangent reuses."""
    total = jnp.sum(w)
    mixed = (w @ prepared.slopes).reshape(y.shape[0], -1)
    return (w @ prepared.bias + y @ mixed) / total, (y, w, total, mixed)


def _state_tangent(prepared: Prepared, x_dot: Array, u: Array, terms: tuple) -> Array:
    """``du/dx . x_dot`` of :func:`action_prepared` (``u``, ``terms`` from
    :func:`_prepared_mixture`) from the prepared terms: with ``a = w / sum(w)`` and
    ``d log w_i = y_dot . (2 sigma z_i)`` (``y_dot = M x_dot``),
    ``du = sum_i a_i (d log w_i) (mu_i - u) + y_dot^T sum_i a_i G_i[1:]`` (eqs. 1-3):
    the same matrix products as the action."""
    y, w, total, mixed = terms
    y_dot = x_dot * prepared.params.scale
    w_dot = w * (y_dot @ prepared.weight_slopes)
    mixed_dot = (w_dot @ prepared.slopes).reshape(y.shape[0], -1)
    return (w_dot @ prepared.bias + y @ mixed_dot + y_dot @ mixed - u * jnp.sum(w_dot)) / total


def _is_zero(tangent: Any) -> bool:
    return all(isinstance(t, SymbolicZero) for t in jax.tree_util.tree_leaves(
        tangent, is_leaf=lambda t: isinstance(t, SymbolicZero)))


def _instantiate(tangent: Any, primal: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda t, p: jnp.zeros_like(p) if isinstance(t, SymbolicZero) else t, tangent, primal,
        is_leaf=lambda t: isinstance(t, SymbolicZero))


def _moves_gain_terms(prepared_dot: Prepared) -> bool:
    """Whether a tangent of :class:`Prepared` moves ``bias`` or ``slopes``."""
    return not _is_zero((prepared_dot.bias, prepared_dot.slopes))


def _gains_only(prepared_dot: Prepared) -> bool:
    """Whether a tangent of :class:`Prepared` moves the gains' terms alone (``bias``,
    ``slopes``; the pathwise gradient's case): the weights' terms and every parameter
    but the gains have symbolic-zero tangents, and the gains' tangent, if any, reached
    ``bias`` or ``slopes`` (as it does through :func:`prepare`)."""
    p = prepared_dot.params
    fixed = (prepared_dot.ref, prepared_dot.weight_slopes, prepared_dot.offsets,
             p.centers, p.scale, p.sigma, p.log_prior)
    return _is_zero(fixed) and (_moves_gain_terms(prepared_dot) or _is_zero(p.gains))


def _action_prepared_jvp(primals: tuple, tangents: tuple) -> tuple[Array, Array]:
    """Tangents from the prepared terms where the weights do not move: in ``x`` (a
    simulation's impact location, any state Jacobian; :func:`_state_tangent`) and in the
    gains (eq. 3 is linear in ``bias`` and ``slopes``: the tangent is the mixture of
    their tangents with the same weights, :func:`prepared_mixture_of`); any other tangent
    in the parameters through :func:`_action_by_centers`, as :func:`action`'s."""
    (prepared, x), (prepared_dot, x_dot) = primals, tangents
    u, terms = _prepared_mixture(prepared, x)
    if _gains_only(prepared_dot):
        tangent = jnp.zeros_like(u)
        if _moves_gain_terms(prepared_dot):
            y, w = terms[:2]
            moved = prepared._replace(bias=_instantiate(prepared_dot.bias, prepared.bias),
                                      slopes=_instantiate(prepared_dot.slopes, prepared.slopes))
            tangent = prepared_mixture_of(moved, y, w)[0]
        if not isinstance(x_dot, SymbolicZero):
            tangent = tangent + _state_tangent(prepared, x_dot, u, terms)
        return u, tangent
    _, tangent = jax.jvp(_action_by_centers, (prepared.params, x),
                         (_instantiate(prepared_dot, prepared).params, _instantiate(x_dot, x)))
    return u, tangent


action_prepared.defjvp(_action_prepared_jvp, symbolic_zeros=True)


def _prepared_policy(params: ManifoldParams) -> tuple[Callable[[Any, Array], Array], Prepared]:
    return action_prepared, prepare(params)


# the simulator's hook (``simulate.prepared_policy``): a rollout of ``action`` evaluates
# ``action_prepared``, its parameter terms computed once, outside the integration loop
action.prepare = _prepared_policy


def action_gain_jacobian(params: ManifoldParams, x: Array) -> Array:
    """Jacobian ``du_j / dG_ikl = F_ik delta_jl`` of eq. 3 with respect to the gains.

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (m, N, n+1, m) Jacobian.
    """
    f = features(params, x)
    eye = jnp.eye(params.gains.shape[-1], dtype=f.dtype)
    return jnp.einsum("ik,jl->jikl", f, eye)


def action_state_jacobian(params: ManifoldParams, x: Array) -> Array:
    """Jacobian ``du / dx`` of eqs. 1-3.

    Args:
        params: the controller.
        x: (n,) state.

    Returns:
        (m, n) Jacobian.
    """
    return jax.jacfwd(action, argnums=1)(params, x)


# --- host-side construction -------------------------------------------------------------


def pad_rows(rows: ArrayLike, minimum: int = 32) -> np.ndarray:
    """``rows`` (K, ...) with its last row repeated up to the next power of two (at least
    ``minimum``): evaluations of sets of states whose size changes from ring to ring
    (a recorded stride's length) share one compiled program per size bucket. A maximum
    over the rows, or the first K rows of a row-wise map, is unchanged."""
    rows = np.asarray(rows, dtype=np.float64)
    size = max(minimum, 1 << max(0, int(rows.shape[0]) - 1).bit_length())
    return np.concatenate([rows, np.repeat(rows[-1:], size - rows.shape[0], axis=0)])


@jax.jit
def _max_share_jit(params: ManifoldParams, states: Array) -> Array:
    return jnp.max(jax.vmap(activation, in_axes=(None, 0))(params, states))


def max_share(params: ManifoldParams, states: ArrayLike) -> float:
    """Largest share of any one PE in eq. 3 over a set of states.

    Args:
        params: the controller.
        states: (K, n) states.

    Returns:
        ``max_k max_i a_i(x_k)``, with ``a_i`` the normalized activation.
    """
    return float(_max_share_jit(params, jnp.asarray(pad_rows(states))))


def choose_sigma(
    centers: ArrayLike,
    scale: ArrayLike,
    ring_states: ArrayLike,
    max_share: float = 0.4,
) -> tuple[float, float]:
    """Sec. III-A's bandwidth rule: no PE carries more than ``max_share`` of the action.

    The largest normalized weight at a state grows with ``sigma`` (the nearest PE's share
    ``1 / sum_j exp(-sigma (d_j^2 - d_min^2))`` does), so the largest admissible ``sigma``
    is found by bisection in ``log sigma`` until the bracket is 1e-12 relative.

    Args:
        centers: (N, n) PE centers.
        scale: (n,) diagonal of ``M``.
        ring_states: (K, n) states on the ring (e.g. the recorded cycle).
        max_share: the bound on any PE's share (the paper uses 0.4).

    Returns:
        ``(sigma, achieved)``: the largest ``sigma`` whose max share over ``ring_states`` is
        ``<= max_share``, and that max share.
    """
    c = np.asarray(centers, dtype=np.float64)
    n_pe = c.shape[0]
    if not 1.0 / n_pe < max_share < 1.0:
        raise ValueError(f"max_share must lie in (1/N, 1) = ({1.0 / n_pe:.3g}, 1), got {max_share}")
    zeros = np.zeros((n_pe, c.shape[1] + 1, 1))
    states = jnp.asarray(pad_rows(ring_states))

    def share(log_sigma: float) -> float:
        p = make_params(c, zeros, scale, math.exp(log_sigma))
        return float(_max_share_jit(p, states))

    z = c * np.asarray(scale, dtype=np.float64)
    gaps = np.sum((z - np.roll(z, 1, axis=0)) ** 2, axis=1)
    lo = hi = -math.log(max(float(np.median(gaps)), 1e-300))
    while share(lo) > max_share:
        lo -= 2.0
    while share(hi) <= max_share:
        hi += 2.0
        if hi - lo > 400.0:
            raise ValueError(f"no sigma reaches a max share above {max_share} on these states")
    while hi - lo > 1e-12 * max(1.0, abs(lo)):
        mid = 0.5 * (lo + hi)
        if share(mid) <= max_share:
            lo = mid
        else:
            hi = mid
    return math.exp(lo), share(lo)


def place_centers(
    cycle_states: ArrayLike, n_pe: int, scale: ArrayLike, *, closed: bool = True
) -> np.ndarray:
    """Place PEs evenly by arclength along one recorded cycle (Sec. III-B.3).

    The cycle is measured in the scaled space ``M x`` and the centers interpolate it
    linearly, starting at ``cycle_states[0]``. A ``closed`` cycle is joined from its last
    state back to its first; an open one (a walker's stride, whose impact jumps from the
    last state back to the first) gets its first and last PE on the path's two ends and
    none on the jump.

    Args:
        cycle_states: (K, n) one cycle of the limit cycle, ``K >> n_pe``.
        n_pe: number of PEs.
        scale: (n,) diagonal of ``M``.
        closed: whether the path closes on itself.

    Returns:
        (n_pe, n) float64 centers.
    """
    x = np.asarray(cycle_states, dtype=np.float64)
    path = np.concatenate([x, x[:1]], axis=0) if closed else x
    seg = np.linalg.norm(np.diff(path, axis=0) * np.asarray(scale, dtype=np.float64), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        raise ValueError("cycle_states has zero length in the scaled space")
    targets = s[-1] * np.arange(n_pe) / (n_pe if closed else n_pe - 1)
    k = np.clip(np.searchsorted(s, targets, side="right") - 1, 0, len(seg) - 1)
    frac = np.divide(targets - s[k], seg[k], out=np.zeros_like(targets), where=seg[k] > 0)
    return path[k] + frac[:, None] * (path[k + 1] - path[k])


def fit_gains(
    centers: ArrayLike,
    scale: ArrayLike,
    sigma: float,
    X: ArrayLike,
    U: ArrayLike,
    ridge: float = 0.0,
    log_prior: ArrayLike | None = None,
) -> tuple[np.ndarray, dict]:
    """Least-squares gains reproducing target actions (Sec. III-A and III-B.3).

    ``u`` is linear in ``G`` (eq. 3), so ``G`` solves ``min |Phi g - U|^2 + ridge |g|^2``
    with ``Phi`` the (S, N(n+1)) matrix of :func:`features`; SciPy's SVD-based ``lstsq``
    solves it (the ridge as extra rows ``sqrt(ridge) I``, never normal equations).

    Args:
        centers: (N, n) PE centers.
        scale: (n,) diagonal of ``M``.
        sigma: bandwidth.
        X: (S, n) sample states.
        U: (S, m) target actions.
        ridge: Tikhonov weight (0: plain least squares, minimum norm if rank deficient).
        log_prior: (N,) log-priors, ``None`` for zeros.

    Returns:
        ``(gains, report)``: (N, n+1, m) gains and a dict with ``rms``, ``max_abs``,
        ``rel_rms`` (rms / rms(U); 0 when both vanish), ``rank``, ``n_samples``,
        ``n_unknowns`` -- the errors are those of the fit on the samples.
    """
    c = np.asarray(centers, dtype=np.float64)
    n_pe, n = c.shape
    targets = np.asarray(U, dtype=np.float64)
    m = targets.shape[1]
    params = make_params(c, np.zeros((n_pe, n + 1, 1)), scale, sigma, log_prior)
    phi = np.asarray(_design_jit(params, jnp.asarray(X, dtype=jnp.float64)))
    if ridge > 0.0:
        a = np.concatenate([phi, math.sqrt(ridge) * np.eye(phi.shape[1])])
        b = np.concatenate([targets, np.zeros((phi.shape[1], m))])
    else:
        a, b = phi, targets
    g, _, rank, _ = scipy.linalg.lstsq(a, b, lapack_driver="gelsd")
    resid = phi @ g - targets
    rms = float(np.sqrt(np.mean(resid**2)))
    rms_u = float(np.sqrt(np.mean(targets**2)))
    if rms_u > 0.0:
        rel = rms / rms_u
    else:
        rel = 0.0 if rms == 0.0 else math.inf
    report = {
        "rms": rms,
        "max_abs": float(np.max(np.abs(resid))),
        "rel_rms": rel,
        "rank": int(rank),
        "n_samples": int(phi.shape[0]),
        "n_unknowns": int(phi.shape[1]),
    }
    return g.reshape(n_pe, n + 1, m), report


@jax.jit
def _design_jit(params: ManifoldParams, states: Array) -> Array:
    f = jax.vmap(features, in_axes=(None, 0))(params, states)
    return f.reshape(states.shape[0], -1)


# --- fast evaluation --------------------------------------------------------------------


class FastIndex(NamedTuple):
    """Tiles of PEs precomputed for :func:`action_fast` (a JAX pytree).

    Build it with :func:`build_fast_index`; rebuild it whenever ``params`` change. The
    live PEs (log-prior within ``prior_cut`` of the largest) are cut into ``T`` tiles of at
    most ``S`` consecutive PEs of one ring, and runs of consecutive tiles form ``Q``
    groups. In the scaled space ``z = M x``, tile ``t`` has a center ``b_t`` and, for each
    level ``l``, ``K_l`` candidate tiles (the nearest to ``b_t``) and an exclusion radius
    ``R_lt``: every live PE outside those candidates is at least ``R_lt`` from ``b_t``.
    Group ``g`` has a center and the ``J`` tiles among which the nearest tile center is
    sought.

    Attributes:
        params: the controller the index was built from.
        group_center: (Q, n) group centers.
        group_center_sq: (Q,) their squared norms.
        group_tiles: (Q, J) int tiles searched when a group center is the nearest.
        tile_center: (T, n) ``b_t``.
        tile_center_sq: (T,) ``|b_t|^2``.
        candidates: per level, (T, K_l) int tiles evaluated when ``b_t`` is the nearest
            tile center.
        exclusion: per level, (T,) ``R_lt``.
        tile_pe: (T, S) int PE index of each slot (padding repeats a member).
        tile_valid: (T, S) bool, False on padding.
        tile_z: (T, S, n) scaled PE centers ``M c_i``.
        tile_gains: (T, S, n+1, m) PE gains.
        tile_log_prior: (T, S) PE log-priors, ``-inf`` on padding.
        gain_bias: () ``a = max_il |G_i[0, l]|``.
        gain_slope: () ``b = max_il |G_i[1:, l]|_2``, so ``|mu_il| <= a + b |M (x - c_i)|``.
        n_live: () number of live PEs.
        live_log_prior: () their largest log-prior ``P``.
        n_masked: () number of masked-out PEs.
        masked_log_prior: () their largest log-prior (``-inf`` if none).
        rtol: () relative tolerance of :func:`action_fast`.
    """

    params: ManifoldParams
    group_center: Array
    group_center_sq: Array
    group_tiles: Array
    tile_center: Array
    tile_center_sq: Array
    candidates: tuple[Array, ...]
    exclusion: tuple[Array, ...]
    tile_pe: Array
    tile_valid: Array
    tile_z: Array
    tile_gains: Array
    tile_log_prior: Array
    gain_bias: Array
    gain_slope: Array
    n_live: Array
    live_log_prior: Array
    n_masked: Array
    masked_log_prior: Array
    rtol: Array


def _runs(items: np.ndarray, ring: np.ndarray, size: int) -> list[np.ndarray]:
    """Cut ``items`` into runs of <= size consecutive items of one ring each."""
    runs = []
    for r in dict.fromkeys(ring.tolist()):
        members = items[ring == r]
        runs.extend(np.array_split(members, -(-len(members) // size)))
    return runs


def _pad(runs: list[np.ndarray], size: int) -> np.ndarray:
    """Stack runs into (len(runs), size), padding each with its first item."""
    return np.stack([np.pad(r, (0, size - len(r)), mode="edge") for r in runs])


def _balls(z: np.ndarray, runs: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Centroids (len(runs), n) of the points ``z[run]`` and the largest distance to one."""
    centers = np.stack([z[r].mean(axis=0) for r in runs])
    radius = max(float(np.linalg.norm(z[r] - centers[j], axis=1).max()) for j, r in enumerate(runs))
    return centers, radius


def _group_search(
    z: np.ndarray,
    slots: np.ndarray,
    valid: np.ndarray,
    center: np.ndarray,
    radius: float,
    ring: np.ndarray,
    size: int,
    margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Group centers (Q, n) and the tiles (Q, J) to search per group (see build_fast_index)."""
    n_tiles = len(slots)
    runs = _runs(np.arange(n_tiles), ring[slots[:, 0]], size)
    gcenter, gradius = _balls(z, [slots[r][valid[r]] for r in runs])
    dist = np.linalg.norm(gcenter[:, None, :] - center[None, :, :], axis=-1)
    near = dist <= 2.0 * margin + gradius + radius
    n_near = int(near.sum(axis=1).max())
    if len(runs) + n_near >= n_tiles:
        return center.mean(axis=0, keepdims=True), np.arange(n_tiles)[None, :]
    return gcenter, _pad([np.flatnonzero(row) for row in near], n_near)


def _candidate_levels(
    ordered: np.ndarray, order: np.ndarray, reaches: list[float], max_tiles: int
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per reach: candidate tiles (T, K) and exclusion radii (T,). Levels after the first
    with more than ``max_tiles`` tiles are dropped: the dense sum, the last resort, costs
    about as much."""
    n_tiles = order.shape[1]
    candidates, exclusion = [], []
    for reach in sorted(reaches):
        k = int(np.max(np.sum(ordered < reach, axis=1)))
        if k >= n_tiles or (candidates and k > max_tiles):
            break
        if candidates and k == candidates[-1].shape[1]:
            continue
        candidates.append(order[:, :k])
        exclusion.append(ordered[:, k] * (1.0 - 1e-12))  # rounding guard
    if not candidates:  # few tiles: one level of all of them, nothing excluded
        candidates, exclusion = [order], [np.full(n_tiles, 1e100)]
    return candidates, exclusion


def build_fast_index(
    params: ManifoldParams,
    ring_id: ArrayLike | None = None,
    *,
    tile_size: int = 4,
    group_size: int | None = None,
    margins: tuple[float, ...] | None = None,
    rtol: float = 1e-10,
    prior_cut: float = 700.0,
) -> FastIndex:
    """Precompute the tiles, groups and candidate levels of :func:`action_fast` (host side).

    Sizing, for a state within ``margin`` (scaled) of a live PE:

    * ``K_l``: the smallest count for which every tile's exclusion radius reaches
      ``sqrt(g / sigma + margin_l^2) + r + margin_l``, with ``r`` the largest tile radius
      and ``g = log(10 N / rtol)``; then the bound of :func:`action_fast` holds at level
      ``l`` for states within ``margin_l`` of a live PE (the 10 allows for
      ``(a + b L) / |u|``).
    * ``J``: group ``g`` lists every tile with ``|b_t - c_g| <= 2 margin + R_Q + r``
      (largest margin; ``R_Q`` the largest group radius), which holds the tile center
      nearest to such a state; if ``Q + J >= T`` one group holds all tiles.

    A level after the first with more than a quarter of the tiles is not kept (under
    ``vmap`` its gathered candidates cost about as much as the dense sum); if the first
    would hold every tile, it holds them all and excludes nothing. The run-time check is
    rigorous whatever the sizes are.

    Args:
        params: the controller.
        ring_id: (N,) ring of each PE, so tiles never straddle rings; ``None``: one ring.
        tile_size: PEs per tile ``S``.
        group_size: tiles per group; ``None``: the one of 2, 4, ..., 32 with the least
            search work ``Q + J``.
        margins: increasing scaled distances from the PEs, one candidate level each;
            ``None``: ``(1, 3) / sqrt(sigma)`` (nearest PE weight ``1/e``, ``e^-9``).
        rtol: relative tolerance of :func:`action_fast`.
        prior_cut: PEs whose log-prior is more than this below the largest are masked:
            not tiled, only bounded (e.g. the other rings after ``select_ring``).

    Returns:
        The index.
    """
    c = np.asarray(params.centers)
    g = np.asarray(params.gains)
    lp = np.asarray(params.log_prior)
    sigma = float(params.sigma)
    n_pe = c.shape[0]
    z = c * np.asarray(params.scale)
    ring = np.zeros(n_pe, dtype=np.int64) if ring_id is None else np.asarray(ring_id)
    if margins is None:
        margins = (1.0 / math.sqrt(sigma), 3.0 / math.sqrt(sigma))
    live = lp >= lp.max() - prior_cut
    pes = np.flatnonzero(live)
    tile_runs = _runs(pes, ring[pes], tile_size)
    slots = _pad(tile_runs, tile_size)
    valid = np.arange(tile_size)[None, :] < np.array([len(r) for r in tile_runs])[:, None]
    n_tiles = len(tile_runs)
    center, radius = _balls(z, tile_runs)
    # sep[t, k]: distance from b_t to the nearest PE of tile k
    sep = np.concatenate(
        [
            np.linalg.norm(z[None, :, :] - b[:, None, :], axis=-1)[:, slots].min(axis=-1)
            for b in np.array_split(center, -(-n_tiles // 64))
        ]
    )
    order = np.argsort(sep, axis=1, kind="stable")
    ordered = np.take_along_axis(sep, order, axis=1)
    gap = math.log(10.0 * n_pe / rtol) / sigma
    reaches = [math.sqrt(gap + mg**2) + radius + mg for mg in margins]
    candidates, exclusion = _candidate_levels(ordered, order, reaches, n_tiles // 4)

    sizes = (group_size,) if group_size else (2, 4, 8, 16, 32)
    search = [_group_search(z, slots, valid, center, radius, ring, q, max(margins)) for q in sizes]
    gcenter, group_tiles = min(search, key=lambda gs: len(gs[0]) + gs[1].shape[1])

    masked = ~live
    f64 = jnp.float64
    return FastIndex(
        params=params,
        group_center=jnp.asarray(gcenter, dtype=f64),
        group_center_sq=jnp.asarray(np.sum(gcenter**2, axis=1), dtype=f64),
        group_tiles=jnp.asarray(group_tiles, dtype=jnp.int32),
        tile_center=jnp.asarray(center, dtype=f64),
        tile_center_sq=jnp.asarray(np.sum(center**2, axis=1), dtype=f64),
        candidates=tuple(jnp.asarray(k, dtype=jnp.int32) for k in candidates),
        exclusion=tuple(jnp.asarray(r, dtype=f64) for r in exclusion),
        tile_pe=jnp.asarray(slots, dtype=jnp.int32),
        tile_valid=jnp.asarray(valid),
        tile_z=jnp.asarray(z[slots], dtype=f64),
        tile_gains=jnp.asarray(g[slots], dtype=f64),
        tile_log_prior=jnp.asarray(np.where(valid, lp[slots], -np.inf), dtype=f64),
        gain_bias=jnp.asarray(np.abs(g[:, 0, :]).max(), dtype=f64),
        gain_slope=jnp.asarray(np.linalg.norm(g[:, 1:, :], axis=1).max(), dtype=f64),
        n_live=jnp.asarray(float(live.sum()), dtype=f64),
        live_log_prior=jnp.asarray(lp[live].max(), dtype=f64),
        n_masked=jnp.asarray(float(masked.sum()), dtype=f64),
        masked_log_prior=jnp.asarray(lp[masked].max() if masked.any() else -np.inf, dtype=f64),
        rtol=jnp.asarray(rtol, dtype=f64),
    )


def _nearest(center: Array, center_sq: Array, z: Array) -> Array:
    """Index of the row of ``center`` (P, n) nearest to ``z`` (n,), via one matvec."""
    return jnp.argmin(center_sq - 2.0 * (center @ z))


def _anchor(index: FastIndex, x: Array) -> tuple[Array, Array]:
    """Scaled state ``z`` (n,) and the (near-)nearest tile center ``t`` (): group, then tile."""
    z = x * index.params.scale
    near = index.group_tiles[_nearest(index.group_center, index.group_center_sq, z)]
    return z, near[_nearest(index.tile_center[near], index.tile_center_sq[near], z)]


def _level(index: FastIndex, z: Array, t: Array, level: int) -> tuple[Array, Array, Array]:
    """Mixture of one level's candidate PEs and whether the rest provably do not matter.

    Args:
        index: from :func:`build_fast_index`.
        z: (n,) scaled state.
        t: () anchor tile.
        level: candidate level.

    Returns:
        ``(u_c (m,), ok (), cand (K,))``: candidate mixture, bound met, candidate tiles.
    """
    p = index.params
    n, m = index.tile_z.shape[-1], index.tile_gains.shape[-1]
    cand = index.candidates[level][t]
    zc = index.tile_z[cand].reshape(-1, n)
    d = z - zc
    rel, top = _relative_log_weights(d, zc, index.tile_log_prior[cand].reshape(-1), p.sigma)
    u_c, lse = _mix(d, rel, index.tile_gains[cand].reshape(-1, n + 1, m))
    lse = lse + top
    # every neglected live PE is >= gap from z (triangle inequality through b_t)
    gap = jnp.linalg.norm(z - index.tile_center[t])
    gap = jnp.maximum(index.exclusion[level][t] - gap, 0.0)
    u_inf = jnp.max(jnp.abs(u_c))
    a, b, sigma = index.gain_bias, index.gain_slope, p.sigma
    live_err = (
        index.n_live
        * jnp.exp(index.live_log_prior - sigma * gap**2 - lse)
        * (a + u_inf + b * jnp.maximum(gap, 1.0 / jnp.sqrt(2.0 * sigma)))
    )
    masked_err = (
        index.n_masked
        * jnp.exp(index.masked_log_prior - lse)
        * (a + u_inf + b / jnp.sqrt(2.0 * math.e * sigma))
    )
    return u_c, live_err + masked_err <= index.rtol * u_inf, cand


def _retry(
    ok: Array, u: Array, arg: Any, attempt: Callable[[Any], tuple[Array, Array]]
) -> tuple[Array, Array]:
    """``(ok, u)``, or ``attempt(arg) -> (u, ok)`` if not ok: a while_loop of 0 or 1 trips.

    Under ``vmap`` the loop runs iff some state of the batch needs it (a ``lax.cond``
    would become a select and always run the attempt). ``arg`` carries everything the
    attempt computes from (through an optimization barrier), or XLA would hoist the
    loop-invariant work out of the loop and always pay for it.
    """

    def body(carry: tuple) -> tuple:
        arg_c = jax.lax.optimization_barrier(carry[3])
        u_new, ok_new = attempt(arg_c)
        return ok_new, u_new, jnp.array(True), arg_c

    ok, u, _, _ = jax.lax.while_loop(
        lambda carry: jnp.logical_not(carry[0] | carry[2]), body, (ok, u, jnp.array(False), arg)
    )
    return ok, u


def fast_level(index: FastIndex, x: Array) -> Array:
    """Which level :func:`action_fast` uses at ``x`` (a diagnostic; evaluates all levels).

    Args:
        index: from :func:`build_fast_index`.
        x: (n,) state.

    Returns:
        () int: the first level whose bound holds, ``len(index.candidates)`` for the dense
        fallback.
    """
    z, t = _anchor(index, x)
    oks = jnp.stack([_level(index, z, t, lv)[1] for lv in range(len(index.candidates))])
    return jnp.where(jnp.any(oks), jnp.argmax(oks), len(index.candidates))


def _subset_action(params: ManifoldParams, x: Array, pe: Array, valid: Array) -> Array:
    """Eq. 3 restricted to the PEs ``pe`` (P,) where ``valid`` (P,); -> (m,)."""
    d = (x - params.centers[pe]) * params.scale
    log_prior = jnp.where(valid, params.log_prior[pe], -jnp.inf)
    rel, _ = _relative_log_weights(d, params.centers[pe] * params.scale, log_prior, params.sigma)
    return _mix(d, rel, params.gains[pe])[0]


def _action_fast_impl(index: FastIndex, x: Array) -> Array:
    """:func:`action_fast` for one state or, vectorized, a batch (see its docstring)."""
    z, t = _anchor(index, x)
    u, ok, _ = _level(index, z, t, 0)
    for level in range(1, len(index.candidates)):
        ok, u = _retry(ok, u, (z, t), lambda zt, lv=level: _level(index, *zt, lv)[:2])
    _, u = _retry(ok, u, x, lambda xc: (action(index.params, xc), jnp.array(True)))
    return u


@custom_batching.custom_vmap
def _action_fast_primal(index: FastIndex, x: Array) -> Array:
    return _action_fast_impl(index, x)


@_action_fast_primal.def_vmap
def _action_fast_vmap(axis_size: int, in_batched: tuple, index: FastIndex, x: Array) -> tuple:
    """Batching rule: one state at a time on CPU, vectorized elsewhere."""
    if jax.default_backend() != "cpu":
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, in_batched)
        return jax.vmap(_action_fast_impl, in_axes=axes)(index, x), True
    leaves, tree = jax.tree_util.tree_flatten((index, x))
    flags = jax.tree_util.tree_leaves(in_batched)

    def one(batched: list[Array]) -> Array:
        picked = iter(batched)
        args = [next(picked) if f else leaf for leaf, f in zip(leaves, flags, strict=True)]
        return _action_fast_primal(*jax.tree_util.tree_unflatten(tree, args))

    return jax.lax.map(one, [leaf for leaf, f in zip(leaves, flags, strict=True) if f]), True


@jax.custom_jvp
def action_fast(index: FastIndex, x: Array) -> Array:
    """Eq. 3 from the PEs near ``x`` only, within ``index.rtol`` of :func:`action`.

    Algorithm (cost set by the PE density near the manifold, nearly independent of N):

    1. Find the tile center ``b_t`` nearest to ``z = M x``: nearest group center, then
       the nearest of that group's ``J`` tiles (two small matvecs, no exponentials).
    2. Evaluate eqs. 1-3 exactly on the ``K_0`` candidate tiles of ``t``: mixture ``u_c``,
       weight sum ``S_c``.
    3. Bound the rest. Every neglected live PE is at scaled distance
       ``d_i >= L = max(R_t - |z - b_t|, 0)`` (triangle inequality) and
       ``|mu_i| <= a + b d_i``, so with ``P`` the largest log-prior
       ``sum_rest w_i (|mu_i| + |u_c|) <= N_live e^(P - sigma L^2)
       (a + |u_c| + b max(L, 1/sqrt(2 sigma)))`` (masked PEs: ``L = 0`` and their own
       prior), and ``|u - u_c|_inf`` is at most that over ``S_c``.
    4. If the bound is ``<= rtol |u_c|_inf``, return ``u_c``; otherwise retry with the
       next level's (larger) candidate set, and after the last level use the dense
       :func:`action`. :func:`build_fast_index` sizes the levels so that states within
       ``margins[l]`` of the PEs pass at level ``l``; states far from every PE take the
       dense sum.

    Under ``vmap`` (a ``custom_vmap`` rule): on CPU the batch is evaluated one state at a
    time (``lax.map``), so every state does only its own level's work and per-state cost
    is that of the unbatched call -- a vmapped gather of per-state candidates is several
    times slower on CPU than this loop. On other backends the batch is vectorized, and
    each retry is a ``lax.while_loop`` of zero or one trips that runs only when some
    state of the batch needs it (a ``lax.cond`` would become a select and always pay).

    Guarantee: ``|action_fast(x) - action(x)|_inf <= rtol |action(x)|_inf`` (default
    ``rtol = 1e-10``) plus round-off, for every ``x``, if ``index`` was built from
    ``index.params``.

    Derivatives (forward and reverse, with respect to ``x`` and ``index.params``; the
    tiles are constants) are those of the candidate sum of the level used (dense where
    none passes), chosen by nested ``lax.cond``; under ``vmap`` of a derivative every
    branch is evaluated.

    Args:
        index: from :func:`build_fast_index`.
        x: (n,) state.

    Returns:
        (m,) action.
    """
    return _action_fast_primal(index, x)


@action_fast.defjvp
def _action_fast_jvp(primals: tuple, tangents: tuple) -> tuple[Array, Array]:
    index, x = primals
    index_dot, x_dot = tangents
    args, dots = (index.params, x), (index_dot.params, x_dot)
    z, t = _anchor(index, x)

    def from_level(level: int) -> tuple[Array, Array]:
        if level == len(index.candidates):
            return jax.jvp(action, args, dots)
        _, ok, cand = _level(index, z, t, level)
        pe = index.tile_pe[cand].reshape(-1)
        valid = index.tile_valid[cand].reshape(-1)

        def near() -> tuple[Array, Array]:
            return jax.jvp(lambda p, y: _subset_action(p, y, pe, valid), args, dots)

        return jax.lax.cond(ok, near, lambda: from_level(level + 1))

    return from_level(0)

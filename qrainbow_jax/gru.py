"""The GRU recurrence of the recurrent agents, with a written-out gradient.

``gru_recurrence(w_h, b_i, b_hn, xi, resets) -> hs`` runs flax ``GRUCell``'s recurrence over
time from a zero state for many rows at once; the input-side projections come in
precomputed, so only ``h · W_h`` and the gates are inside the loop. Its VJP is
hand-written: the reverse scan carries only dL/dh, and everything that is not recurrent runs
on all steps at once outside the loop (``tests/test_smax.py`` checks it against autodiff).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _split3(a: jax.Array):
    h = a.shape[-1] // 3
    return a[..., :h], a[..., h : 2 * h], a[..., 2 * h :]


def _gru_loop(w_h, b_i, b_hn, xi, resets, keep_hh: bool):
    """The recurrence of flax ``GRUCell`` from h = 0. -> hs f32[T, M, H] (and h·W_h if keep_hh).

    ``optimization_barrier`` on the per-step slices: XLA:CPU otherwise fuses the scan's
    dynamic slice of ``xi`` (and the stacking of the outputs) into the gate arithmetic and
    emits slow code for it (measured on [101, 256, 192]: 41 ms per forward unroll, 17 with
    the barriers). The input bias ``b_i`` is added here, fused into the gates, instead of in
    a separate pass over the whole [T, M, 3H] array.
    """
    hdim = w_h.shape[0]

    def step(h, inp):
        x, r = jax.lax.optimization_barrier(inp)
        h = jnp.where(r[:, None], 0.0, h)
        hh = h @ w_h
        xr, xz, xn = _split3(x + b_i)
        hr, hz, hn = _split3(hh)
        rg = jax.nn.sigmoid(xr + hr)
        zg = jax.nn.sigmoid(xz + hz)
        ng = jnp.tanh(xn + rg * (hn + b_hn))
        h = (1.0 - zg) * ng + zg * h
        return h, jax.lax.optimization_barrier((h, hh) if keep_hh else h)

    h0 = jnp.zeros((xi.shape[1], hdim), xi.dtype)
    return jax.lax.scan(step, h0, (xi, resets))[1]


@jax.custom_vjp
def gru_recurrence(w_h, b_i, b_hn, xi, resets):
    """GRU over time from a zero state, resetting h to 0 where ``resets`` before step t.

    w_h f32[H, 3H] = [W_hr | W_hz | W_hn], b_i f32[3H] = [b_ir | b_iz | b_in], b_hn f32[H],
    xi f32[T, M, 3H] (the input-side projections x·W_i, bias not added), resets bool[T, M]
    -> hs f32[T, M, H]. With x = xi + b_i, gates as flax
    ``GRUCell``: r = σ(x_r + h·W_hr), z = σ(x_z + h·W_hz), n = tanh(x_n + r ⊙ (h·W_hn + b_hn)),
    h' = (1 − z) ⊙ n + z ⊙ h. The VJP is written out (``_gru_bwd``): its reverse scan carries
    only dL/dh, and everything that is not recurrent (gate derivatives, dW_h, db_hn, dxi) runs
    on all T steps at once outside the loop, where autodiff's transposed scan put it inside.
    """
    return _gru_loop(w_h, b_i, b_hn, xi, resets, keep_hh=False)


def _gru_fwd(w_h, b_i, b_hn, xi, resets):
    hs, hh = _gru_loop(w_h, b_i, b_hn, xi, resets, keep_hh=True)
    return hs, (w_h, b_i, b_hn, xi, resets, hs, hh)


def _gru_bwd(res, d_hs):
    w_h, b_i, b_hn, xi, resets, hs, hh = res
    hdim = w_h.shape[0]
    h_prev = jnp.concatenate([jnp.zeros_like(hs[:1]), hs[:-1]], axis=0)
    h_prev = jnp.where(resets[..., None], 0.0, h_prev)  # the h each step consumed
    xr, xz, xn = _split3(xi + b_i)
    hr, hz, hn = _split3(hh)
    rg = jax.nn.sigmoid(xr + hr)
    zg = jax.nn.sigmoid(xz + hz)
    hn_b = hn + b_hn
    ng = jnp.tanh(xn + rg * hn_b)
    d_an = (1.0 - zg) * (1.0 - ng * ng)  # ∂h'/∂(n's pre-activation)
    # ∂h'/∂(h·W_h) per gate: dh ⊙ coef gives dL/d(h·W_h) for the r, z and n thirds
    coef = jnp.concatenate(
        [d_an * hn_b * rg * (1.0 - rg), (h_prev - ng) * zg * (1.0 - zg), d_an * rg], axis=-1
    )
    w_t = w_h.T

    def step(d_next, inp):
        g_t, c_t, z_t, r_t = jax.lax.optimization_barrier(inp)
        dh = d_next + g_t  # total dL/dh_t
        d_hh = jnp.concatenate([dh, dh, dh], axis=-1) * c_t
        d_prev = dh * z_t + d_hh @ w_t
        return jnp.where(r_t[:, None], 0.0, d_prev), jax.lax.optimization_barrier(dh)

    _, dh = jax.lax.scan(step, jnp.zeros_like(hs[0]), (d_hs, coef, zg, resets), reverse=True)
    d_hh = jnp.concatenate([dh, dh, dh], axis=-1) * coef
    d_xi = jnp.concatenate([d_hh[..., : 2 * hdim], dh * d_an], axis=-1)
    rows = lambda a: a.reshape(-1, a.shape[-1])  # noqa: E731
    d_w = jax.lax.dot_general(rows(h_prev), rows(d_hh), (((0,), (0,)), ((), ())))
    d_bn = jnp.sum(rows(d_hh[..., 2 * hdim :]), axis=0)
    return d_w, jnp.sum(rows(d_xi), axis=0), d_bn, d_xi, None


gru_recurrence.defvjp(_gru_fwd, _gru_bwd)

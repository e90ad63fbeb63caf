"""Exact likelihood and EM for the two-layer model fitted to a group's logged mask.

Within a group, ``x_i = z_i * y``: at a step where some sensor is up, ``y = 1`` and every ``z_i`` is
known. Only blackouts (every sensor down) hide the state, where it is either ``y = 0`` with the ``z_i``
anything, or ``y = 1`` with every ``z_i = 0``. Call a blackout step with ``y = 1`` a *pin*: there all the
``z_i`` are 0. Between two consecutive pins (or a known boundary) the group chain goes 1 -> 0 ... 0 -> 1
(or 1 -> 1 for adjacent pins) and each sensor evolves freely from its known start to its known end, the
sensors independently. So a blackout's likelihood is a sum over its pin sets of products of segment
factors, and a forward-backward over the pin positions computes it *exactly*, in ``O(L^2 n)`` for a run
of ``L`` steps and ``n`` sensors, where the product chain has ``2^(n+1)`` states. The segment factors are
closed forms of two-state chains (``P^k = Pi + (1 - g)^k (I - Pi)``), and so are the expected transition
counts of a sensor over a segment (a two-state bridge), which EM's M-step needs. Episodes start in the
stationary law (the simulator's default), whose probability is part of the likelihood; the M-step
maximises it with the transitions, numerically, per chain.

Counts are ``(n11, n10, n01, n00, m1, m0)``: transitions up->up, up->down, down->up, down->down, and
episode starts up and down (1 = up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sensorppo.failure.fit.data import END, KNOWN, START, GroupStats

EPS = 1e-6
"""Probabilities are fitted inside [EPS, 1 - EPS] (the likelihood's logs stay finite)."""
TINY = 1e-300


@dataclass
class Chains:
    """Rates of two-state chains: ``fail[c]``, ``recover[c]``."""

    fail: np.ndarray
    recover: np.ndarray

    @property
    def pi(self) -> np.ndarray:
        return self.recover / (self.fail + self.recover)

    def log_terms(self) -> np.ndarray:
        """[c, 6] log-probabilities matching the counts' order."""
        f, r, p = self.fail, self.recover, self.pi
        return np.log(np.stack([1 - f, f, r, 1 - r, p, 1 - p], -1))


def logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    """log(sum(exp(x))) along ``axis``, -inf for an all -inf slice (lighter than scipy's for small arrays)."""
    m = np.max(x, axis=axis, keepdims=True)
    if np.isfinite(m).all():  # the common case, without the error-state context (it is called per step)
        return np.squeeze(np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m, axis=axis)
    safe = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - safe), axis=axis, keepdims=True)) + safe
    return np.squeeze(out, axis=axis)


# --------------------------------------------------------------------------- two-state closed forms


def _parts(ch: Chains) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stationary law pi[c, 2] (down, up), one-step P[c, 2, 2], D = I - Pi [c, 2, 2], lam = 1 - gap [c]."""
    up = ch.pi
    pi = np.stack([1 - up, up], -1)
    f, r = ch.fail, ch.recover
    P = np.stack([np.stack([1 - r, r], -1), np.stack([f, 1 - f], -1)], -2)
    D = np.eye(2)[None] - pi[:, None, :]
    return pi, P, D, 1.0 - f - r


def power(ch: Chains, k: np.ndarray) -> np.ndarray:
    """``P^k`` for every chain and step count: [c, len(k), 2, 2]."""
    pi, _, D, lam = _parts(ch)
    lk = lam[:, None] ** np.asarray(k)[None, :]
    return pi[:, None, None, :] + lk[:, :, None, None] * D[:, None]


_UV = ((1, 1), (1, 0), (0, 1), (0, 0))


def _g1(lam: np.ndarray, k: np.ndarray) -> np.ndarray:
    return (1.0 - lam ** k) / (1.0 - lam)


def bridge_counts(ch: Chains, k: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Expected transitions [m, c, 6] of chain c over k[m] steps from state a[m, c] to b[m, c] (k >= 1)."""
    pi, P, D, lam = _parts(ch)
    k = np.asarray(k, dtype=np.float64)[:, None]
    a, b = a.astype(np.int64), b.astype(np.int64)
    cs = np.arange(len(lam))[None, :]
    g1, g2 = _g1(lam[None], k), k * lam[None] ** (k - 1)
    pk = pi[cs, b] + lam[None] ** k * D[cs, a, b]
    out = np.zeros((*a.shape, 6))
    for n, (u, v) in enumerate(_UV):
        num = (k * pi[cs, u] * pi[cs, b] + (pi[cs, u] * D[cs, v, b] + D[cs, a, u] * pi[cs, b]) * g1
               + D[cs, a, u] * D[cs, v, b] * g2)
        out[..., n] = P[cs, u, v] * num / np.maximum(pk, TINY)
    return np.maximum(out, 0.0)


def free_counts(ch: Chains, k: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Expected transitions [m, c, 6] over k[m] >= 0 unconstrained steps from state a[m, c]."""
    pi, P, D, lam = _parts(ch)
    k = np.asarray(k, dtype=np.float64)[:, None]
    a = a.astype(np.int64)
    cs = np.arange(len(lam))[None, :]
    out = np.zeros((*a.shape, 6))
    for n, (u, v) in enumerate(_UV):
        out[..., n] = P[cs, u, v] * (k * pi[cs, u] + D[cs, a, u] * _g1(lam[None], k))
    return np.maximum(out, 0.0)


def start_counts(ch: Chains, m: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Expected start state and transitions [M, c, 6] of a chain started in its stationary law and found
    in state b[M, c] after m[M] >= 0 steps."""
    pi, P, D, lam = _parts(ch)
    m = np.asarray(m, dtype=np.float64)[:, None]
    b = b.astype(np.int64)
    cs = np.arange(len(lam))[None, :]
    pb = np.maximum(pi[cs, b], TINY)
    out = np.zeros((*b.shape, 6))
    for n, (u, v) in enumerate(_UV):
        out[..., n] = P[cs, u, v] * pi[cs, u] * (m * pi[cs, b] + D[cs, v, b] * _g1(lam[None], m)) / pb
    for n, u in ((4, 1), (5, 0)):
        out[..., n] = pi[cs, u] * (pi[cs, b] + lam[None] ** m * D[cs, u, b]) / pb
    return np.maximum(out, 0.0)


def stationary_counts(ch: Chains, length: np.ndarray) -> np.ndarray:
    """Expected start state and transitions [M, c, 6] of a stationary chain left free for length[M] steps."""
    pi, P, _, _ = _parts(ch)
    steps = np.asarray(length, dtype=np.float64)[:, None] - 1
    out = np.zeros((len(steps), len(pi), 6))
    for n, (u, v) in enumerate(_UV):
        out[..., n] = steps * (pi[:, u] * P[:, u, v])[None, :]
    out[..., 4], out[..., 5] = pi[None, :, 1], pi[None, :, 0]
    return out


# --------------------------------------------------------------------------- the group chain's segments


def _y_between(k: np.ndarray) -> np.ndarray:
    """Group-chain counts [m, 6] from one pin (y = 1) to the next, k steps later, y = 0 in between."""
    k = np.asarray(k)
    out = np.zeros((len(k), 6))
    out[:, 0] = k == 1
    out[:, 1] = out[:, 2] = k >= 2
    out[:, 3] = np.maximum(k - 2, 0)
    return out


def _y_start(j: np.ndarray) -> np.ndarray:
    """Counts of a stationary start whose first pin is the j-th step (1 = the first)."""
    j = np.asarray(j)
    out = np.zeros((len(j), 6))
    out[:, 4], out[:, 5] = j == 1, j >= 2
    out[:, 2] = j >= 2
    out[:, 3] = np.maximum(j - 2, 0)
    return out


def _y_tail(r: np.ndarray) -> np.ndarray:
    """Counts of the r steps after the last pin, all y = 0 (r = 0: none)."""
    r = np.asarray(r)
    out = np.zeros((len(r), 6))
    out[:, 1] = r >= 1
    out[:, 3] = np.maximum(r - 1, 0)
    return out


def _y_none(length: np.ndarray) -> np.ndarray:
    """Counts of an episode's run from the start to its end with y = 0 throughout."""
    length = np.asarray(length)
    out = np.zeros((len(length), 6))
    out[:, 5] = 1
    out[:, 3] = length - 1
    return out


# --------------------------------------------------------------------------- E-step of one group


@dataclass
class EStep:
    """A group's log-likelihood and expected counts: the group chain's [6] and each sensor's [n, 6]."""

    loglik: float
    y: np.ndarray
    z: np.ndarray


def _bins(lengths: np.ndarray) -> list[np.ndarray]:
    """Run indices by length in powers of two, so padding costs at most a factor 2 per bin."""
    key = np.floor(np.log2(np.maximum(lengths, 1))).astype(np.int64)
    return [np.flatnonzero(key == v) for v in np.unique(key)]


def horizon(z: Chains, tol: float = 1e-13) -> int:
    """The gap beyond which every sensor's ``P^k[down, down]`` equals its stationary ``pi_down`` (and a
    bridge's counts are affine in ``k``) to ``tol`` relative: ``(k + 1) |1 - g|^k max(1, pi_up / pi_down) < tol``."""
    lam = np.abs(1.0 - z.fail - z.recover)
    ratio = np.maximum(1.0, z.pi / np.maximum(1.0 - z.pi, TINY))
    with np.errstate(divide="ignore"):
        log_lam = np.log(lam)
    if not (log_lam < -1e-12).all():
        return 2**62  # a chain that hardly mixes: no truncation
    k0 = np.ceil((np.log(tol) - np.log(ratio)) / log_lam)
    k = np.ceil((np.log(tol) - np.log(ratio) - np.log(2.0 * k0 + 2.0)) / log_lam)  # room for the (k + 1) factor
    return int(max(2.0, float(k.max()) + 1.0))


def group_estep(st: GroupStats, w: np.ndarray, z: Chains, y: Chains, max_gap: int | None = None) -> EStep:
    """The exact E-step of one group (see the module docstring); ``w[e]`` weighs episode e (bootstrap).
    ``max_gap`` overrides :func:`horizon` (pin gaps summed one by one up to it; a test sets it past every run)."""
    ly, lz = y.log_terms()[0], z.log_terms()
    ll = float(w @ (st.y_known @ ly) + np.einsum("e,eic,ic->", w, st.z_known, lz))
    ycount = w @ st.y_known
    zcount = np.einsum("e,eic->ic", w, st.z_known)
    runs = st.runs
    if len(runs.length):
        acc = _Acc(int(runs.length.max()) + 2, runs.a.shape[1], horizon(z) if max_gap is None else max_gap)
        for idx in _bins(runs.length):
            ll += _run_bin(runs, idx, w[runs.episode[idx]], z, y, acc)
        yc, zc = acc.counts(z)
        ycount, zcount = ycount + yc, zcount + zc
    return EStep(ll, ycount, zcount)


def _onehot(bits: np.ndarray) -> np.ndarray:
    return np.stack([~bits, bits], -1).astype(np.float64)


class _Acc:
    """Posterior weight of every segment kind by its length and each sensor's boundary state; the
    expected counts are closed forms of these, computed once per E-step."""

    def __init__(self, size: int, n: int, horizon: int) -> None:
        self.horizon = max(int(horizon), 2)  # pin -> pin gaps above it: affine factors, summed as two numbers
        self.far_mass = 0.0  # posterior weight of pin -> pin gaps above the horizon
        self.far_gap = 0.0  # the same, times the gap
        self.pair = np.zeros(size)  # pin -> pin, by gap up to the horizon
        self.first_known = np.zeros((size, n, 2))  # known left -> first pin, by gap, sensor, left state
        self.first_start = np.zeros(size)  # episode start -> first pin at run step j
        self.last_known = np.zeros((size, n, 2))  # last pin -> known right, by gap, sensor, right state
        self.last_end = np.zeros(size)  # last pin -> episode end, by steps after it
        self.none_kk = np.zeros((size, n, 2, 2))  # no pin, known -> known, by gap L + 1
        self.none_ke = np.zeros((size, n, 2))  # no pin, known -> end, by L
        self.none_sk = np.zeros((size, n, 2))  # no pin, start -> known, by L
        self.none_se = np.zeros(size)  # no pin, start -> end, by L

    def counts(self, z: Chains) -> tuple[np.ndarray, np.ndarray]:
        size, n = self.first_known.shape[:2]
        k = np.arange(size)
        ones, zeros = np.ones((size, n), dtype=bool), np.zeros((size, n), dtype=bool)
        bits = (zeros, ones)
        kk = np.maximum(k, 1)  # gap 0 carries no weight; keeps the closed forms finite
        y = (self.pair + self.first_known[:, 0].sum(-1) + self.last_known[:, 0].sum(-1)) @ _y_between(k)
        y += self.first_start @ _y_start(k) + self.last_end @ _y_tail(k)
        y += self.none_kk[:, 0].sum((-1, -2)) @ _y_between(k) + self.none_ke[:, 0].sum(-1) @ _y_tail(k)
        y += self.none_sk[:, 0].sum(-1) @ _y_start(k + 1) + self.none_se @ _y_none(kk)
        h = min(self.horizon + 1, size)  # pin -> pin gaps by gap: only up to the horizon
        zc = np.einsum("k,kic->ic", self.pair[:h], bridge_counts(z, kk[:h], zeros[:h], zeros[:h]))
        if self.far_mass > 0:  # counts affine in the gap beyond the horizon: f(g) = f(h) + (g - h) (f(h + 1) - f(h))
            h = self.horizon + 1
            far = np.array([h, h + 1])
            yk = _y_between(far)
            zk = bridge_counts(z, far, np.zeros((2, n), dtype=bool), np.zeros((2, n), dtype=bool))
            spread = self.far_gap - h * self.far_mass
            y = y + self.far_mass * yk[0] + spread * (yk[1] - yk[0])
            zc = zc + self.far_mass * zk[0] + spread * (zk[1] - zk[0])
        zc += np.einsum("k,kic->ic", self.first_start, start_counts(z, np.maximum(k - 1, 0), zeros))
        zc += np.einsum("k,kic->ic", self.last_end, free_counts(z, k, zeros))
        zc += np.einsum("k,kic->ic", self.none_se, stationary_counts(z, kk))
        for s in (0, 1):
            zc += np.einsum("ki,kic->ic", self.first_known[:, :, s], bridge_counts(z, kk, bits[s], zeros))
            zc += np.einsum("ki,kic->ic", self.last_known[:, :, s], bridge_counts(z, kk, zeros, bits[s]))
            zc += np.einsum("ki,kic->ic", self.none_ke[:, :, s], free_counts(z, k, bits[s]))
            zc += np.einsum("ki,kic->ic", self.none_sk[:, :, s], start_counts(z, k, bits[s]))
            for t in (0, 1):
                zc += np.einsum("ki,kic->ic", self.none_kk[:, :, s, t], bridge_counts(z, kk, bits[s], bits[t]))
        return y, zc


def _run_bin(runs, idx: np.ndarray, w: np.ndarray, z: Chains, y: Chains, acc: _Acc) -> float:
    """Forward-backward over the pin positions of the runs ``idx`` (padded to the longest); adds their
    posterior segment weights to ``acc`` and returns their weighted log-likelihood."""
    L, left, right = runs.length[idx], runs.left[idx], runs.right[idx]
    a, b = runs.a[idx], runs.b[idx]
    R, n, Lb = len(idx), a.shape[1], int(L.max())
    j = np.arange(1, Lb + 1)
    valid = j[None, :] <= L[:, None]
    gf, gr, py = float(y.fail[0]), float(y.recover[0]), float(y.pi[0])
    ks = np.arange(Lb + 2)
    logP = np.log(np.maximum(power(z, ks), TINY))  # [n, Lb+2, 2, 2]
    with np.errstate(divide="ignore"):
        logY = np.where(ks == 1, np.log(1 - gf), np.log(gf) + (ks - 2) * np.log(1 - gr) + np.log(gr))
        logY[0] = -np.inf
        logYs = np.where(ks == 1, np.log(py), np.log(1 - py) + (ks - 2) * np.log(1 - gr) + np.log(gr))
        logT = np.where(ks == 0, 0.0, np.log(gf) + (ks - 1) * np.log(1 - gr))
    log_down = np.log(1 - z.pi)
    log_stat = np.stack([log_down, np.log(z.pi)], -1)  # [n, 2]
    kern = logY[j] + logP[:, j, 0, 0].sum(0)  # [Lb]: pin -> pin, all z = 0
    # Left[r, j]: the run's first pin at j.
    z_left = logP[:, j, 0, 0].sum(0)[None] + a @ (logP[:, j, 1, 0] - logP[:, j, 0, 0])
    lft = np.where(left[:, None] == KNOWN, logY[j][None] + z_left, logYs[j][None] + log_down.sum())
    # Right[r, j]: the run's last pin at j; gap g = L + 1 - j to the known right boundary.
    g = np.clip(L[:, None] + 1 - j[None, :], 0, Lb + 1)
    z_right = logP[:, :, 0, 0].sum(0)[g] + np.einsum("ri,irg->rg", b.astype(np.float64),
                                                     (logP[:, :, 0, 1] - logP[:, :, 0, 0])[:, g])
    rgt = np.where(right[:, None] == KNOWN, logY[g] + z_right, logT[np.clip(g - 1, 0, Lb)])
    lft, rgt = np.where(valid, lft, -np.inf), np.where(valid, rgt, -np.inf)
    # Direct[r]: no pin inside the run.
    sel = np.arange(n)
    ai, bi = a.astype(np.int64), b.astype(np.int64)
    z_lr = logP[sel[None, :], (L + 1)[:, None], ai, bi].sum(1)
    z_sr = log_stat[sel[None, :], bi].sum(1)
    kinds = [(left == KNOWN) & (right == KNOWN), (left == KNOWN) & (right == END),
             (left == START) & (right == KNOWN), (left == START) & (right == END)]
    direct = np.select(kinds[:3], [logY[L + 1] + z_lr, logT[L], logYs[L + 1] + z_sr],
                       np.log(1 - py) + (L - 1) * np.log(1 - gr))
    K = min(acc.horizon, Lb - 1)
    # Beyond K steps a pin -> pin factor is affine in the gap (A + c * gap, to 1e-13 relative): those gaps
    # are summed by running log-sums, so each step costs O(K), not O(Lb) (module docstring).
    c = float(np.log(1 - gr))
    A = float(np.log(gf) + np.log(gr) - 2 * c + log_down.sum())
    krev = kern[:K][::-1]  # gaps K..1
    fwd, bwd = np.full((R, Lb), -np.inf), np.full((R, Lb), -np.inf)
    far0, far1 = np.full((R, Lb), -np.inf), np.full((R, Lb), -np.inf)  # far pins: their mass, gap-weighted
    m0, m1, nb = np.full(R, -np.inf), np.full(R, -np.inf), np.full(R, -np.inf)
    for jj in range(Lb):
        lo = max(0, jj - K)
        near = logsumexp(fwd[:, lo:jj] + krev[K - (jj - lo):][None], axis=1) if jj else np.full(R, -np.inf)
        if jj > K:
            q = jj - K - 1
            m0 = np.logaddexp(m0, fwd[:, q] - c * q)
            m1 = np.logaddexp(m1, fwd[:, q] - c * q + np.log(q + 1.0))
            far0[:, jj] = A + c * jj + m0
            with np.errstate(invalid="ignore"):
                far1[:, jj] = far0[:, jj] + np.log(np.fmax(jj + 1 - np.exp(m1 - m0), 1.0))
        fwd[:, jj] = np.logaddexp(lft[:, jj], np.logaddexp(near, far0[:, jj]))
    for jj in range(Lb - 1, -1, -1):
        m = min(K, Lb - 1 - jj)
        near = logsumexp(kern[:m][None] + bwd[:, jj + 1:jj + 1 + m], axis=1) if m else np.full(R, -np.inf)
        if jj + K + 1 <= Lb - 1:
            nb = np.logaddexp(nb, bwd[:, jj + K + 1] + c * (jj + K + 1))
        bwd[:, jj] = np.logaddexp(rgt[:, jj], np.logaddexp(near, A - c * jj + nb))
    total = np.logaddexp(direct, logsumexp(fwd + rgt, axis=1))
    # Posteriors (weighted by the episodes' weights): first pin, last pin, no pin, consecutive pins.
    p_first = np.exp(lft + bwd - total[:, None]) * w[:, None]
    p_last = np.exp(fwd + rgt - total[:, None]) * w[:, None]
    p_none = np.exp(direct - total) * w
    # Consecutive pins by their gap, one gap at a time: O(R Lb) memory (a [Lb, Lb] table of pairs is
    # gigabytes for a blackout of tens of thousands of steps), the same O(R Lb^2) time as the recursion.
    for gp in range(1, K + 1):
        v = fwd[:, :Lb - gp] + bwd[:, gp:] + (kern[gp - 1] - total)[:, None]
        acc.pair[gp] += float(w @ np.exp(v).sum(1))
    acc.far_mass += float(w @ np.exp(far0 + bwd - total[:, None]).sum(1))
    acc.far_gap += float(w @ np.exp(far1 + bwd - total[:, None]).sum(1))
    kn, st = left == KNOWN, left == START
    acc.first_known[1:Lb + 1] += np.einsum("rj,ris->jis", p_first[kn], _onehot(a[kn]))
    acc.first_start[1:Lb + 1] += p_first[st].sum(0)
    # The last pin by its distance g to the right boundary (g = L + 1 - j), 1..L.
    gidx = L[:, None] + 1 - j[None, :]
    p_by_gap = np.where(valid, np.take_along_axis(p_last, np.clip(gidx - 1, 0, Lb - 1), axis=1), 0.0)
    kr, en = right == KNOWN, right == END
    acc.last_known[1:Lb + 1] += np.einsum("rg,ris->gis", p_by_gap[kr], _onehot(b[kr]))
    acc.last_end[:Lb] += p_by_gap[en].sum(0)  # steps after the last pin: g - 1
    oa, ob = _onehot(a), _onehot(b)
    np.add.at(acc.none_kk, L[kinds[0]] + 1, p_none[kinds[0], None, None, None]
              * oa[kinds[0], :, :, None] * ob[kinds[0], :, None, :])
    np.add.at(acc.none_ke, L[kinds[1]], p_none[kinds[1], None, None] * oa[kinds[1]])
    np.add.at(acc.none_sk, L[kinds[2]], p_none[kinds[2], None, None] * ob[kinds[2]])
    np.add.at(acc.none_se, L[kinds[3]], p_none[kinds[3]])
    return float(w @ total)


# --------------------------------------------------------------------------- M-step


def _root(a: np.ndarray, n_stay: np.ndarray, c: np.ndarray, old: np.ndarray) -> np.ndarray:
    """The root in [0, 1] of ``a (1 - p) - n_stay p = c p (1 - p)`` (the stationarity condition of one rate
    with the start terms' ``c = M / (p_fail + p_recover)`` held fixed); ``old`` where nothing is known."""
    t = a + n_stay + c
    den = t + np.sqrt(np.maximum(t * t - 4 * c * a, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, 2 * a / den, old)


def m_step(counts: np.ndarray, start: Chains | None = None, sweeps: int = 200) -> Chains:
    """The rates maximising ``sum counts * log_terms`` for each chain (rows of ``counts`` [c, 6]).

    Without the stationary start terms it is the transition frequency; with them, the stationarity
    conditions are two quadratics coupled through ``p_fail + p_recover``, solved by iterating on that sum
    (it converges fast: the start terms weigh one count per episode against the transitions)."""
    c = np.maximum(np.asarray(counts, dtype=np.float64), 0.0)
    n11, n10, n01, n00, m1, m0 = c.T
    f = np.full(len(c), 0.5) if start is None else start.fail.astype(np.float64).copy()
    r = np.full(len(c), 0.5) if start is None else start.recover.astype(np.float64).copy()
    total = m1 + m0
    for _ in range(sweeps):
        scale = total / np.maximum(f + r, EPS)
        f_new = np.clip(_root(n10 + m0, n11, scale, f), EPS, 1 - EPS)
        r_new = np.clip(_root(n01 + m1, n00, scale, r), EPS, 1 - EPS)
        done = np.allclose(f_new, f, rtol=1e-12, atol=1e-14) and np.allclose(r_new, r, rtol=1e-12, atol=1e-14)
        f, r = f_new, r_new
        if done:
            break
    return Chains(f, r)


__all__ = ["EPS", "Chains", "EStep", "bridge_counts", "free_counts", "group_estep", "horizon", "m_step", "power",
           "start_counts", "stationary_counts"]

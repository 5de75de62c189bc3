"""Where the compiled running step's time goes at 30 coils: each kernel
:func:`magfilter.estimators.ukf.causal_block` runs a sample (the source
model's voltages and Jacobian, the Cholesky factor, the whitened ``H L``,
the normal equations, the posterior ``B^T B``, the predict, the divergence
watch, the whitening) timed alone in a compiled loop over one running state
of the stream benchmark's shot (sand_target, ``ten``, 1 % noise, seed 1,
100 kHz), wall us a call, best and median of five loops of 1,536
then the
whole step (``causal_block`` over the running samples in blocks of 64),
CPU us a sample.  The kernels alone do not add up to the step: the rest is
the step's own loops (the gate's, the copies) and numba's reference counts
(benchmarks/results/ukf_speed.md, session 19).

Usage: python benchmarks/step_parts.py
"""

import os
import time

import numpy as np
from numba import njit
from stream import block_runs, shot_at

from magfilter import physics
from magfilter.estimators import causal_kernel as ck
from magfilter.estimators import filter_kernels as fk
from magfilter.estimators import kalman, ukf

shot = shot_at(1e5)
tr, run = block_runs(shot)
run(ukf.causal_block)
F, I = tr._F, tr._I
print(f"channels {I[0]}, watch window {I[1] - 1}")
st = ck.views(F, I)
nc = int(I[0])
ws = kalman._work(nc)
N = 1536
x = st.x.copy()
p = st.p.copy()
scale = st.scale.copy()
params = st.params.copy()

@njit(cache=False, fastmath=False, error_model="numpy")
def t_meas(N, x, scale, params, si, h, jac):
    for k in range(N):
        for j in range(12):
            si[j] = x[j] * scale[j]
        physics.dipole_measurement(si, params, h, jac)
        for c in range(h.shape[0]):
            for j in range(12):
                jac[c, j] *= scale[j]

@njit(cache=False, fastmath=False, error_model="numpy")
def t_chol(N, p, lo):
    for k in range(N):
        fk.chol_repair(p, lo)

@njit(cache=False, fastmath=False, error_model="numpy")
def t_whl(N, jac, lo, use, rw, m, at, jt):
    for k in range(N):
        kalman.whitened_hl(jac, lo, use, rw, m, at, jt)

@njit(cache=False, fastmath=False, error_model="numpy")
def t_ne(N, at, r, m, mm, b):
    for k in range(N):
        kalman.normal_equations(at, r, m, mm, b)

@njit(cache=False, fastmath=False, error_model="numpy")
def t_post(N, um, lo, mm, po):
    n = 12
    for kk in range(N):
        for i in range(n):
            for col in range(n):
                mm[i, col] = lo[col, i]
        fk.forward_rows(um, mm, np.int64(n))
        for i in range(n):
            for j in range(n):
                po[i, j] = 0.0
        for k in range(n):
            for i in range(n):
                bki = mm[k, i]
                for j in range(i + 1):
                    po[i, j] += bki * mm[k, j]
        for i in range(n):
            for j in range(i):
                po[j, i] = po[i, j]

@njit(cache=False, fastmath=False, error_model="numpy")
def t_pred(N, dt, qa, qd, scale, x, p, xo, po, tmp):
    for k in range(N):
        ck.cv_predict(dt, qa, qd, scale, x, p, xo, po, tmp)

@njit(cache=False, fastmath=False, error_model="numpy")
def t_watch(N, ring_nis, ring_dof, ring_ok, count, bound):
    for k in range(N):
        ck.watch_push(5.0, 30.0, ring_nis, ring_dof, ring_ok, count, True, bound)

@njit(cache=False, fastmath=False, error_model="numpy")
def t_whiten(N, v, offset, noise, whole, hi, lo, last, clipped, z, mask):
    for k in range(N):
        ck.whiten_one(v, offset, noise, whole, hi, lo, last, clipped, z, mask)


si, h, jac = np.empty(12), np.empty(nc), np.empty((nc, 12))
lo = np.empty((12, 12))
fk.cholesky(p, lo)
use = np.arange(nc)
rw = np.ones(nc)
at = np.empty((12, nc))
jt = np.empty((12, nc))
mm = np.empty((12, 12))
b = np.empty(12)
r = np.random.default_rng(0).random(nc)
um = np.empty((12, 12))
t_meas(1, x, scale, params, si, h, jac)
kalman.normal_equations(at, r, nc, mm, b)
po = np.empty((12, 12))
xo = np.empty(12)
tmp = np.empty((12, 12))
# one running sample: its whitening and predict
k = 700
v = np.ascontiguousarray(shot.voltage[-N + k])
z = np.empty(nc)
mask = np.zeros(nc, np.bool_)
hi, lw, last, clipped = st.hi.copy(), st.lo.copy(), st.last.copy(), st.clipped.copy()
ck.whiten_one(v, st.offset, st.noise, st.whole, hi, lw, last, clipped, z, mask)
xp = np.empty(12)
pp = np.empty((12, 12))
ck.cv_predict(1e-5, st.consts[0], st.consts[1], scale, x, p, xp, pp, tmp)
rej = np.zeros(nc, np.bool_)
def T(name, f, *a):
    f(1, *a)
    best = []
    for _ in range(5):
        c0 = time.perf_counter()
        f(N, *a)
        best.append((time.perf_counter() - c0) / N * 1e6)
    print(f"{name:10s} {min(best):.3f} us  (median {np.median(best):.3f})")
T("measure", t_meas, x, scale, params, si, h, jac)
T("chol", t_chol, p, lo)
kalman.whitened_hl(jac, lo, use, rw, nc, at, jt)
T("whl", t_whl, jac, lo, use, rw, nc, at, jt)
T("normeq", t_ne, at, r, nc, mm, b)
fk.cholesky(mm, um)
T("posterior", t_post, um, lo, mm.copy(), po)
T("predict", t_pred, 1e-5, st.consts[0], st.consts[1], scale, x, p, xo, po, tmp)
T("watch", t_watch, st.ring_nis.copy(), st.ring_dof.copy(), st.ring_ok.copy(), st.count.copy(), st.bound)
T("whiten", t_whiten, v, st.offset, st.noise, st.whole, hi, lw, last, clipped, z, mask)
for _ in range(3):
    c0 = time.process_time()
    m = run(ukf.causal_block)
    print("causal_block", (time.process_time()-c0)/m*1e6)
print("load", os.getloadavg()[0])

"""A continuous algebraic Riccati equation (CARE) solver built for a control loop.

    A^T S + S A + Q - S B R^-1 B^T S = 0,   K = R^-1 B^T S

Two methods, both on numpy's LAPACK (``numpy.linalg``: no scipy on the robot), measured on
this problem (5x5, two inputs; see docs/performance.md):

* **Warm start** (the control loop's case): Newton-Kleinman steps from the previous tick's
  solution, each a Lyapunov equation (A - BK)^T S + S (A - BK) = -(Q + K^T R K) solved in
  Kronecker form by one ``solve`` (LAPACK dgesv) in the 15 unknowns of the symmetric S (the operator comes
  from a linear map of A built once). A step's result must be positive definite
  (Cholesky), which holds exactly when the previous gain still stabilises A; then the
  iteration converges quadratically to the stabilising solution, usually in 1-2 steps.
* **Cold start and fallback**: the stable invariant subspace of the Hamiltonian
  H = [[A, -G], [-Q, -A^T]], G = B R^-1 B^T, from one ``eig`` call (LAPACK dgeev;
  MacFarlane-Potter). Of a complex pair of stable eigenvalues the real and imaginary parts
  of one eigenvector are taken as two real columns, which span the same subspace, so
  S = X2 X1^-1 needs no complex arithmetic.

For comparison, ``scipy.linalg.solve_continuous_are`` (balancing + QZ) costs about 470 us here.
Every solution is checked: a Newton step's result must be positive definite and its CARE
residual bound (below) under ``tol``; H must have exactly n stable eigenvalues and none near
the imaginary axis, and the Hamiltonian solution's residual must be under ``tol`` (else up
to two Newton steps polish it). Residuals are max-abs, relative to the larger of max |Q| and
max |S G S| (the equation's terms: a large S carries a larger rounding floor). Anything else
raises ``RiccatiError``.

``gain_with_bias`` handles the SDRE's augmented bias state: z is stable and uncontrollable
(its rows of A and B are zero apart from -lambda), so the feedback block S11 is the CARE of
the 5x5 block and the z column only adds a feed-forward S12 from one linear solve,
(A_cl^T - lambda I) S12 = -S11 a_z. The gain equals the full 6x6 CARE's gain (tested).

Single-threaded BLAS is set on import of ``firmware_py``; at these sizes threads only cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_LinAlgError = np.linalg.LinAlgError
MAX_NEWTON = 3          # Newton-Kleinman steps from a warm start before the Hamiltonian method
try:
    # numpy's LAPACK gufuncs themselves, without numpy.linalg's checking wrappers: a 15x15
    # solve costs 3.1 us through them and 9.7 us through np.linalg.solve here, a 5x5 Cholesky
    # 1.4 against 5.0. The solver checks every result itself (finite; its residual). Should a
    # numpy no longer have them, the public functions serve (slower; a test runs both).
    from numpy.linalg import _umath_linalg as _gufunc
    if not (hasattr(_gufunc, "solve") and hasattr(_gufunc, "cholesky_lo")):
        _gufunc = None
except ImportError:
    _gufunc = None


def _lin_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """a^-1 b, or None when a is singular (inside ``np.errstate(all="ignore")``)."""
    if _gufunc is None:
        try:
            return np.linalg.solve(a, b)
        except _LinAlgError:
            return None
    x = _gufunc.solve(a, b, signature="dd->d")
    return x if math.isfinite(x.sum()) else None


def _positive_definite(s: np.ndarray) -> bool:
    """Whether the symmetric s has a Cholesky factor (inside ``np.errstate(all="ignore")``)."""
    if _gufunc is None:
        try:
            np.linalg.cholesky(s)
            return True
        except _LinAlgError:
            return False
    return math.isfinite(_gufunc.cholesky_lo(s, signature="d->d").sum())


class RiccatiError(ArithmeticError):
    """No usable stabilising solution for this A, B, Q, R."""


@dataclass(frozen=True)
class CareSolution:
    s: np.ndarray          # (n, n) stabilising solution
    k: np.ndarray          # (m, n) gain R^-1 B^T S
    residual: float        # max |CARE residual| / max |Q| (a bound, on the Newton path)
    method: str            # "newton" (warm start) or "hamiltonian"
    newton_steps: int      # Newton-Kleinman steps taken


def _readonly(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x)
    x.setflags(write=False)
    return x


@dataclass(frozen=True)
class CareProblem:
    """What stays fixed from tick to tick: B, Q, R and what follows from them. Built once;
    only A changes each tick."""

    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    r_inv_bt: np.ndarray     # R^-1 B^T
    g: np.ndarray            # B R^-1 B^T
    q_max: float
    lyap: np.ndarray         # (p^2, n^2): vec of the Lyapunov operator of A in the p = n(n+1)/2 unknowns of S
    upper: np.ndarray        # flat indices of the upper triangle (the unknowns)
    full: np.ndarray         # for each entry of S, which unknown it is

    @classmethod
    def of(cls, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> "CareProblem":
        b, q, r = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (b, q, r))
        n, m = b.shape
        if q.shape != (n, n) or r.shape != (m, m):
            raise ValueError(f"shapes do not match: B {b.shape}, Q {q.shape}, R {r.shape}")
        if not (np.allclose(q, q.T) and np.allclose(r, r.T)):
            raise ValueError("Q and R must be symmetric")
        if np.linalg.eigvalsh(r).min() <= 0.0 or np.linalg.eigvalsh(q).min() < 0.0:
            raise ValueError("R must be positive definite and Q positive semi-definite")
        r_inv_bt = np.linalg.solve(r, b.T)
        iu = np.triu_indices(n)
        upper = np.ravel_multi_index(iu, (n, n))
        full = np.empty((n, n), dtype=np.intp)
        full[iu] = np.arange(upper.size)
        full[iu[1], iu[0]] = np.arange(upper.size)
        # column j of ``lyap``: the operator S -> A^T S + S A for A = unit matrix j, restricted
        # to symmetric S (its unknowns) and to the equations of the upper triangle
        cols = []
        for j in range(n * n):
            a = np.zeros(n * n)
            a[j] = 1.0
            a = a.reshape(n, n)
            op = np.empty((upper.size, upper.size))
            for k in range(upper.size):
                unknown = (full == k).astype(float)
                op[:, k] = (a.T @ unknown + unknown @ a).ravel()[upper]
            cols.append(op.ravel())
        return cls(_readonly(b), _readonly(q), _readonly(r), _readonly(r_inv_bt), _readonly(b @ r_inv_bt),
                   float(np.abs(q).max()), _readonly(np.array(cols).T), _readonly(upper), _readonly(full.ravel()))


def _newton_step(p: CareProblem, a: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """One Newton-Kleinman step from S: solve (A - G S)^T S+ + S+ (A - G S) = -(Q + S G S) in the
    n(n+1)/2 unknowns of the symmetric S+. Returns (S+, max error of that linear solve, the
    residuals' scale max(max |Q|, max |S G S|)), or None when S+ is not positive definite (then
    the gain of S does not stabilise A)."""
    n = a.shape[0]
    k = p.upper.size
    sg = s @ p.g
    sgs = sg @ s
    scale = max(p.q_max, float(np.abs(sgs).max()))
    rhs = -(p.q + sgs).take(p.upper).reshape(k, 1)
    m = (p.lyap @ (a - sg.T).ravel()).reshape(k, k)
    x = _lin_solve(m, rhs)
    if x is None:
        return None
    s_new = x.take(p.full).reshape(n, n)
    if not _positive_definite(s_new):
        return None
    return s_new, float(np.abs(m @ x - rhs).max()), scale


def _residual(p: CareProblem, a: np.ndarray, s: np.ndarray) -> float:
    """max |A^T S + S A + Q - S G S| relative to max(max |Q|, max |S G S|)."""
    ats = a.T @ s
    sgs = s @ p.g @ s
    res = ats + ats.T
    res += p.q
    res -= sgs
    return float(np.abs(res).max()) / max(p.q_max, float(np.abs(sgs).max()))


def solve(p: CareProblem, a: np.ndarray, warm: np.ndarray | None = None, tol: float = 1e-9,
          max_newton: int = MAX_NEWTON) -> CareSolution:
    """The stabilising solution for this A, or ``RiccatiError``; ``warm``: a nearby solution
    (the previous tick's) to start Newton-Kleinman from."""
    with np.errstate(all="ignore"):       # a failed solve is a NaN, checked
        return _solve(p, a, warm, tol, max_newton)


def _solve(p: CareProblem, a: np.ndarray, warm: np.ndarray | None, tol: float, max_newton: int) -> CareSolution:
    n = a.shape[0]
    if warm is not None and warm.shape == (n, n):
        # After a Newton-Kleinman step S+ from S, exactly A^T S+ + S+ A + Q - S+ G S+ =
        # -dS G dS + E, dS = S+ - S and E the error of the Lyapunov solve, which is measured:
        # |dS G dS| + |E| bounds the CARE residual of S+. Quadratic convergence: a bound above
        # 1e-4 would need more steps than the Hamiltonian method costs, so it hands over.
        s = warm
        for step in range(1, max_newton + 1):
            result = _newton_step(p, a, s)
            if result is None:
                break
            s_new, solve_error, scale = result
            ds = s_new - s
            s = s_new
            residual = (float(np.abs(ds @ p.g @ ds).max()) + solve_error) / scale
            if residual <= tol:
                return CareSolution(s, p.r_inv_bt @ s, residual, "newton", step)
            if not residual <= 1e-4:       # also NaN: hand over to the checked method
                break
    if not np.isfinite(a).all():
        raise RiccatiError("A is not finite")
    h = np.empty((2 * n, 2 * n))
    h[:n, :n] = a
    h[:n, n:] = -p.g
    h[n:, :n] = -p.q
    h[n:, n:] = -a.T
    try:
        w, v = np.linalg.eig(h)
    except _LinAlgError as e:
        raise RiccatiError(f"eigenvalue solver failed ({e})") from None
    wr = w.real
    stable = wr < 0.0
    abs_wr = np.abs(wr)
    if int(stable.sum()) != n or abs_wr.min() <= 1e-9 * max(1.0, float(abs_wr.max())):
        raise RiccatiError("no stabilising solution: the Hamiltonian has eigenvalues on or near "
                           "the imaginary axis (A, B not stabilisable or Q not detectable here)")
    if np.iscomplexobj(v):
        # one column per real eigenvalue, two (Re, Im) per complex pair (its upper member)
        wi = w.imag
        x = np.concatenate((v.real[:, stable & (wi >= 0.0)], v.imag[:, stable & (wi > 0.0)]), axis=1)
    else:
        x = v[:, stable]
    s_t = _lin_solve(x[:n].T, x[n:].T)
    if s_t is None:
        raise RiccatiError("no stabilising solution: the stable subspace is not a graph (X1 singular)")
    s = 0.5 * (s_t + s_t.T)
    residual = _residual(p, a, s)
    steps = 0
    while not residual <= tol and steps < 2:
        result = _newton_step(p, a, s)
        if result is None:
            break
        s = result[0]
        residual = _residual(p, a, s)
        steps += 1
    if not residual <= tol:
        raise RiccatiError(f"CARE residual {residual:.2e} above {tol:.0e} (Hamiltonian method, "
                           f"{steps} Newton refinements)")
    return CareSolution(s, p.r_inv_bt @ s, residual, "hamiltonian", steps)


@dataclass(frozen=True)
class BiasedProblem:
    """A CARE whose last state is a stable, uncontrollable bias z (the SDRE's augmented state):
    the error block's problem plus the input map of the full system."""

    errors: CareProblem
    r_inv_bt: np.ndarray       # (m, n) for the error block

    @classmethod
    def of(cls, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> "BiasedProblem":
        b, q = np.asarray(b, dtype=float), np.asarray(q, dtype=float)
        n = b.shape[0] - 1
        if b[n].any():
            raise ValueError("the bias state must not be controllable (last row of B must be 0)")
        if q[n, :n].any() or q[:n, n].any():
            raise ValueError("Q must not couple the bias state to the errors")
        errors = CareProblem.of(b[:n], q[:n, :n], r)
        return cls(errors, errors.r_inv_bt)


def gain_with_bias(p: BiasedProblem, a: np.ndarray, warm: np.ndarray | None = None, tol: float = 1e-9,
                   ) -> tuple[np.ndarray, CareSolution]:
    """Gain (m, n+1) for [errors, z]: the error block's CARE, then the feed-forward column from
    (A_cl^T - lambda I) S12 = -S11 a_z. ``a[-1]`` must be (0, ..., 0, -lambda)."""
    n = a.shape[0] - 1
    if a[n, :n].any() or not a[n, n] < 0.0:
        if not np.isfinite(a[n]).all():
            raise RiccatiError("A is not finite")
        raise ValueError("the last state must be a stable, uncontrollable bias state")
    with np.errstate(all="ignore"):       # a failed solve is a NaN, checked
        sol = _solve(p.errors, a[:n, :n], warm, tol, MAX_NEWTON)
        m = a[:n, :n].T - sol.s @ p.errors.g          # A_cl^T, A_cl = A - G S11
        m.flat[::n + 1] += a[n, n]
        x = _lin_solve(m, (sol.s @ a[:n, n]).reshape(n, 1))
    if x is None:
        raise RiccatiError("feed-forward solve failed")
    x = x[:, 0]
    k = np.empty((p.r_inv_bt.shape[0], n + 1))
    k[:, :n] = sol.k
    k[:, n] = -(p.r_inv_bt @ x)                    # S12 = -x
    return k, sol

"""Steps 5–6: the weight QP (paper (22)–(29)) and the grasp quality (10)–(12), in JAX.

With Ĝ = G / A^G and Λ̂ = Λ / A^G = (0, 0, 1, 0), the paper's problem is

    min_W ½‖Ĝ W − Λ̂‖²   s.t.  1 − σ_W ≤ w_j ≤ 1 + σ_W,  Σ w_j = n,  l(p) ≤ Ĝ W ≤ u(p),

with the wrench limits (23)–(26): |F_x|, |F_y| ≤ (√3/3) μ p, 0 ≤ F_z ≤ p, |T_z| ≤ (√3/3) μ r_G p.

Infeasible grasps. A tilted contact soon asks for more friction than (23)–(24) allow, and then no
W satisfies the limits. We solve the *elastic* problem instead: the limits move into the objective as
κ Σ_i c_i·dist(y_i, [l_i, u_i]) (c = (1, 1, 1, 1/r_G), so every violation is a force). For κ above
the limits' multipliers this is an exact penalty: a feasible grasp gets the paper's optimum, and
`feasible` says whether the optimum violates nothing. The quality is q = exp(−√(2V)) with V the
optimal value: on feasible grasps that is eq. (11), exp(−‖s(GW − Λ)‖); on infeasible ones it falls
smoothly with the violation (q → 0 as the contact slips), so q is continuous across the friction
cone's edge and differentiable everywhere.

Solver. A primal–dual interior-point method (Mehrotra predictor–corrector) with a fixed budget of
iterations (12 by default: from the start below, half the bench grasps reach GAP_FLOOR within 9 and
96% within 12; a converged grasp stays put). Rows are scaled so the torque is a force (T_z / r_G)
and the cost to unit curvature. The Newton system is diag(D) + Ĝᵀ E Ĝ plus one equality, D = z₁/s₁
+ z₂/s₂ from the weight box: Ĝ has 4 rows, so the Woodbury identity turns each solve into one 5 × 5
system in the rows R = (Ĝ; m) (m the contact mask, the equality's row) with matrix diag(E⁻¹, 0) + R
D⁻¹ Rᵀ; nothing n × n is ever built. (An OSQP-style ADMM with 150 iterations was tried first: in
float32 it stalled 1e-4–3e-3 away from active limits.)

Start. The box centre w = 1 with unit box duals, so every box product s z is σ_W; the limit slacks
t just above the violation of w = 1, with the duals of s₃, s₄ centred at the same σ_W and z₅ taking
the rest of the price κ. (A third of κ on every limit dual made those products 10⁴ times the box's
and the first step hardly moved; from this start, whose smaller gap also lowers the relative
GAP_FLOOR, 12 iterations give a smaller |Δq| p99 against Clarabel than 16 did.)

Cost. On CPU an iteration is bound by memory traffic over the n triangles, so it is written to
touch few n-vectors: per triangle the state is only the box slacks and duals; one division gives
D⁻¹, 1/s₁ and 1/s₂; the Gram matrix R D⁻¹ Rᵀ is one product of the 15 precomputed row products with
D⁻¹; the predictor's right-hand side lies in the span of R (the box terms cancel), and the
corrector's box part is one vector D⁻¹h whose product with R is the only other sum over R; the
wrench Ĝw is updated with the Newton step (read off the 5 × 5 solution, see `step`), not
recomputed; and sums and step-length maxima over the triangles are halving folds (elementwise
loops, faster here than XLA CPU's reduce kernels).

Derivatives. The solver runs under `stop_gradient`; the optimal value is then re-evaluated as the
Lagrangian at the solver's (W*, λ*), whose gradient with respect to Ĝ and p is the exact derivative
of the optimal value (envelope theorem). No iteration is unrolled.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from vacgrasp_jax.types import Gripper

IDEAL_WRENCH = (0.0, 0.0, 1.0, 0.0)  # Λ̂ = Λ / A^G with max(p) = 1 (10)
# A limit counts as met with equality within this fraction of p (the solver is iterative).
ACTIVE_TOL = 1e-4
# The interior-point iterations stop once the mean complementarity gap has fallen this far.
GAP_FLOOR = 3e-6
# Triangles are padded to a multiple of this (inert, out of contact) so that sums and maxima over
# them fold by halves down to this many lanes.
_LANES = 32
# Pairs (i, j), i ≤ j, of the five rows R = (Ĝ; m): the entries of the Gram matrix R D⁻¹ Rᵀ.
_PAIRS = tuple((i, j) for i in range(5) for j in range(i, 5))


@struct.dataclass
class QPSolution:
    """Solution of the weight QP of one grasp.

    Attributes:
      weights: (n_triangles,) W; 1 for triangles out of contact.
      multipliers: (4,) λ of the wrench limits (positive: upper limit, negative: lower), per unit
        of normalised wrench.
      wrench: (4,) Ĝ W.
      value: () optimal value V of the elastic problem.
      violation: () largest weighted wrench-limit violation c_i·dist(y_i, [l_i, u_i]).
    """

    weights: jax.Array
    multipliers: jax.Array
    wrench: jax.Array
    value: jax.Array
    violation: jax.Array


def wrench_limits(pressure: jax.Array, gripper: Gripper) -> tuple[jax.Array, jax.Array]:
    """(lower, upper) limits of Ĝ W from (22)–(26); F_v / A^G = p."""
    k = math.sqrt(3.0) / 3.0 * gripper.friction
    upper = pressure * jnp.array([k, k, 1.0, k * gripper.pad_radius])
    lower = pressure * jnp.array([-k, -k, 0.0, -k * gripper.pad_radius])
    return lower, upper


def violation_weights(gripper: Gripper) -> jax.Array:
    """c: torque violations are divided by r_G so that every violation is a force."""
    return jnp.array([1.0, 1.0, 1.0, 1.0 / gripper.pad_radius])


def elastic_value(weights, multipliers, matrix, pressure, gripper) -> jax.Array:
    """V at fixed W, written so that its gradient in (Ĝ, p) is dV/d(Ĝ, p) (envelope theorem).

    The value is the elastic objective itself. Its gradient through a violated limit is the exact
    multiplier κ c_i; through a limit that is met with equality (a kink of the penalty) it must be
    the solver's multiplier λ_i, which the added term carries (its value there is zero).
    """
    lower, upper = wrench_limits(pressure, gripper)
    penalty = gripper.infeasible_penalty * violation_weights(gripper)
    wrench = matrix @ weights
    residual = wrench - jnp.asarray(IDEAL_WRENCH)
    over, under = wrench - upper, lower - wrench
    value = 0.5 * residual @ residual + penalty @ (jnp.maximum(over, 0.0) + jnp.maximum(under, 0.0))
    tol = ACTIVE_TOL * jnp.maximum(pressure, 1e-6)
    up = jnp.where(jnp.abs(over) <= tol, jnp.clip(multipliers, 0.0, penalty), 0.0)
    down = jnp.where(jnp.abs(under) <= tol, jnp.clip(-multipliers, 0.0, penalty), 0.0)
    return value + up @ over + down @ under


def _fold(x: jax.Array, op) -> jax.Array:
    """Halve the last axis with the elementwise `op` down to _LANES (n a multiple of _LANES).

    XLA CPU fuses each half-and-combine into its producer's loop, which is faster than its reduce
    kernels on these n-vectors; the caller reduces the few lanes left.
    """
    while x.shape[-1] > _LANES and x.shape[-1] % 2 == 0:
        half = x.shape[-1] // 2
        x = op(x[..., :half], x[..., half:])
    return x


def _sum(x: jax.Array) -> jax.Array:
    return jnp.sum(_fold(x, jnp.add))


def _max(x: jax.Array) -> jax.Array:
    return jnp.max(_fold(x, jnp.maximum))


def _symmetric(entries: jax.Array) -> jax.Array:
    """The 5 × 5 symmetric matrix with upper-triangle `entries` in `_PAIRS` order."""
    rows = [[None] * 5 for _ in range(5)]
    for (i, j), x in zip(_PAIRS, entries):
        rows[i][j] = rows[j][i] = x
    return jnp.stack([jnp.stack(r) for r in rows])


def _ldl_solver(mat: jax.Array):
    """Solver for the symmetric positive definite k × k `mat`: LDLᵀ of its Jacobi equilibration
    (its diagonal spans decades), unrolled into scalar arithmetic that XLA fuses."""
    k = mat.shape[0]
    scale = jax.lax.rsqrt(jnp.diagonal(mat))
    a = [[mat[i, j] * scale[i] * scale[j] for j in range(k)] for i in range(k)]
    low = [[None] * k for _ in range(k)]
    d = [None] * k
    for j in range(k):
        d[j] = jnp.maximum(a[j][j] - sum(low[j][p] ** 2 * d[p] for p in range(j)), 1e-20)
        for i in range(j + 1, k):
            low[i][j] = (a[i][j] - sum(low[i][p] * low[j][p] * d[p] for p in range(j))) / d[j]

    def solve(b: jax.Array) -> jax.Array:
        x = [None] * k
        for i in range(k):
            x[i] = b[i] * scale[i] - sum(low[i][p] * x[p] for p in range(i))
        x = [x[i] / d[i] for i in range(k)]
        for i in reversed(range(k)):
            x[i] = x[i] - sum(low[p][i] * x[p] for p in range(i + 1, k))
        return jnp.stack([x[i] * scale[i] for i in range(k)])

    return solve


class _Problem(NamedTuple):
    """The scaled QP of one grasp, as the iterations read it (module doc); n_pad = n rounded up to
    `_LANES`, the padding inert.

    Attributes:
      rows: (5, n_pad) R = (Ĝ with the torque row in force units; m the contact mask).
      pairs: (15, n_pad) the products of R's rows in `_PAIRS` order (the Gram matrix's terms).
      lower, upper: (4,) the wrench limits, in R's units.
      target: (4,) Λ̂.
      hessian: (4,) the cost's diagonal on Ĝ W, scaled to unit curvature.
      penalty: (4,) κ in the same scale.
      sigma_w: σ_W, the weight box's half-width.
    """

    rows: jax.Array
    pairs: jax.Array
    lower: jax.Array
    upper: jax.Array
    target: jax.Array
    hessian: jax.Array
    penalty: jax.Array
    sigma_w: float

    @property
    def n_ineq(self) -> int:
        return 2 * self.rows.shape[1] + 12


class _State(NamedTuple):
    """The interior-point iterate: the box slacks and duals (n_pad,) each, the limits' slacks and
    duals (3, 4) (rows: s₃ or z₃, s₄ or z₄, s₅ = t or z₅), y = Ĝ w (4,) and the equality's dual ν."""

    s1: jax.Array
    s2: jax.Array
    z1: jax.Array
    z2: jax.Array
    s_small: jax.Array
    z_small: jax.Array
    y: jax.Array
    nu: jax.Array


class _Newton(NamedTuple):
    """The Newton system at an iterate (`_linearise`): per triangle (n_pad,) D⁻¹, 1/s₁, 1/s₂ and
    D⁻¹(1/s₁ − 1/s₂); the Gram matrix R D⁻¹ Rᵀ (5, 5); the limits' σ = z/s (3, 4) with their sums
    h_tt, h_wt (4,) and Ĝ's metric e (4,) once t is eliminated; the dual residuals r_y, r_t (4,);
    the mean gap; and `solve`, the 5 × 5 system's solver."""

    dinv: jax.Array
    inv1: jax.Array
    inv2: jax.Array
    centring: jax.Array
    gram: jax.Array
    sig: jax.Array
    h_tt: jax.Array
    h_wt: jax.Array
    e: jax.Array
    r_y: jax.Array
    r_t: jax.Array
    gap: jax.Array
    solve: Callable[[jax.Array], jax.Array]


class _Step(NamedTuple):
    """A Newton step (`_newton_step`): p (5,) with dw = D⁻¹(Rᵀp + h), dν, dy (4,), the limits'
    ds, dz (3, 4), and the largest step those allow, as 1/α."""

    p: jax.Array
    d_nu: jax.Array
    dy: jax.Array
    ds: jax.Array
    dz: jax.Array
    bound: jax.Array


def _scaled_problem(matrix, contact, pressure, gripper) -> tuple[_Problem, jax.Array, jax.Array]:
    """The problem of one grasp with rows scaled so the torque is a force (T_z / r_G) and the cost
    to unit curvature (Ĝ is O(1/n)); also returns the row scale (4,) and the cost scale ()."""
    n = matrix.shape[1]
    n_pad = -(-n // _LANES) * _LANES
    # The objective keeps the paper's T_z² through the weight r_G².
    row_scale = violation_weights(gripper).astype(matrix.dtype)
    weight = 1.0 / row_scale**2
    g = jnp.pad(matrix * row_scale[:, None], ((0, 0), (0, n_pad - n)))
    dtype = g.dtype
    m = jnp.pad(contact.astype(dtype), (0, n_pad - n))
    rows = jnp.concatenate([g, m[None]])
    pairs = jnp.stack([rows[i] * rows[j] for i, j in _PAIRS])
    lower, upper = wrench_limits(pressure, gripper)
    curvature = jnp.sum(weight[:, None] * g * g)
    cost = jnp.where(curvature > 1e-12, 1.0 / jnp.maximum(curvature, 1e-12), 1.0)
    problem = _Problem(
        rows=rows,
        pairs=pairs,
        lower=lower * row_scale,
        upper=upper * row_scale,
        target=jnp.asarray(IDEAL_WRENCH, dtype),
        hessian=cost * weight,
        penalty=cost * gripper.infeasible_penalty * jnp.ones(4, dtype),
        sigma_w=gripper.weight_spread,
    )
    return problem, row_scale, cost


def _start(problem: _Problem, pressure: jax.Array) -> tuple[_State, jax.Array]:
    """The start (module doc): s₁ = s₂ = σ_W, z₁ = z₂ = 1, so every box product is μ₀ = σ_W; the
    limits' slacks just above the violation at w = 1. Returns it and its mean gap."""
    rows, lower, upper = problem.rows, problem.lower, problem.upper
    n_pad, dtype = rows.shape[1], rows.dtype
    mu0 = problem.sigma_w
    y = rows[:4] @ jnp.ones(n_pad, dtype)
    t = jnp.maximum(jnp.maximum(lower - y, y - upper), 0.0) + 0.01 * jnp.maximum(pressure, 1e-3)
    t = t + 1e-3
    s_small = jnp.stack([upper + t - y, y - lower + t, t])
    z3, z4 = mu0 / s_small[0], mu0 / s_small[1]
    z_small = jnp.stack([z3, z4, jnp.maximum(problem.penalty - z3 - z4, mu0 / t)])
    box = jnp.full(n_pad, problem.sigma_w, dtype)
    ones = jnp.ones(n_pad, dtype)
    state = _State(box, box, ones, ones, s_small, z_small, y, jnp.zeros((), dtype))
    return state, (2 * n_pad * mu0 + jnp.sum(s_small * z_small)) / problem.n_ineq


def _linearise(problem: _Problem, state: _State) -> _Newton:
    """The Newton system at `state`, with t eliminated (module doc, Cost)."""
    s1, s2, z1, z2, s_small, z_small, y, _ = state
    dtype = s1.dtype
    # Per triangle, with one division: D⁻¹, 1/s₁, 1/s₂ and D⁻¹(1/s₁ − 1/s₂).
    s12 = s1 * s2
    dual = z1 * s2 + z2 * s1
    rec = 1.0 / (s12 * dual)
    dinv = s12 * s12 * rec
    gram = _symmetric(problem.pairs @ dinv)  # R D⁻¹ Rᵀ
    gap = (_sum(s1 * z1 + s2 * z2) + jnp.sum(s_small * z_small)) / problem.n_ineq
    # Wrench limits: eliminate t; E is Ĝ's metric after that, written without cancellation.
    sig = z_small / s_small
    h_tt = jnp.sum(sig, axis=0)
    e = problem.hessian + (4.0 * sig[0] * sig[1] + (sig[0] + sig[1]) * sig[2]) / h_tt
    # diag(E⁻¹, 0) + R D⁻¹ Rᵀ; without contact the equality is void (its row is zero).
    inner = gram + jnp.diag(jnp.concatenate([1.0 / e, jnp.zeros(1, dtype)]))
    no_equality = jnp.zeros((5, 5), dtype).at[4, 4].set(1.0)
    return _Newton(
        dinv=dinv,
        inv1=s2 * dual * rec,
        inv2=s1 * dual * rec,
        centring=(s2 - s1) * s12 * rec,
        gram=gram,
        sig=sig,
        h_tt=h_tt,
        h_wt=sig[1] - sig[0],  # H_wt = Ĝᵀ diag(h_wt)
        e=e,
        # Dual residuals: r_w = Ĝᵀ r_y − m ν − z₁ + z₂ (the box part cancels in every step) and r_t.
        r_y=problem.hessian * (y - problem.target) + z_small[0] - z_small[1],
        r_t=problem.penalty - jnp.sum(z_small, axis=0),
        gap=gap,
        solve=_ldl_solver(inner + jnp.where(gram[4, 4] > 0, 0.0, 1.0) * no_equality),
    )


def _newton_step(state: _State, newton: _Newton, r_small, box_rhs) -> _Step:
    """Newton step towards s∘z = s∘z + r_c, where r_small is r_c of the limits (3, 4) and the box
    r_c enters through box_rhs = R D⁻¹ h (5,) (h its part of the w right-hand side)."""
    s_small, z_small, nu = state.s_small, state.z_small, state.nu
    sig, h_tt, h_wt, e = newton.sig, newton.h_tt, newton.h_wt, newton.e
    q = r_small / s_small
    rhs_t = -newton.r_t + jnp.sum(q, axis=0)
    c = jnp.concatenate([q[1] - q[0] - h_wt * rhs_t / h_tt - newton.r_y, nu[None]])
    v = newton.solve(newton.gram @ c + box_rhs)
    # Woodbury's v = (E Ĝ dw, −dν) gives dy = Ĝ dw without summing over R: an active limit
    # drives its slack and t to zero together, and then (ds₃, ds₄, dt), written here
    # without the cancelling dt ∓ dy, need dy to more digits than a sum would give.
    dy = v[:4] / e
    coupling = jnp.stack([-(2.0 * sig[1] + sig[2]), 2.0 * sig[0] + sig[2], -h_wt])
    ds = (rhs_t + coupling * dy) / h_tt
    dz = (r_small - z_small * ds) / s_small
    bound = jnp.max(jnp.maximum(-ds / s_small, -dz / z_small))
    return _Step(c - v, -v[4], dy, ds, dz, bound)


def _iteration(problem: _Problem, gap0: jax.Array, state: _State) -> _State:
    """One Mehrotra predictor–corrector iteration; a converged or broken step stays put."""
    s1, s2, z1, z2, s_small, z_small = state[:6]
    rows = problem.rows
    newton = _linearise(problem, state)
    dinv, inv1, inv2, gap = newton.dinv, newton.inv1, newton.inv2, newton.gap

    def expand(p):
        return sum(p[i] * rows[i] for i in range(5))

    # Predictor (affine scaling): h = 0. With dz₁ = −z₁(1 + dw/s₁), dz₂ = −z₂(1 − dw/s₂):
    affine = _newton_step(state, newton, -s_small * z_small, jnp.zeros(5, s1.dtype))
    dw_a = dinv * expand(affine.p)
    x1, x2 = dw_a * inv1, dw_a * inv2
    c1, c2 = z1 * (1.0 + x1), z2 * (1.0 - x2)  # −dz₁, −dz₂
    bound_box = _max(jnp.maximum(jnp.maximum(-x1, x2), 1.0 + jnp.maximum(x1, -x2)))
    alpha_a = 1.0 / jnp.maximum(jnp.maximum(bound_box, affine.bound), 1.0)
    # Gap after the affine step: every pair has s dz + z ds = −s z, so it is quadratic in α.
    cross = _sum(dw_a * (c2 - c1)) + jnp.sum(affine.ds * affine.dz)
    n_ineq = problem.n_ineq
    gap_a = ((1.0 - alpha_a) * gap * n_ineq + alpha_a**2 * cross) / n_ineq
    mu = jnp.clip(gap_a / jnp.maximum(gap, 1e-30), 0.0, 1.0) ** 3 * gap
    # Corrector: r_c = μ − s z − ds_a dz_a, whose box part in the w right-hand side is
    # h = μ(1/s₁ − 1/s₂) + dw_a(c₁/s₁ + c₂/s₂).
    box_w = mu * newton.centring + dinv * dw_a * (c1 * inv1 + c2 * inv2)  # D⁻¹ h
    r_small = mu - s_small * z_small - affine.ds * affine.dz
    step = _newton_step(state, newton, r_small, rows @ box_w)
    dw = dinv * expand(step.p) + box_w
    dz1 = (mu + dw_a * c1 - z1 * dw) * inv1 - z1
    dz2 = (mu - dw_a * c2 + z2 * dw) * inv2 - z2
    bound = jnp.maximum(
        step.bound,
        _max(jnp.maximum(jnp.maximum(-dw * inv1, dw * inv2), -jnp.minimum(dz1 / z1, dz2 / z2))),
    )
    # Converged, or round-off has broken the step: stay (a fixed budget must not decay).
    ok = (gap > GAP_FLOOR * gap0) & jnp.isfinite(bound) & jnp.isfinite(step.d_nu)
    alpha = jnp.where(ok, 0.99 / jnp.maximum(bound, 1.0), 0.0)
    move = alpha > 0

    def advance(x, dx):
        return jnp.where(move, x + alpha * dx, x)

    return _State(
        advance(s1, dw),
        jnp.where(move, s2 - alpha * dw, s2),
        advance(z1, dz1),
        advance(z2, dz2),
        advance(s_small, step.ds),
        advance(z_small, step.dz),
        advance(state.y, step.dy),
        advance(state.nu, step.d_nu),
    )


def _recover(state, matrix, contact, pressure, gripper, row_scale, cost) -> QPSolution:
    """The solution in the paper's units from the last iterate: w from the smaller slack, which
    float32 resolves best; λ unscaled; the wrench, violation and value at those weights."""
    sigma_w = gripper.weight_spread
    s1, s2 = state.s1, state.s2
    w = jnp.where(s1 <= s2, (1.0 - sigma_w) + s1, (1.0 + sigma_w) - s2)[: matrix.shape[1]]
    weights = jnp.where(contact, w, 1.0)
    multipliers = row_scale * (state.z_small[0] - state.z_small[1]) / cost
    wrench = matrix @ weights
    lower, upper = wrench_limits(pressure, gripper)
    gap = jnp.maximum(lower - wrench, 0.0) + jnp.maximum(wrench - upper, 0.0)
    violation = jnp.max(violation_weights(gripper) * gap)
    value = elastic_value(weights, multipliers, matrix, pressure, gripper)
    return QPSolution(weights, multipliers, wrench, value, violation)


def solve_weights(
    matrix: jax.Array,
    contact: jax.Array,
    pressure: jax.Array,
    gripper: Gripper,
    iterations: int = 12,
) -> QPSolution:
    """Solve the elastic weight QP of one grasp (see module doc). No gradient flows through it.

    Variables x = (w ∈ Rⁿ, t ∈ R⁴), t the violations of the wrench limits; inequalities
    s₁ = w − (1 − σ_W) ≥ 0, s₂ = (1 + σ_W) − w ≥ 0, s₃ = u + t − y ≥ 0, s₄ = y − l + t ≥ 0,
    s₅ = t ≥ 0 with y = Ĝ w, duals z₁…z₅; the equality Σ_contact w = n_c, dual ν. Triangles out of
    contact keep their box but appear nowhere else, so they sit at w = 1.

    Args:
      matrix: (4, n) Ĝ, the normalised grasp matrix.
      contact: (n,) bool, the triangles in contact.
      pressure: () p.
      gripper: σ_W, μ, r_G and κ.
      iterations: the fixed budget of interior-point iterations.
    """
    matrix, pressure = jax.lax.stop_gradient((matrix, pressure))
    problem, row_scale, cost = _scaled_problem(matrix, contact, pressure, gripper)
    state, gap0 = _start(problem, pressure)
    state, _ = jax.lax.scan(
        lambda state, _: (_iteration(problem, gap0, state), None), state, None, length=iterations
    )
    return _recover(state, matrix, contact, pressure, gripper, row_scale, cost)


def quality_from_value(value: jax.Array) -> jax.Array:
    """q = exp(−√(2V)) (11); √ made safe at V = 0."""
    two_v = 2.0 * jnp.maximum(value, 0.0)
    return jnp.exp(-jnp.sqrt(jnp.where(two_v > 1e-16, two_v, 1e-16)))

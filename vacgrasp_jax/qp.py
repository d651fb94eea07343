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

Solver. A primal–dual interior-point method (Mehrotra predictor–corrector) with a fixed budget
of iterations (16 by default; each converges the gap by roughly an order of magnitude). The Newton
system is diag + Ĝᵀ E Ĝ plus one equality: Ĝ has 4 rows (P = ĜᵀĜ has rank ≤ 4), so each solve
costs O(n) through the Woodbury identity with a 4 × 4 inner matrix; nothing n × n is ever built.
Rows are scaled so the torque is a force (T_z / r_G) and the cost to unit curvature. (An OSQP-style
ADMM with 150 iterations was tried first: in float32 it stalled 1e-4–3e-3 away from active limits.)

Derivatives. The solver runs under `stop_gradient`; the optimal value is then re-evaluated as the
Lagrangian at the solver's (W*, λ*), whose gradient with respect to Ĝ and p is the exact derivative
of the optimal value (envelope theorem). No iteration is unrolled.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from vacgrasp_jax.types import Gripper

IDEAL_WRENCH = (0.0, 0.0, 1.0, 0.0)  # Λ̂ = Λ / A^G with max(p) = 1 (10)
# A limit counts as met with equality within this fraction of p (the solver is iterative).
ACTIVE_TOL = 1e-4
# The interior-point iterations stop once the mean complementarity gap has fallen this far.
GAP_FLOOR = 3e-6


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


def solve_weights(
    matrix: jax.Array,
    contact: jax.Array,
    pressure: jax.Array,
    gripper: Gripper,
    iterations: int = 12,
) -> QPSolution:
    """Solve the elastic weight QP of one grasp (see module doc). No gradient flows through it.

    Variables x = (w ∈ Rⁿ, t ∈ R⁴), t the violations of the wrench limits; inequalities
    w − (1 − σ_W) ≥ 0, (1 + σ_W) − w ≥ 0, u + t − y ≥ 0, y − l + t ≥ 0, t ≥ 0 with y = Ĝ w; the
    equality Σ_contact w = n. Triangles out of contact keep their box but appear nowhere else, so
    they sit at w = 1.
    """
    matrix, pressure = jax.lax.stop_gradient((matrix, pressure))
    # Torque row in force units (T_z / r_G) so that rows and penalties share one scale; the
    # objective keeps the paper's T_z² through the weight r_G².
    row_scale = violation_weights(gripper).astype(matrix.dtype)
    weight = 1.0 / row_scale**2
    g = matrix * row_scale[:, None]
    n = g.shape[1]
    m = contact.astype(g.dtype)
    sigma_w = gripper.weight_spread
    lower, upper = wrench_limits(pressure, gripper)
    lower, upper = lower * row_scale, upper * row_scale
    target = jnp.asarray(IDEAL_WRENCH, g.dtype)
    # Cost scaled to unit curvature (Ĝ is O(1/n)); the penalty scales with it.
    curvature = jnp.sum(weight[:, None] * g * g)
    cost = jnp.where(curvature > 1e-12, 1.0 / jnp.maximum(curvature, 1e-12), 1.0)
    penalty = cost * gripper.infeasible_penalty * jnp.ones(4, g.dtype)
    n_ineq = 2 * n + 12

    def slacks(w, t):
        y = g @ w
        return (w - (1 - sigma_w), (1 + sigma_w) - w, upper + t - y, y - lower + t, t)

    def dual_residual(w, nu, z):
        z1, z2, z3, z4, z5 = z
        r_w = cost * (g.T @ (weight * (g @ w - target))) - m * nu - (z1 - z2) - g.T @ (z4 - z3)
        return r_w, penalty - (z3 + z4 + z5)

    def newton_system(s, z):
        """Factor the Newton system at (s, z); returns a solver for complementarity targets."""
        sig = [zi / si for zi, si in zip(z, s)]
        d_w = sig[0] + sig[1]
        h_tt = sig[2] + sig[3] + sig[4]
        h_wt = sig[3] - sig[2]  # H_wt = Ĝᵀ diag(h_wt)
        # Eliminating t leaves diag(d_w) + Ĝᵀ E Ĝ; E without cancellation.
        e = cost * weight + (4.0 * sig[2] * sig[3] + (sig[2] + sig[3]) * sig[4]) / h_tt
        # Woodbury on the rank-4 term; the 4 × 4 is Jacobi-equilibrated (its diagonal spans decades).
        inner = jnp.diag(1.0 / e) + (g / d_w) @ g.T
        scale = 1.0 / jnp.sqrt(jnp.diag(inner))
        inner_inv = (
            scale[:, None]
            * jnp.linalg.inv(scale[:, None] * inner * scale[None, :])
            * scale[None, :]
        )

        def solve(v):
            v = v / d_w
            return v - (g.T @ (inner_inv @ (g @ v))) / d_w

        c = solve(m)
        denom = m @ c  # 0 without contact: then Σ w = n constrains nothing

        def step(r_w, r_t, r_eq, r_c):
            """Newton step towards s∘z = s∘z + r_c (the slacks stay exact: s = C x − d)."""
            q = [rci / si for rci, si in zip(r_c, s)]
            rhs_t = -r_t + (q[2] + q[3] + q[4])
            rhs_w = -r_w + (q[0] - q[1]) + g.T @ (q[3] - q[2] - h_wt * rhs_t / h_tt)
            a = solve(rhs_w)
            d_nu = jnp.where(denom > 0, (-r_eq - m @ a) / jnp.where(denom > 0, denom, 1.0), 0.0)
            d_w_ = a + c * d_nu
            dy = g @ d_w_
            d_t = (rhs_t - h_wt * dy) / h_tt
            ds = (d_w_, -d_w_, d_t - dy, dy + d_t, d_t)
            dz = tuple((rci - zi * dsi) / si for rci, zi, dsi, si in zip(r_c, z, ds, s))
            return d_w_, d_t, d_nu, ds, dz

        return step

    def step_length(s, ds, z, dz):
        def limit(v, dv):
            return jnp.min(jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf))

        return jnp.minimum(1.0, jnp.min(jnp.stack([limit(v, dv) for v, dv in zip(s + z, ds + dz)])))

    def mean_gap(s, z):
        return sum(jnp.sum(si * zi) for si, zi in zip(s, z)) / n_ineq

    w = jnp.ones(n, g.dtype)
    y = g @ w
    t = (
        jnp.maximum(jnp.maximum(lower - y, y - upper), 0.0)
        + 0.1 * jnp.maximum(pressure, 1e-3)
        + 1e-3
    )
    s = slacks(w, t)
    z = (jnp.ones(n, g.dtype), jnp.ones(n, g.dtype), penalty / 3, penalty / 3, penalty / 3)
    nu = jnp.zeros((), g.dtype)
    gap0 = mean_gap(s, z)

    def iteration(carry, _):
        """Mehrotra predictor–corrector."""
        w, t, nu, s, z = carry
        r_w, r_t = dual_residual(w, nu, z)
        r_eq = m @ w - jnp.sum(m)
        gap = mean_gap(s, z)
        newton = newton_system(s, z)
        r_c = tuple(-si * zi for si, zi in zip(s, z))
        _, _, _, ds, dz = newton(r_w, r_t, r_eq, r_c)
        alpha = step_length(s, ds, z, dz)
        gap_affine = mean_gap(
            tuple(si + alpha * d for si, d in zip(s, ds)),
            tuple(zi + alpha * d for zi, d in zip(z, dz)),
        )
        centering = jnp.clip(gap_affine / jnp.maximum(gap, 1e-30), 0.0, 1.0) ** 3
        r_c = tuple(
            -si * zi - dsi * dzi + centering * gap for si, zi, dsi, dzi in zip(s, z, ds, dz)
        )
        d_w, d_t, d_nu, ds, dz = newton(r_w, r_t, r_eq, r_c)
        alpha = 0.99 * step_length(s, ds, z, dz)
        # Converged, or round-off has broken the step: stay (a fixed budget must not decay).
        direction = (d_w, d_t, d_nu, ds, dz)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(direction)]))
        alpha = jnp.where((gap > GAP_FLOOR * gap0) & finite & jnp.isfinite(alpha), alpha, 0.0)
        d_w, d_t, d_nu, ds, dz = jax.tree.map(lambda x: jnp.where(finite, x, 0.0), direction)
        w, t, nu = w + alpha * d_w, t + alpha * d_t, nu + alpha * d_nu
        s = tuple(si + alpha * d for si, d in zip(s, ds))
        z = tuple(zi + alpha * d for zi, d in zip(z, dz))
        return (w, t, nu, s, z), None

    (w, t, nu, s, z), _ = jax.lax.scan(iteration, (w, t, nu, s, z), None, length=iterations)
    weights = jnp.where(contact, w, 1.0)
    multipliers = row_scale * (z[2] - z[3]) / cost
    wrench = matrix @ weights
    lower, upper = wrench_limits(pressure, gripper)
    gap = jnp.maximum(lower - wrench, 0.0) + jnp.maximum(wrench - upper, 0.0)
    violation = jnp.max(violation_weights(gripper) * gap)
    value = elastic_value(weights, multipliers, matrix, pressure, gripper)
    return QPSolution(weights, multipliers, wrench, value, violation)


def quality_from_value(value: jax.Array) -> jax.Array:
    """q = exp(−√(2V)) (11); √ made safe at V = 0."""
    two_v = 2.0 * jnp.maximum(value, 0.0)
    return jnp.exp(-jnp.sqrt(jnp.where(two_v > 1e-16, two_v, 1e-16)))

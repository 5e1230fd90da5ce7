"""Prandtl-Ishlinskii hysteresis: a weighted sum of play (backlash) operators, the
rate-independent plant-side alternative to the Duhem (1).

Krasnosel'skii & Pokrovskii (1989), Brokate & Sprekels (1996); for piezo actuators
Kuhnen & Janocha (2001)::

    z_i[k] = max(v[k] - r_i, min(v[k] + r_i, z_i[k-1]))       (PI1) play of threshold r_i
    tau    = sum_i w_i * z_i                                   (PI2)

with thresholds r_i = r_max * i / N, i = 0..N-1 (r_0 = 0 is the identity, the linear
part) and weights w_i >= 0. The play is exact for any monotone move, so a sample's
ramp v0 -> v1 needs only v1. A play starts from z_i = 0 (demagnetized) at v = 0.

As the simulator's plant (closed_loop.plant_step), x_plant carries the plays z_0..z_{N-1}
(pi_z) beside tau_pr = (PI2). A sample's ramp of v from v[k] to v[k+1] is monotone, so
the plays at every point v(t) = v[k] + (v[k+1] - v[k]) t/Ts of it are (PI1) from z[k]::

    z_i(t) = max(v(t) - r_i, min(v(t) + r_i, z_i[k]))          exact, no integration

In continuous time a play moves with the input while it is on an edge of its band and
pushed outward, and stands still inside it::

    z_i' = v'  if (v - z_i = r_i and v' > 0) or (v - z_i = -r_i and v' < 0),  else 0   (PI3)

(PI3) is discontinuous in (v, z_i, v'); the continuous loop does not locate its switches,
so the simulator runs a Prandtl-Ishlinskii plant in the sampled loop only.

Over a sample the switches are known: on the ramp v0 -> v1 (direction s = sign(v1 - v0)) a
play at rest starts to move when v reaches its band's edge, z_i + s*r_i, so at the fraction

    f_i = (r_i + s*(z_i - v0)) / |v1 - v0|, clipped to [0, 1]          (PI4)

of the sample, and moves with v after it. tau(t) is linear in t between the switches and has
a kink at each, so the plant step integrates y, y' on a grid that holds them (split_grid):
RK4 on every piece sees a smooth (linear) force, and its error falls as h^4. The f_i are
nondecreasing in i: a play state of thresholds r_i is 1-Lipschitz in r
(|z_i - z_j| <= |r_i - r_j|, kept by (PI1) and true of the demagnetized plays), so
z_i + s*r_i moves monotonically with i; a running maximum keeps the order under rounding.
"""
import casadi as ca


def thresholds(r_max, n):
    """r_i = r_max*i/n, i = 0..n-1."""
    return [r_max * i / n for i in range(n)]


def play(z, v, r):
    """One play operator (PI1) after the input moved to v."""
    return ca.fmax(v - r, ca.fmin(v + r, z))


def plays(z, v, r_max):
    """Every play of a state vector z (length N) after the input moved to v."""
    n = z.shape[0]
    return ca.vertcat(*[play(z[i], v, r) for i, r in enumerate(thresholds(r_max, n))])


def pi_output(z, w):
    """tau of (PI2)."""
    return ca.dot(w, z)


def play_rates(z, v, v_dot, r_max):
    """z' of (PI3) for every play of z (length N)."""
    out = []
    for i, r in enumerate(thresholds(r_max, z.shape[0])):
        up = ca.logic_and(v_dot > 0, v - z[i] >= r)
        down = ca.logic_and(v_dot < 0, v - z[i] <= -r)
        out.append(ca.if_else(ca.logic_or(up, down), v_dot, 0))
    return ca.vertcat(*out)


def demagnetized_plays(v, r_max, n):
    """The plays at v from z = 0 at v = 0 (the plant's initial state, as identify predict starts)."""
    return plays(ca.DM.zeros(n), v, r_max)


def switch_fractions(z, v0, v1, r_max):
    """f_1..f_{N-1} of (PI4): where on the ramp v0 -> v1 each play of threshold r_i > 0 starts
    to move, in [0, 1], nondecreasing (1 for a play that does not move; r_0 = 0 moves with v
    from the start). A ramp of zero length has every f_i = 1."""
    dv = v1 - v0
    s, a = ca.if_else(dv >= 0, 1, -1), ca.fabs(dv)
    out, run = [], ca.SX(0)
    for i, r in enumerate(thresholds(r_max, z.shape[0])):
        if i == 0:
            continue
        d = ca.fmax(0, r + s * (z[i] - v0))  # the move of v to the band's edge (>= 0 for a valid state)
        run = ca.fmax(run, ca.if_else(d < a, d / a, 1))
        out.append(run)
    return out


def interior_switches(fractions):
    """How many f_i lie strictly inside (0, 1). With none, the switch times add only pieces of
    zero length at 0 and Ts to the grid (an RK4 step of length 0 is the identity), so the
    substeps' grid alone gives the same step."""
    return sum(ca.logic_and(f > 0, f < 1) for f in fractions)


def split_grid(fractions, Ts, substeps):
    """The sorted union of the uniform grid j*Ts/substeps (j = 0..substeps) and the switch
    times f_i*Ts (sorted): t_0 = 0 <= t_1 <= ... <= Ts, substeps + len(fractions) pieces.

    Order statistics of a merge of two sorted lists, without branches: the (k+1)-th smallest
    of the union is min over a + b = k + 1 of max(C[a-1], U[b-1]) (a from the switches C,
    b from the uniform U; an empty prefix is -inf, a prefix past the end +inf)."""
    C = [f * Ts for f in fractions]
    U = [Ts * j / substeps for j in range(substeps + 1)]
    nc, nu = len(C), len(U)
    grid = []
    for k in range(nc + nu):
        best = None
        for a in range(max(0, k + 1 - nu), min(nc, k + 1) + 1):
            b = k + 1 - a
            parts = ([C[a - 1]] if a else []) + ([U[b - 1]] if b else [])
            m = parts[0] if len(parts) == 1 else ca.fmax(*parts)
            best = m if best is None else ca.fmin(best, m)
        grid.append(best)
    return grid

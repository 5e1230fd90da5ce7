"""Augmented MLP with jump basis: (17), (26), (27), Section 4.

    F_2_hat = W_1_hat^T Theta(h, v_s)                                  (27)
    h = [tau_pd, tau_p0, v, v'_nn]                                     (26) read with v' (point 4)
    Theta = [sigma(V_2^T [h; 1]) (n_sigmoid units),
             phi_k(v'_nn)        k = 0..n_jump-1   jump at v' = 0 (direction reversal)
             phi_k(v - v_s)      k = 0..n_jump-1   jump at v = +v_s
             phi_k(v + v_s)      k = 0..n_jump-1]  jump at v = -v_s

The sigmoid units have fixed random first-layer weights (seeded); the jump
units' first-layer weights only select their switching variable (points 5, 6).
The jump basis of Section 4 is phi(x) = ((1-e^{-ax})/(1+e^{-ax}))^k for x >= 0
and 0 otherwise, i.e. tanh(a*x/2)^k, a = network.jump_shape (not the Duhem
alpha). The k = 0 unit is the right-continuous unit step that carries the jump
(Selmic & Lewis); tanh^0 would be 1 on both sides, so it is an explicit step.
For k >= 1 the power is a product of k factors of tanh(a*max(x, 0)/2): no pow
with a symbolic exponent, hence no NaN in any Jacobian at x = 0.
"""
import casadi as ca
import numpy as np

N_INPUTS = 4  # h = [tau_pd, tau_p0, v, v'_nn]


def n_basis(n_sigmoid, n_jump):
    """Size of Theta: n_sigmoid + 3 jump points x n_jump (25 for Section 4)."""
    return n_sigmoid + 3 * n_jump


def sigmoid_weights(n_sigmoid, seed, scale):
    """Fixed first-layer weights V_2 ((N_INPUTS + 1) x n_sigmoid, last row bias)."""
    rng = np.random.default_rng(seed)
    return scale * rng.standard_normal((N_INPUTS + 1, n_sigmoid))


def sigmoid(x):
    """Logistic sigmoid as (1 + tanh(x/2))/2: 1/(1+exp(-x)) overflows for large -x
    and its Jacobian becomes inf/inf = NaN where the value is a finite 0."""
    return (1 + ca.tanh(x / 2)) / 2


def jump_unit(x, k, shape):
    """phi_k(x): right-continuous step (k = 0) or tanh(shape*x/2)^k (k >= 1), 0 for x < 0."""
    return jump_block(x, k + 1, shape)[k]


def jump_block(x, n_jump, shape):
    """[phi_0(x), ..., phi_{n_jump-1}(x)]: one tanh, then successive products."""
    units = [ca.if_else(x >= 0, 1, 0)]
    t = ca.tanh(shape * ca.fmax(x, 0) / 2)
    power = t
    for _ in range(1, n_jump):
        units.append(power)
        power = power * t
    return units


def basis(h, v_s, V_2, n_jump, shape):
    """Theta(h, v_s) of (27); V_2 is an (N_INPUTS+1) x n_sigmoid SX/DM matrix."""
    tau_pd, tau_p0, v, v_dot_nn = (h[i] for i in range(N_INPUTS))
    h1 = ca.vertcat(h, 1)
    units = [sigmoid(ca.dot(V_2[:, j], h1)) for j in range(V_2.shape[1])]
    units += jump_block(v_dot_nn, n_jump, shape)
    units += jump_block(v - v_s, n_jump, shape)
    units += jump_block(v + v_s, n_jump, shape)
    return ca.vertcat(*units)


def F2_hat(W_hat, Theta):
    """Network estimate F_2_hat = W_1_hat^T Theta of (27)."""
    return ca.dot(W_hat, Theta)

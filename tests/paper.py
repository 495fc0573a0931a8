"""The paper's closed forms (44) for the two-link robot, written out independently."""

import numpy as np


def mass(q, P):
    """D(q) of (44); ``P`` holds per-link arrays l, lc, m, I."""
    l1, lc1, lc2 = P["l"][0], P["lc"][0], P["lc"][1]
    m1, m2, I1, I2 = P["m"][0], P["m"][1], P["I"][0], P["I"][1]
    c2 = np.cos(q[1])
    d11 = m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + m1 * lc1**2 + I1 + I2
    d12 = m2 * lc2**2 + m2 * l1 * lc2 * c2 + I2
    d22 = m2 * lc2**2 + I2
    return np.array([[d11, d12], [d12, d22]])


def coriolis_force(q, qd, P):
    """C(q, q') q' of (44)."""
    h = P["m"][1] * P["l"][0] * P["lc"][1] * np.sin(q[1])
    return np.array([-2 * h * (qd[0] * qd[1] + 0.5 * qd[1] ** 2), h * qd[0] ** 2])


def gravity(q, P, g):
    """g(q) of (44)."""
    l1, lc1, lc2, m1, m2 = P["l"][0], P["lc"][0], P["lc"][1], P["m"][0], P["m"][1]
    return np.array([
        (m1 * lc1 + m2 * l1) * g * np.cos(q[0]) + m2 * lc2 * g * np.cos(q[0] + q[1]),
        m2 * lc2 * g * np.cos(q[0] + q[1]),
    ])

"""Reference of Section 4: y_d = A sin(2 pi f t) and its first three derivatives.

The jerk y_d''' is needed by tau_pd' in the continuous loop (paper-notes point 7).
"""
import casadi as ca


def reference(t, amplitude, frequency_hz):
    w = 2 * ca.pi * frequency_hz
    s, c = ca.sin(w * t), ca.cos(w * t)
    return ca.vertcat(amplitude * s, amplitude * w * c,
                      -amplitude * w**2 * s, -amplitude * w**3 * c)

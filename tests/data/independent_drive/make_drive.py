"""An independent drive simulator (not nanocal's): m x'' = kf u - c v - Fc tanh(v/vs) - q v|v| + F0, PD loop."""
import numpy as np, sys, json
def run(m, c, kf, Fc, F0, q, kp, kd, T_total, seed, dither, vs=1e-4, fs=1000.0, sub=20):
    rng = np.random.default_rng(seed)
    n = int(T_total * fs); T = 1 / fs; h = T / sub
    # reference: s-curve moves between random targets in [0, 0.15] m
    ref = np.zeros(n); t0 = 0; x_prev_target = 0.0
    k = int(0.5 * fs)
    while k < n:
        tgt = rng.uniform(0, 0.15); dur = int(rng.uniform(0.6, 1.4) * fs); dwell = int(rng.uniform(0.3, 1.0) * fs)
        s = np.arange(min(dur, n - k)) / dur
        ref[k:k + s.size] = x_prev_target + (tgt - x_prev_target) * (10 * s**3 - 15 * s**4 + 6 * s**5)
        ref[k + s.size:] = tgt
        x_prev_target = tgt; k += dur + dwell
    lf = np.convolve(rng.normal(0, 1, n), np.ones(200) / 200, "same"); lf /= np.std(lf)
    hf = rng.normal(0, 1, n)
    d = dither * (0.5 * lf + 0.5 * hf)
    def acc(x, v, u):
        return (kf * u - c * v - Fc * np.tanh(v / vs) - q * v * abs(v) + F0) / m
    x = v = 0.0; y_prev = 0.0
    X = np.zeros(n); U = np.zeros(n)
    for i in range(n):
        y = x + rng.normal(0, 1e-8); y = np.round(y / 5e-9) * 5e-9
        X[i] = y
        u = kp * (ref[i] - y) - kd * (y - y_prev) / T + d[i]
        u = float(np.clip(u, -10, 10)); U[i] = u; y_prev = y
        for _ in range(sub):
            k1v = acc(x, v, u); k1x = v
            k2v = acc(x + h/2*k1x, v + h/2*k1v, u); k2x = v + h/2*k1v
            k3v = acc(x + h/2*k2x, v + h/2*k2v, u); k3x = v + h/2*k2v
            k4v = acc(x + h*k3x, v + h*k3v, u); k4x = v + h*k3v
            x += h/6*(k1x+2*k2x+2*k3x+k4x); v += h/6*(k1v+2*k2v+2*k3v+k4v)
    t = np.arange(n) / fs
    return t, ref, X, U
if __name__ == "__main__":
    p = json.loads(sys.argv[1]); out = sys.argv[2]
    t, r, x, u = run(**p)
    import pandas as pd
    pd.DataFrame({"time_s": t, "reference_m": r, "position_m": x, "voltage_V": u}).to_csv(out, index=False, float_format="%.10g")

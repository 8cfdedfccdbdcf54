#!/usr/bin/env python3
"""curio against NumPy/SciPy on the same problems, in one command.

    python3 bench/python/side_by_side.py [--curio-example PATH] [--curio PATH] [--e2e-iterations N]

1. Runs the curio example `side_by_side` (built with
   `cargo build --release -p curio-learner --no-default-features --example side_by_side`),
   which writes the REPS dual of the criterion bench (N = 420, 26 RBF
   features, eps = 0.5) and the EM data (420 and 10 000 samples of 27
   dimensions) to a directory and times curio on them.
2. Solves the same dual with SciPy's L-BFGS-B and fits the same data with a
   vectorised NumPy weighted EM (10 components, 10 iterations).
3. End to end: one trial of the README preset (reaching-reps: 200
   iterations x 20 episodes, newest 400 samples, the dual, a 10-component
   mixture over (context, 25 DMP weights)) with `curio run --trials 1`
   against a Python loop of the same budget (SciPy dual, NumPy EM, NumPy
   reaching episodes: 5 DMPs x 100 steps and the arm's kinematics).

Prints a Markdown table with the machine's load (`uptime`) before and after.
"""

import argparse
import json
import os
import subprocess
import tempfile
import time

# Single-threaded BLAS, as curio's single-threaded columns (on a 2-core
# machine a second BLAS thread made the EM 8x slower under load).
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402
from scipy.linalg import solve_triangular  # noqa: E402
from scipy.special import logsumexp  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def median_time(f, runs):
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return sorted(times)[runs // 2]


# --- REPS dual --------------------------------------------------------------

def reps_dual(phi, returns, eps, base=None):
    """min over (eta > 0, theta) of eta eps + theta^T phi_hat + eta log sum q exp((R - theta^T phi)/eta)."""
    n, d = phi.shape
    q = np.full(n, 1.0 / n) if base is None else base / base.sum()
    phi_hat = q @ phi
    scale = max(np.std(returns), 1e-12)
    r = returns / scale

    def g(x):
        eta, theta = x[0], x[1:]
        a = (r - phi @ theta) / eta
        m = a.max()
        e = q * np.exp(a - m)
        z = e.sum()
        p = e / z
        value = eta * eps + theta @ phi_hat + eta * (m + np.log(z))
        grad_eta = eps + m + np.log(z) - p @ a
        grad_theta = phi_hat - p @ phi
        return value, np.concatenate([[grad_eta], grad_theta])

    x0 = np.concatenate([[1.0], np.zeros(d)])
    # SciPy's default tolerances; the accuracy reached is reported.
    res = minimize(g, x0, jac=True, method="L-BFGS-B", bounds=[(1e-8, None)] + [(None, None)] * d,
                   options={"maxiter": 15000})
    eta, theta = res.x[0], res.x[1:]
    a = (r - phi @ theta) / eta
    p = q * np.exp(a - a.max())
    p /= p.sum()
    kl = float(np.sum(p * np.log(np.maximum(p, 1e-300) / q)))
    feature_error = float(np.max(np.abs(p @ phi - phi_hat)))
    return p, kl, feature_error, res.nit


# --- weighted EM ------------------------------------------------------------

def weighted_em(x, w, k=10, iterations=10, lam=1e-6, rng=None):
    """The thesis' weighted EM, vectorised: k-means++ start, then E/M steps."""
    rng = np.random.default_rng(0) if rng is None else rng
    n, d = x.shape
    w = w / w.sum()
    centres = [rng.choice(n, p=w)]
    dist2 = np.sum((x - x[centres[0]]) ** 2, axis=1)
    for _ in range(1, k):
        s = w * dist2
        c = rng.choice(n, p=s / s.sum() if s.sum() > 0 else w)
        centres.append(c)
        dist2 = np.minimum(dist2, np.sum((x - x[c]) ** 2, axis=1))
    mean = w @ x
    xc = x - mean
    cov = (xc * w[:, None]).T @ xc + lam * np.eye(d)
    means = x[centres].copy()
    covs = np.repeat(cov[None], k, axis=0)
    pis = np.full(k, 1.0 / k)
    for it in range(iterations + 1):
        logr = np.empty((n, k))
        for c in range(k):
            l = np.linalg.cholesky(covs[c])
            z = solve_triangular(l, (x - means[c]).T, lower=True)
            logr[:, c] = np.log(pis[c]) - np.log(np.diag(l)).sum() - 0.5 * d * np.log(2 * np.pi) - 0.5 * np.sum(z * z, axis=0)
        lse = logsumexp(logr, axis=1)
        resp = np.exp(logr - lse[:, None])
        if it == iterations:
            break
        v = resp * w[:, None]
        nk = v.sum(axis=0)
        keep = nk > 1e-12  # components without weight are removed
        v, nk = v[:, keep], nk[keep]
        k = len(nk)
        covs = covs[keep]
        means = (v.T @ x) / nk[:, None]
        for c in range(k):
            xc = x - means[c]
            covs[c] = ((xc * v[:, c:c + 1]).T @ xc + lam * np.eye(d)) / nk[c]
        pis = nk / nk.sum()
    return pis, means, covs


# --- reaching episodes (NumPy) ----------------------------------------------

class Reaching:
    """5 DMPs x 100 steps with 5 Gaussian basis functions each, the planar
    5-link arm's forward kinematics, reward -|ee - goal|^2 - 1e-3 |a|^2."""

    def __init__(self, links=5, basis=5, steps=100):
        self.links, self.basis, self.steps = links, basis, steps
        self.dt = 1.0 / steps
        self.alpha, self.beta, self.alpha_z = 25.0, 6.25, 3.0
        t = np.arange(steps) * self.dt
        self.phase = np.exp(-self.alpha_z * t)
        centres = np.exp(-self.alpha_z * np.linspace(0, 1, basis))
        widths = 1.0 / np.diff(centres, append=centres[-1] * 0.5) ** 2
        psi = np.exp(-widths * (self.phase[:, None] - centres) ** 2)
        self.basis_rows = psi * self.phase[:, None] / psi.sum(axis=1, keepdims=True)

    def final_angles(self, action):
        wgt = action.reshape(self.links, self.basis)
        forcing = self.basis_rows @ wgt.T  # steps x links
        y = np.zeros(self.links)
        v = np.zeros(self.links)
        for step in range(self.steps):
            a = self.alpha * (self.beta * (0.0 - y) - v) + forcing[step]
            v = v + a * self.dt
            y = y + v * self.dt
        return y

    def reward(self, context, action):
        theta = np.cumsum(self.final_angles(action))
        ee = np.array([np.cos(theta).sum(), np.sin(theta).sum()])
        return -float(np.sum((ee - context) ** 2)) - 1e-3 * float(action @ action)


def rbf_features(contexts, lo=(0.0, -3.0), hi=(3.0, 3.0), grid=(5, 5), width=1.0):
    gx = np.linspace(lo[0], hi[0], grid[0])
    gy = np.linspace(lo[1], hi[1], grid[1])
    centres = np.array([(a, b) for a in gx for b in gy])
    d2 = ((contexts[:, None, :] - centres[None]) ** 2).sum(axis=2)
    return np.hstack([np.exp(-d2 / (2 * width ** 2)), np.ones((len(contexts), 1))])


def python_loop(iterations, episodes=20, keep=400, epsilon=0.8, seed=1):
    """One trial of reaching-reps in NumPy/SciPy."""
    rng = np.random.default_rng(seed)
    env = Reaching()
    ds, da = 2, 25
    s_all = np.empty((0, ds))
    a_all = np.empty((0, da))
    r_all = np.empty(0)
    gmm = None
    for _ in range(iterations):
        contexts = np.column_stack([rng.uniform(0, 3, episodes), rng.uniform(-3, 3, episodes)])
        actions = np.empty((episodes, da))
        for e in range(episodes):
            if gmm is None:
                actions[e] = rng.normal(0.0, 0.3, da)
                continue
            pis, means, covs = gmm
            s = contexts[e]
            logb = np.empty(len(pis))
            for c in range(len(pis)):
                sss = covs[c][:ds, :ds]
                diff = s - means[c][:ds]
                ls = np.linalg.cholesky(sss)
                z = solve_triangular(ls, diff, lower=True)
                logb[c] = np.log(pis[c]) - np.log(np.diag(ls)).sum() - 0.5 * z @ z
            beta = np.exp(logb - logsumexp(logb))
            c = rng.choice(len(pis), p=beta / beta.sum())
            sss, ssa, saa = covs[c][:ds, :ds], covs[c][:ds, ds:], covs[c][ds:, ds:]
            gain = np.linalg.solve(sss, ssa).T
            mu = means[c][ds:] + gain @ (s - means[c][:ds])
            cond = saa - gain @ ssa
            actions[e] = mu + np.linalg.cholesky(cond + 1e-12 * np.eye(da)) @ rng.normal(size=da)
        rewards = np.array([env.reward(contexts[e], actions[e]) for e in range(episodes)])
        s_all = np.vstack([s_all, contexts])[-keep:]
        a_all = np.vstack([a_all, actions])[-keep:]
        r_all = np.concatenate([r_all, rewards])[-keep:]
        p, _, _, _ = reps_dual(rbf_features(s_all), r_all, epsilon)
        gmm = weighted_em(np.hstack([s_all, a_all]), p, rng=rng)
    return float(np.mean(r_all[-episodes:]))


def uptime():
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--curio-example", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")), "release/examples/side_by_side"))
    ap.add_argument("--curio", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")), "release/curio"))
    ap.add_argument("--e2e-iterations", type=int, default=200)
    args = ap.parse_args()
    rows = []
    load_before = uptime()
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([args.curio_example, tmp], capture_output=True, text=True, check=True).stdout
        curio = json.loads(out)
        phi = np.loadtxt(os.path.join(tmp, "dual_features.csv"), delimiter=",")
        returns = np.loadtxt(os.path.join(tmp, "dual_returns.csv"), delimiter=",")
        eps = curio["dual"]["epsilon"]
        _, kl, ferr, nit = reps_dual(phi, returns, eps)
        t = median_time(lambda: reps_dual(phi, returns, eps), 21)
        d = curio["dual"]
        rows.append((f"REPS dual, N = 420, 26 RBF, eps = {eps}",
                     f"{d['solve_s'] * 1e3:.3f} ms (|KL-eps| {d['kl_error']:.0e}, feature error {d['feature_error']:.0e})",
                     f"{t * 1e3:.2f} ms (L-BFGS-B, {nit} it., |KL-eps| {abs(kl - eps):.0e}, feature error {ferr:.0e})",
                     t / d["solve_s"]))
        for em in curio["em"]:
            n = em["n"]
            x = np.loadtxt(os.path.join(tmp, f"em_data_{n}.csv"), delimiter=",")
            w = np.loadtxt(os.path.join(tmp, f"em_weights_{n}.csv"), delimiter=",")
            runs = 7 if n <= 1000 else 3
            t = median_time(lambda: weighted_em(x, w), runs)
            rows.append((f"weighted EM, K = 10, 10 it., N = {n}, D = 27",
                         f"{em['fit_s'] * 1e3:.2f} ms (2 threads: {em['fit_2_threads_s'] * 1e3:.2f} ms)",
                         f"{t * 1e3:.2f} ms", t / em["fit_s"]))
    preset = os.path.join(ROOT, "deploy/experiments/reaching-reps.toml")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run([args.curio, "run", preset, "--trials", "1", "--iterations", str(args.e2e_iterations),
                        "--threads", "1", "--quiet", "--out", os.path.join(tmp, "run")],
                       check=True, capture_output=True)
        curio_s = time.perf_counter() - t
        summary = json.load(open(os.path.join(tmp, "run", "summary.json")))
    t = time.perf_counter()
    final = python_loop(args.e2e_iterations)
    python_s = time.perf_counter() - t
    rows.append((f"reaching-reps, 1 trial x {args.e2e_iterations} it. x 20 episodes, 1 thread",
                 f"{curio_s:.2f} s (final eval reward {summary['final_eval_reward_mean']:.2f})",
                 f"{python_s:.2f} s (last train reward {final:.2f})", python_s / curio_s))
    print(f"load before: {load_before}")
    print(f"load after:  {uptime()}")
    print()
    print("| what | curio | NumPy/SciPy | ratio |")
    print("| --- | ---: | ---: | ---: |")
    for what, c, p, ratio in rows:
        print(f"| {what} | {c} | {p} | {ratio:.1f}x |")


if __name__ == "__main__":
    main()

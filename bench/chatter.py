"""Where the chatter of the demo chain's w comes from: the robust law (12) re-evaluated on a run.

    python -m bench.chatter [--robot 5] [--from 30] [--to 40] [--out runs/chatter.png]

paper-c-chain5 runs in process; then, at every step k, the robust terminal law of each
follower is evaluated on what it would see there (its leader's and its own pose at k, its v
applied at k-1, its error at k-1), unsaturated, and its w split into the terms of (12): with
g fixed, w_j is linear in the right-hand side h v_j^2 - 2 K e' - K^2 e - beta1 tanh(e / eps),
so each term's share of w is exact. Printed per follower, over the steps in terminal mode: how
often the law's w lies outside U (|w| > w_max), how often it changes sign from one step to the
next, and the median size of each term's share; the figure shows one episode of one robot: the
law's w against U and the w applied, and the polar errors e = [l^d - l, eta^d - eta] it sees.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import casadi as ca
import numpy as np

from agents.geometry import polar_error, separation_bearing, wrap
from agents.robust import error_dynamics
from launch.analysis.runner import run_in_process
from protocol.scenario import load

SCENARIO = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "paper-c-chain5.toml"
TERMS = ("h v^2", "-2 K e'", "-K^2 e", "-beta1 tanh(e/eps)")


def law_terms(params, dt: float):
    """A CasADi function (q_i, q_j, v_prev, e_prev, setpoint) -> (w from each term of (12), e, e')."""
    q_i, q_j, setpoint = ca.SX.sym("q_i", 3), ca.SX.sym("q_j", 3), ca.SX.sym("sp", 2)
    v_prev, e_prev = ca.SX.sym("v"), ca.SX.sym("e_prev", 2)
    l_ij, eta_ij = separation_bearing(q_i, q_j)
    e = ca.vertcat(*polar_error(q_i, q_j, (setpoint[0], setpoint[1])))
    de = e - e_prev
    e_dot = ca.vertcat(de[0], wrap(de[1])) / dt
    g, h = error_dynamics(eta_ij + q_i[2] - q_j[2], l_ij, v_prev)
    k = ca.DM([params.k1, params.k2])
    rhs = [ca.vertcat(*h) * v_prev * v_prev, -2.0 * k * e_dot, -k * k * e,
           -params.beta1 * ca.tanh(e / ca.DM(params.boundary_layer))]
    det = g[0][0] * g[1][1] - g[0][1] * g[1][0]
    w = ca.vertcat(*[(g[0][0] * r[1] - g[1][0] * r[0]) / det for r in rhs])
    return ca.Function("robust_terms", [q_i, q_j, v_prev, e_prev, setpoint], [w, e, e_dot])


def evaluate(scenario, record, rid: str) -> dict:
    """Per step k >= 1 of follower rid: each term's w, the law's w (their sum), e, e'."""
    robot = scenario.robot(rid)
    f = law_terms(robot.robust, scenario.dt)
    ids = record.robot_ids
    i, j = ids.index(robot.leader), ids.index(rid)
    setpoint = np.array(robot.setpoint.polar)
    rows = {"terms": [], "e": [], "e_dot": []}
    for k in range(1, record.steps):
        e_prev = polar_error(record.poses[k - 1, i], record.poses[k - 1, j], tuple(setpoint))
        w, e, e_dot = f(record.poses[k, i], record.poses[k, j], record.inputs[k - 1, j, 0], np.array(e_prev), setpoint)
        rows["terms"].append(np.array(w).ravel())
        rows["e"].append(np.array(e).ravel())
        rows["e_dot"].append(np.array(e_dot).ravel())
    out = {key: np.array(value) for key, value in rows.items()}
    out["w_law"] = out["terms"].sum(axis=1)
    out["k"] = np.arange(1, record.steps)
    return out


def report(scenario, record) -> None:
    w_max = scenario.robots[1].limits.w_max
    print(f"{'robot':>5} {'terminal steps':>14} {'law w outside U':>15} {'law w sign flips':>16}   median |w| of each term: "
          + ", ".join(TERMS))
    for robot in scenario.robots:
        if robot.controller != "dual-mode" or robot.terminal != "robust":
            continue
        n = record.robot_ids.index(robot.id)
        data = evaluate(scenario, record, robot.id)
        terminal = np.array([record.modes[k][n] == "terminal" for k in data["k"]])
        w = data["w_law"][terminal]
        flips = int(np.sum(w[1:] * w[:-1] < 0))
        shares = np.median(np.abs(data["terms"][terminal]), axis=0)
        print(f"{robot.id:>5} {terminal.sum():>14} {int(np.sum(np.abs(w) > w_max)):>15} {flips:>16}   "
              + ", ".join(f"{x:.3f}" for x in shares))


def picture(scenario, record, rid: str, t0: float, t1: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = evaluate(scenario, record, rid)
    n, dt = record.robot_ids.index(rid), scenario.dt
    window = (data["k"] * dt >= t0) & (data["k"] * dt <= t1)
    t, k = data["k"][window] * dt, data["k"][window]
    limits = scenario.robot(rid).limits
    figure, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axes[0].step(t, np.clip(data["w_law"][window], -1.5, 1.5), where="post", label="the law's w (unsaturated, clipped to +-1.5)")
    axes[0].step(t, record.inputs[k, n, 1], where="post", label="w applied")
    for bound in (limits.w_min, limits.w_max):
        axes[0].axhline(bound, color="grey", linestyle="--", linewidth=0.8)
    terminal = np.array([record.modes[s][n] == "terminal" for s in k])
    axes[0].plot(t[terminal], np.full(terminal.sum(), limits.w_max * 1.2), "g|", label="terminal mode")
    axes[0].set_ylabel("w (rad per time unit)")
    axes[0].legend(fontsize=8, loc="lower left")
    for m, name in enumerate(TERMS):
        axes[1].step(t, np.clip(data["terms"][window, m], -1.5, 1.5), where="post", label=name)
    axes[1].set_ylabel("w of each term of (12)")
    axes[1].legend(fontsize=8, ncol=2, loc="lower left")
    axes[2].plot(t, data["e"][window, 0], label="e_l = l^d - l")
    axes[2].plot(t, 10 * data["e"][window, 1], label="10 e_eta (rad)")
    axes[2].set_ylabel("error the law sees")
    axes[2].set_xlabel("t")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{scenario.name}: robot {rid}'s robust terminal law (12) at dt = {dt:g}, t = {t0:g}-{t1:g}")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="5")
    parser.add_argument("--from", dest="t0", type=float, default=30.0)
    parser.add_argument("--to", dest="t1", type=float, default=40.0)
    parser.add_argument("--out", type=Path, default=Path("runs") / "chatter.png")
    args = parser.parse_args(argv)
    scenario = load(SCENARIO)
    record = run_in_process(scenario)
    report(scenario, record)
    picture(scenario, record, args.robot, args.t0, args.t1, args.out)
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where the chatter of w comes from: the terminal laws re-evaluated on a run, unsaturated.

    make bench-chatter    (python -m bench.chatter [--robot 5] [--from 30] [--to 40] [--out runs/chatter.png])

paper-c-chain5 with the paper's robust law as terminal law (`PAPER`: its ball X_f and the
invariance constraints it needs) and wedge7-sbc (SBC law) run in process; then, at every step k,
each follower's terminal law is evaluated on what it would see there, unsaturated, and its w
split exactly into the terms of its equation:
- the robust law (12), on the leader's and its own pose at k, its v applied at k-1 and its
  error at k-1: with g fixed, w_j is linear in the right-hand side
  h v_j^2 - 2 K e' - K^2 e - beta1 tanh(e / eps);
- the SBC law (10), on the poses at k and the leader's transmitted input u_hat_i(k; k):
  w_j = (s sin(gamma) + l b cos(gamma) + l w_i cos(gamma) + v_i sin(theta_i - theta_j)) / d,
  s = k1 (l^d - l), b = k2 (eta^d - eta), a sum of four terms.
Printed per follower, over the steps in terminal mode: how often the law's w lies outside U
(|w| > w_max), how often it changes sign from one step to the next, and the median size of
each term's share; then each follower's w jumps by the modes of the two steps they join
(inside a law, or a switch). The figure shows one episode of one robot of paper-c-chain5: the
law's w against U and the w applied, each term's share, and the polar errors it sees.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import casadi as ca
import numpy as np

from agents.factory import terminal_law
from agents.geometry import polar_error, separation_bearing, wrap
from agents.robust import error_dynamics
from agents.sbc import offset_point
from launch.analysis.runner import run_in_process
from launch.analysis.smoothness import jump_steps
from protocol.scenario import load

SCENARIO = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "paper-c-chain5.toml"
TERMS = ("h v^2", "-2 K e'", "-K^2 e", "-beta1 tanh(e/eps)")
SBC_TERMS = ("k1 e_l sin(g)/d", "k2 e_eta l cos(g)/d", "l w_i cos(g)/d", "v_i sin(dtheta)/d")
SBC_SCENARIO = SCENARIO.parent / "wedge7-sbc.toml"
PAPER = ['defaults.mpc.terminal="robust"', "defaults.mpc.invariance_steps=10", "defaults.limits.dw=inf"]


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


def sbc_terms(params):
    """A CasADi function (q_i, q_j, u_i, setpoint) -> the four terms of the SBC law's w (10)."""
    q_i, q_j, u_i, setpoint = ca.SX.sym("q_i", 3), ca.SX.sym("q_j", 3), ca.SX.sym("u_i", 2), ca.SX.sym("sp", 2)
    d = params.d
    l_ij, eta_ij = separation_bearing(q_i, offset_point(q_j, d))
    gamma = eta_ij + q_i[2] - q_j[2]
    terms = [params.k1 * (setpoint[0] - l_ij) * ca.sin(gamma) / d,
             l_ij * params.k2 * wrap(setpoint[1] - eta_ij) * ca.cos(gamma) / d,
             l_ij * u_i[1] * ca.cos(gamma) / d, u_i[0] * ca.sin(q_i[2] - q_j[2]) / d]
    return ca.Function("sbc_terms", [q_i, q_j, u_i, setpoint], [ca.vertcat(*terms)])


def evaluate_sbc(scenario, record, rid: str) -> dict:
    """Per step k >= 1 of SBC follower rid: each term's w and the law's w (their sum)."""
    robot = scenario.robot(rid)
    law = terminal_law(robot, scenario.dt)
    f = sbc_terms(robot.sbc)
    ids = record.robot_ids
    i, j = ids.index(robot.leader), ids.index(rid)
    terms = [np.array(f(record.poses[k, i], record.poses[k, j], record.plans[k - 1][i][0], law.setpoint)).ravel()
             for k in range(1, record.steps)]
    out = {"terms": np.array(terms), "k": np.arange(1, record.steps)}
    out["w_law"] = out["terms"].sum(axis=1)
    return out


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


def report(scenario, record, law: str) -> None:
    w_max = scenario.robots[1].limits.w_max
    print(f"{scenario.name}, the {law} law: {'robot':>5} {'terminal steps':>14} {'law w outside U':>15} {'law w sign flips':>16}"
          "   median |w| of each term: " + ", ".join(TERMS if law == "robust" else SBC_TERMS))
    for robot in scenario.robots:
        if robot.controller != "dual-mode" or robot.terminal != law:
            continue
        n = record.robot_ids.index(robot.id)
        data = (evaluate if law == "robust" else evaluate_sbc)(scenario, record, robot.id)
        terminal = np.array([record.modes[k][n] == "terminal" for k in data["k"]])
        w = data["w_law"][terminal]
        flips = int(np.sum(w[1:] * w[:-1] < 0))
        shares = np.median(np.abs(data["terms"][terminal]), axis=0)
        print(f"{'':>{len(scenario.name) + len(law) + 10}}{robot.id:>5} {terminal.sum():>14} {int(np.sum(np.abs(w) > w_max)):>15} {flips:>16}   "
              + ", ".join(f"{x:.3f}" for x in shares))


def jumps_by_mode(scenario, record) -> None:
    """Each follower's w jumps by the modes of the two steps they join: within a law, or a switch."""
    for n, rid in enumerate(record.robot_ids):
        robot = scenario.robot(rid)
        if robot.leader is None:
            continue
        kinds: dict[str, int] = {}
        for k in jump_steps(record.inputs[:, n, 1], robot.limits):
            before, after = record.modes[k - 1][n], record.modes[k][n]
            kind = f"within {after}" if before == after else f"{before} -> {after}"
            kinds[kind] = kinds.get(kind, 0) + 1
        print(f"  robot {rid}: {sum(kinds.values())} w jumps: " + ", ".join(f"{kind} {n}" for kind, n in sorted(kinds.items())))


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
    scenario = load(SCENARIO, PAPER)
    record = run_in_process(scenario)
    report(scenario, record, "robust")
    jumps_by_mode(scenario, record)
    sbc = load(SBC_SCENARIO)
    sbc_record = run_in_process(sbc)
    report(sbc, sbc_record, "sbc")
    jumps_by_mode(sbc, sbc_record)
    picture(scenario, record, args.robot, args.t0, args.t1, args.out)
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Figures from the JSON files of `bench/peers.py` and `bench/scaling.py`.

    python bench/plots.py --peers bench/results/peers-problem-49-7776-pre.json \
                          --scaling bench/results/scaling.json [more.json] --out bench/figures

writes ``cost-vs-time-<problem>.png`` (each solver's cost against seconds on one problem: lines
for the solvers with per-iteration traces, jaxba and Ceres, a marker at the end of every other
solver) and ``time-per-iteration.png`` (seconds per LM iteration against the number of
observations, jaxba against Ceres' two Schur solvers, log-log). Needs matplotlib (the
``notebooks`` extra).
"""

import argparse
import json
from pathlib import Path

STYLE = {
    "jaxba": dict(color="C0", marker="o"),
    "jaxba-pcg": dict(color="C0", marker="s", linestyle="--"),
    "ceres-cpp-sparse": dict(color="C3", marker="o"),
    "ceres-cpp-iterative": dict(color="C3", marker="s", linestyle="--"),
    "pycolmap-sparse": dict(color="C1", marker="^"),
    "pycolmap-iterative": dict(color="C1", marker="v"),
    "scipy-trf": dict(color="C2", marker="D"),
    "gtsam-lm-diag": dict(color="C4", marker="P"),
}


def cost_vs_time(report, out_dir, plt):
    rows = [r for r in report["rows"] if "skipped" not in r]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        style = STYLE.get(r["solver"], {})
        if r.get("trace"):
            seconds = [max(step[0], 1e-3) for step in r["trace"]]
            costs = [step[1] for step in r["trace"]]
            # A rejected step leaves the cost where it was: draw the best cost so far.
            best = [min(costs[: i + 1]) for i in range(len(costs))]
            ax.step(seconds, best, where="post", label=f"{r['solver']} ({r['iterations']} it)",
                    color=style.get("color"), linestyle=style.get("linestyle", "-"))
        else:
            ax.plot([r["solve_s"]], [r["bal_cost"]], linestyle="none", markersize=8,
                    label=f"{r['solver']} (end)", color=style.get("color"), marker=style.get("marker", "o"))
    if "time_to_target_s" in next((r for r in rows if r.get("trace")), {}):
        ceres = [r["bal_cost"] for r in rows if r["solver"].startswith("ceres-cpp")]
        if ceres:
            ax.axhline(min(ceres) * 1.001, color="grey", linewidth=0.8, linestyle=":",
                       label="Ceres' best final cost + 0.1 %")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds (solve only; jaxba warm)")
    ax.set_ylabel("cost ½Σ‖r‖² (BAL)")
    ax.set_title(f"{report['problem']}: {report['cameras']} cameras, {report['observations']} observations "
                 f"(CPU, {report['cpu_count']} cores)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    path = Path(out_dir) / f"cost-vs-time-{report['problem']}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def time_per_iteration(rows, out_dir, plt):
    fig, ax = plt.subplots(figsize=(6, 4.5))
    obs = [r["observations"] for r in rows]
    ax.plot(obs, [r["warm_s"] / max(r["iterations"], 1) for r in rows], "o-", color="C0",
            label=f"jaxba ({', '.join(sorted({r['linear_solver'] for r in rows}))})")
    for key, label, style in (("ceres_sparse_schur", "Ceres SPARSE_SCHUR", "o-"),
                              ("ceres_iterative_schur", "Ceres ITERATIVE_SCHUR", "s--")):
        points = [(r["observations"], r[key]["solve_seconds"] / max(r[key]["iterations"], 1))
                  for r in rows if key in r]
        if points:
            ax.plot(*zip(*points), style, color="C3", label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("observations")
    ax.set_ylabel("seconds per LM iteration")
    ax.set_title("synthetic BAL-like problems (bench/scaling.py), CPU float64", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    path = Path(out_dir) / "time-per-iteration.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def summary_table(reports):
    """One markdown row per problem from `bench/peers.py` JSON files: jaxba against the fastest
    Ceres C++ row and SciPy, warm and with compilation, to Ceres' cost + 0.1 %, and memory."""
    lines = [
        "| problem | obs | jaxba solver | jaxba final / Ceres best final | jaxba s | fastest Ceres s (row) | "
        "jaxba / Ceres | to target: jaxba / Ceres | compile s (cached) | (jaxba + compile) / Ceres | "
        "(jaxba + cached compile) / Ceres | SciPy / jaxba | peak RSS jaxba / Ceres MiB |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for report in reports:
        rows = {r["solver"]: r for r in report["rows"] if "skipped" not in r}
        jaxba = rows.get("jaxba")
        ceres = [r for name, r in rows.items() if name.startswith("ceres-cpp")]
        if jaxba is None or not ceres:
            continue
        fastest = min(ceres, key=lambda r: r["solve_s"])
        best_final = min(r["bal_cost"] for r in ceres)
        scipy = rows.get("scipy-trf")
        to_target = jaxba.get("time_to_target_ratio")
        cached = jaxba.get("cached_compile_s", float("nan"))
        scipy_ratio = "" if scipy is None else f"{scipy['solve_s'] / jaxba['solve_s']:.0f}"
        lines.append(
            f"| {report['problem']} | {report['observations']} | {jaxba['linear_solver'].split('(')[0]} | "
            f"{jaxba['bal_cost'] / best_final:.7f} | {jaxba['solve_s']:.3f} | "
            f"{fastest['solve_s']:.3f} ({fastest['solver'].removeprefix('ceres-cpp-')}) | "
            f"{jaxba['solve_s'] / fastest['solve_s']:.2f} | "
            f"{'' if to_target is None else f'{to_target:.2f}'} | {jaxba['compile_s']:.2f} ({cached:.2f}) | "
            f"{(jaxba['solve_s'] + jaxba['compile_s']) / fastest['solve_s']:.1f} | "
            f"{(jaxba['solve_s'] + cached) / fastest['solve_s']:.1f} | "
            f"{scipy_ratio} | "
            f"{jaxba['peak_rss_mib']:.0f} / {fastest['peak_rss_mib']:.0f} |"
        )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--peers", nargs="*", default=[], help="JSON files written by bench/peers.py --json")
    parser.add_argument("--scaling", nargs="*", default=[],
                        help="JSON files written by bench/scaling.py --json (their rows are joined)")
    parser.add_argument("--out", default="bench/figures", help="directory for the PNG files")
    parser.add_argument("--plot-problems", nargs="*", default=[],
                        help="draw cost against time only for these problems (default: every --peers file)")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    reports = [json.loads(Path(name).read_text()) for name in args.peers]
    for report in reports:
        if report["problem"] in args.plot_problems or not args.plot_problems:
            print("wrote", cost_vs_time(report, out, plt))
    if reports:
        print(summary_table(reports))
    if args.scaling:
        rows = [row for name in args.scaling for row in json.loads(Path(name).read_text())]
        rows.sort(key=lambda row: row["observations"])
        print("wrote", time_per_iteration(rows, out, plt))


if __name__ == "__main__":
    main()

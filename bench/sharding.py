"""A problem split over devices (`jaxba.shard`): the balance of the partition, what the compiled
program communicates, and the sharded solve against the unsharded one, on emulated CPU devices
or on the GPUs that are there.

    python bench/sharding.py                                  # shipped BAL problem, 4 emulated devices
    python bench/sharding.py problem-16-22106-pre coke-scene2mesh --devices 2 4 8
    python bench/sharding.py --synthetic 1e6 --devices 2 4    # a synthetic BAL-like problem
    python bench/sharding.py --gpu                            # the visible GPUs, 1, 2, ... of them

Per problem and device count: the observations per shard (largest over mean: the balance), the
padded sizes, the collectives of the compiled solve (every all-reduce in XLA's optimised program
with its bytes; the one in the PCG loop is the reduced-camera product, once per PCG iteration),
and the final cost, iterations and seconds of the sharded and the unsharded solve (10
iterations, SchurPCG and the automatic solver). On emulated devices (``--xla_force_host_platform
_device_count``) the shards share this machine's cores: the seconds say what sharding costs,
not what it gains. Each device count runs in a process of its own (the count is fixed when jax
starts).
"""

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SHIPPED = ROOT / "data" / "problem-49-7776-pre.txt.bz2"
ITERATIONS = 10
DTYPE_BYTES = {"f64": 8, "f32": 4, "s32": 4, "pred": 1, "s64": 8, "u32": 4}


def load(name, synthetic):
    import jaxba

    if synthetic:
        n = int(float(name))
        data, _ = jaxba.synthetic.bal_scene(seed=0, num_cameras=max(50, n // 20_000), num_points=n // 7)
        return jaxba.bal.to_problem(data)
    if (SHARED / "colmap" / name).is_dir():
        rec = jaxba.colmap.read(SHARED / "colmap" / name)
        problem, params, _ = jaxba.colmap.to_problem(rec, refine_principal_point=False)
        return problem, params
    for path in (SHARED / "bal" / f"{name}.txt.bz2", SHARED / "bal" / f"{name}.txt", ROOT / "data" / f"{name}.txt.bz2",
                 Path(name)):
        if path.exists():
            return jaxba.bal.load(path)
    raise SystemExit(f"no problem {name!r} in {SHARED}/bal, {SHARED}/colmap or data/")


def collectives(compiled_text):
    """``[(op, shape, bytes)]`` of the all-reduce / all-gather / collective-permute ops."""
    found = []
    for line in compiled_text.splitlines():
        line = re.sub(r"/\*.*?\*/", "", line)  # XLA numbers long tuples: /*index=5*/
        m = re.search(r"=\s*(\(?[a-z0-9]+\[[^=]*?)\s+(all-reduce|all-gather|collective-permute|reduce-scatter)\(", line)
        if not m:
            continue
        total = 0
        for dtype, dims in re.findall(r"([a-z]+\d*)\[([\d,]*)\]", m.group(1)):
            size = 1
            for d in filter(None, dims.split(",")):
                size *= int(d)
            total += size * DTYPE_BYTES.get(dtype, 8)
        found.append((m.group(2), m.group(1), total))
    return found


def child(names, synthetic, devices, gpu):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxba

    rows = []
    for name in names:
        problem, params = load(name, synthetic)
        mesh = jax.sharding.Mesh(jax.devices()[:devices], ("points",))
        sharded = jaxba.shard(problem, mesh)
        for label, linear_solver in (("auto", None), ("pcg", jaxba.SchurPCG())):
            solver = jaxba.LevenbergMarquardt(max_iterations=ITERATIONS, function_tolerance=0.0, gradient_tolerance=0.0,
                                              parameter_tolerance=0.0, linear_solver=linear_solver)
            row = dict(problem=name, devices=devices, solver=label, observations=problem.num_observations,
                       shard_observations=list(sharded.observation_counts), balance=sharded.balance,
                       points_per_shard=sharded.points_per_shard)
            for kind, target in (("sharded", sharded), ("single", problem)):
                solve = jax.jit(lambda p, x: jaxba.solve(p, x, solver))
                t0 = time.perf_counter()
                compiled = solve.lower(target, params).compile()
                compile_s = time.perf_counter() - t0
                if kind == "sharded":
                    row["collectives"] = collectives(compiled.as_text())
                with jaxba.limit_blas_threads():
                    jax.block_until_ready(compiled(target, params))
                    t0 = time.perf_counter()
                    solution = jax.block_until_ready(compiled(target, params))
                    seconds = time.perf_counter() - t0
                row[kind] = dict(final_cost=float(solution.final_cost), iterations=int(solution.iterations),
                                 pcg=int(solution.stats.linear_iterations), seconds=seconds, compile_s=compile_s,
                                 linear_solver=type(solution.stats.linear_solver).__name__)
            rows.append(row)
            print(json.dumps(row), flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problems", nargs="*")
    parser.add_argument("--devices", type=int, nargs="+", default=[4])
    parser.add_argument("--synthetic", nargs="+", metavar="OBSERVATIONS", help="synthetic BAL-like problems of these sizes")
    parser.add_argument("--gpu", action="store_true", help="the visible GPUs (1, 2, 4, ... of them), not emulated devices")
    parser.add_argument("--json", metavar="PATH")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    names = args.synthetic or args.problems or ["problem-49-7776-pre"]
    if args.child:
        return child(names, bool(args.synthetic), args.child, args.gpu)
    counts = args.devices
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if args.gpu:
        # Counted in a process of its own: jax here would take the GPUs' memory from the children.
        available = int(subprocess.run([sys.executable, "-c", "import jax; print(len(jax.devices()))"],
                                       capture_output=True, text=True, check=True).stdout.split()[-1])
        counts = [n for n in (1, 2, 4, 8, 16) if n <= available]
    rows = []
    print(f"{ITERATIONS} LM iterations (tolerances zero); seconds of a warm solve")
    print("| problem | devices | solver | observations per shard (balance) | padded points per shard "
          "| collectives in the compiled solve | sharded: cost, iterations, PCG, s | unsharded: cost, iterations, PCG, s |")
    print("|---|---:|---|---|---:|---|---|---|")
    for n in counts:
        child_env = env if args.gpu else dict(env, XLA_FLAGS=" ".join(
            filter(None, [env.get("XLA_FLAGS"), f"--xla_force_host_platform_device_count={n}"])), JAX_PLATFORMS="cpu")
        command = [sys.executable, __file__, *(["--synthetic"] if args.synthetic else []), *names, "--child", str(n)]
        done = subprocess.run(command, capture_output=True, text=True, env=child_env)
        if done.returncode:
            print(done.stderr[-3000:], file=sys.stderr)
            return done.returncode
        for line in done.stdout.splitlines():
            if not line.startswith("{"):
                continue
            row = json.loads(line)
            rows.append(row)
            ops = {}
            for op, shape, size in row["collectives"]:
                ops.setdefault((op, shape, size), 0)
                ops[(op, shape, size)] += 1
            described = "; ".join(f"{count}× {op} {shape} ({size:,} B)" for (op, shape, size), count in sorted(
                ops.items(), key=lambda kv: -kv[0][2]))
            s, u = row["sharded"], row["single"]
            print(f"| {row['problem']} | {row['devices']} | {row['solver']} ({s['linear_solver']}) | "
                  f"{', '.join(map(str, row['shard_observations']))} ({row['balance']:.4f}) | {row['points_per_shard']} | "
                  f"{described} | {s['final_cost']:.10g}, {s['iterations']}, {s['pcg']}, {s['seconds']:.2f} | "
                  f"{u['final_cost']:.10g}, {u['iterations']}, {u['pcg']}, {u['seconds']:.2f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env bash
# One prepared GPU run (installs nothing): the shared BAL problems, then synthetic problems of
# about 1M and 5M observations in float64 and float32, one table each. Needs the venv of the
# README (.venv with jax[cuda] on the GPU machine, or whatever jax the environment has) and
# finishes in a few minutes on one H100 (and runs the sharded solve on 1, 2, ... devices where
# several GPUs are present). Usage: bash bench/gpu.sh [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${1:-.venv/bin/python}"
"$PY" -c "import jax; print('devices:', jax.devices())"
echo "## shared BAL problems (float64)"
"$PY" bench/bal.py --repeats 1
echo
echo "## synthetic, float64"
"$PY" bench/scaling.py --no-ceres --no-trace --observations 1e6 5e6 --max-iterations 20
echo
echo "## synthetic, float32"
"$PY" bench/scaling.py --no-ceres --no-trace --float32 --observations 1e6 5e6 --max-iterations 20
echo
echo "## one problem over 1, 2, 4, ... GPUs (jaxba.shard), where there are several"
if [ "$("$PY" -c 'import jax; print(len(jax.devices()))')" -gt 1 ]; then
  "$PY" bench/sharding.py --gpu problem-49-7776-pre
  "$PY" bench/sharding.py --gpu --synthetic 1e6
else
  echo "one device: skipped"
fi

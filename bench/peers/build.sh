#!/usr/bin/env bash
# Build bench/peers/build/ceres_bal against the system Ceres (Debian: apt-get install -y
# libceres-dev cmake g++). Usage: bash bench/peers/build.sh
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cmake -S "$here" -B "$here/build" -DCMAKE_BUILD_TYPE=Release
cmake --build "$here/build" --parallel "${JOBS:-2}"
echo "built $here/build/ceres_bal"

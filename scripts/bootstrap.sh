#!/usr/bin/env bash
# Installs what r2diff needs on a Debian machine, and does nothing for what is already there:
#   1. Debian packages (apt-get update runs once, only when a package is missing),
#   2. a virtual environment in .venv with the pip packages and the engine's Python bindings,
#   3. the C++ build tree of a CMake preset (default: release), incremental.
# Sourced by scripts/demo.sh and scripts/test.sh; run it alone to only install.
set -euo pipefail

R2DIFF_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
R2DIFF_VENV=${R2DIFF_VENV:-$R2DIFF_ROOT/.venv}
export MUJOCO_GL=${MUJOCO_GL:-egl}

APT_PACKAGES=(
  build-essential pkg-config git
  libeigen3-dev nlohmann-json3-dev          # the engine's two header-only dependencies
  libgtest-dev libgmock-dev libbenchmark-dev  # C++ tests and benchmarks
  libopencv-dev                             # optional OpenCV adapter and the examples
  clang libclang-rt-14-dev                  # libFuzzer for the loader's fuzz test (preset fuzz)
  libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0  # headless MuJoCo rendering
)

# pip warns about this machine's missing local index folders; that noise hides real messages.
pip_quiet() { "$R2DIFF_VENV/bin/python" -m pip install -q "$@" 2> >(grep -v "is ignored: it is neither" >&2); }

say() { printf '[bootstrap] %s\n' "$*"; }

install_debian_packages() {
  local missing=()
  for pkg in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
  if ((${#missing[@]} == 0)); then
    say "Debian packages: all ${#APT_PACKAGES[@]} present"
    return
  fi
  local sudo=""
  [[ $(id -u) -eq 0 ]] || sudo="sudo"
  say "Debian packages: installing ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

# Everything the editable install compiles or reads: a change to any of it re-runs pip. The editable install maps
# each Python module by name, so a module added, moved or removed re-runs it too.
python_inputs_hash() {
  (cd "$R2DIFF_ROOT" && cat pyproject.toml CMakeLists.txt $(git ls-files -co --exclude-standard include python/bindings cmake | sort) &&
    git ls-files -co --exclude-standard python/r2diff | sort) |
    sha256sum | cut -d' ' -f1
}

install_python_environment() {
  if [[ ! -x $R2DIFF_VENV/bin/python ]]; then
    say "virtual environment: creating $R2DIFF_VENV"
    python3 -m venv "$R2DIFF_VENV"
  fi
  local stamp=$R2DIFF_VENV/.r2diff-installed want
  want=$(python_inputs_hash)
  if [[ -f $stamp && $(cat "$stamp") == "$want" ]]; then
    say "pip packages: up to date"
    return
  fi
  say "pip packages: installing build tools, torch==2.13.0 (CPU), the simulator and r2diff (editable)"
  pip_quiet --upgrade pip
  pip_quiet "scikit-build-core>=0.10" "pybind11>=2.12" "cmake>=3.25" ninja
  pip_quiet --no-build-isolation -e "$R2DIFF_ROOT[sim,test]"
  echo "$want" >"$stamp"
}

build_cpp() {
  local preset=$1
  export PATH=$R2DIFF_VENV/bin:$PATH
  if [[ ! -f $R2DIFF_ROOT/build/$preset/CMakeCache.txt ]]; then
    say "C++: configuring preset $preset"
    cmake --preset "$preset" -S "$R2DIFF_ROOT" >/dev/null
  fi
  say "C++: building preset $preset"
  cmake --build --preset "$preset" -- --quiet
}

install_debian_packages
install_python_environment
export PATH=$R2DIFF_VENV/bin:$PATH
for preset in ${R2DIFF_PRESETS:-release}; do
  (cd "$R2DIFF_ROOT" && build_cpp "$preset")
done

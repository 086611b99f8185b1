#!/usr/bin/env bash
# The main job on the shipped default. Installs what is missing first.
set -euo pipefail
source "$(dirname "$0")/bootstrap.sh"
cd "$R2DIFF_ROOT"
r2diff doctor
r2diff demo --model models/push-v3.safetensors --threads 2 "$@"

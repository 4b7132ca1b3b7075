#!/usr/bin/env bash
# Here, after ../shared/gpu/bundle.sh: add to .gpu/whl the wheels the GPU machine (Python 3.12) needs that the
# bundle leaves out -- triangle (simcloth's garment meshing) and google-crc32c (zarr's checksum codec). Without
# them `import simcloth` or `import zarr` fails there (session 21).
set -euo pipefail
cd "$(dirname "$0")/../.."
pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_28_x86_64 \
  -d .gpu/whl triangle google-crc32c
ls .gpu/whl

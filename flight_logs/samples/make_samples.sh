#!/bin/sh
# Regenerate the sample logs from real runs of the demo (see README.md). Run from the repository root.
set -eu
out=$(mktemp -d)
python -m nmpc_offboard demo --duration 3 --out "$out/rotors" --no-plots --quiet
python -m nmpc_offboard demo --duration 3 --scenario noisy --seed 7 --output rates --out "$out/rates" \
    --no-plots --quiet
dir=flight_logs/samples
cp "$out"/rotors/controller-*.mcap "$dir/demo-rotors-controller.mcap"
cp "$out"/rotors/stub-*.mcap "$dir/demo-rotors-stub.mcap"
cp "$out"/rates/controller-*.mcap "$dir/demo-rates-noisy-controller.mcap"
rm -rf "$out"
ls -l "$dir"/*.mcap

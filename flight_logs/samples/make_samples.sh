#!/bin/sh
# Regenerate the sample logs from real runs of the demo (see README.md). Run from the repository root.
# --backend ipopt: the replay tests then need no C compiler (rti-c, the flying default, replays
# the same way where its library is compiled).
set -eu
out=$(mktemp -d)
python -m nmpc_offboard demo --duration 3 --backend ipopt --out "$out/rotors" --no-plots --quiet
python -m nmpc_offboard demo --duration 3 --backend ipopt --scenario noisy --seed 7 --output rates \
    --out "$out/rates" --no-plots --quiet
dir=flight_logs/samples
cp "$out"/rotors/controller-*.mcap "$dir/demo-rotors-controller.mcap"
cp "$out"/rotors/stub-*.mcap "$dir/demo-rotors-stub.mcap"
cp "$out"/rates/controller-*.mcap "$dir/demo-rates-noisy-controller.mcap"
rm -rf "$out"
ls -l "$dir"/*.mcap
